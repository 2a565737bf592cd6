"""The one protocol every model backend implements: a chat request in, a completion out.

Backends (OpenAI-compatible servers, in-process llama.cpp, the record/replay cache) live beside
this file; the agent's modules see only `ChatModel`. Nothing here knows about prompts or parsing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Protocol, runtime_checkable

Role = Literal["system", "user", "assistant"]


class ModelError(RuntimeError):
    """A model call that could not be completed (missing key, unreachable server, replay miss)."""


@dataclass(frozen=True)
class ImagePart:
    """An image attached to a chat turn, as PNG bytes (sent as a base64 data URL)."""

    png: bytes
    label: str = ""


@dataclass(frozen=True)
class Message:
    """One chat turn: a role, its text and any images (in order, after the text)."""

    role: Role
    text: str
    images: tuple[ImagePart, ...] = ()


@dataclass(frozen=True)
class ChatRequest:
    """Everything that determines a completion: the cache key is computed from all of it.

    `grammar` is an optional GBNF grammar for constrained decoding, sent to backends that accept
    one (llama.cpp); `module` names the agent module making the call, for accounting only.
    """

    messages: tuple[Message, ...]
    temperature: float = 0.0
    max_tokens: int = 1024
    grammar: str | None = None
    module: str = ""


@dataclass(frozen=True)
class Usage:
    prompt_tokens: int = 0
    completion_tokens: int = 0

    @property
    def total_tokens(self) -> int:
        return self.prompt_tokens + self.completion_tokens


@dataclass(frozen=True)
class Completion:
    """A model's reply with what it cost: tokens, seconds, and which model produced it."""

    text: str
    model: str
    usage: Usage = field(default_factory=Usage)
    latency_s: float = 0.0
    cost_usd: float | None = None
    cached: bool = False


@runtime_checkable
class ChatModel(Protocol):
    """A model backend. ``name`` identifies it in run configs; ``complete`` answers one request.

    ``complete`` raises `ModelError` when no answer can be had (after the backend's own bounded
    retries); it never returns a partial completion silently.
    """

    @property
    def name(self) -> str: ...

    def complete(self, request: ChatRequest) -> Completion: ...
