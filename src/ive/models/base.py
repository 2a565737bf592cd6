"""The one protocol every model backend implements: a chat request in, a completion out.

Backends (OpenAI-compatible servers, in-process llama.cpp, the record/replay cache) live beside
this file; the agent's modules see only `ChatModel`. Nothing here knows about prompts or parsing.
"""

from __future__ import annotations

import hashlib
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

    @property
    def sha256(self) -> str:
        """Hex SHA-256 of the PNG bytes: how caches and call logs name an image without storing it."""
        return hashlib.sha256(self.png).hexdigest()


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

    def __post_init__(self) -> None:
        if not self.messages:
            raise ValueError("a chat request needs at least one message")
        if self.temperature < 0:
            raise ValueError(f"temperature must be >= 0, got {self.temperature}")
        if self.max_tokens < 1:
            raise ValueError(f"max_tokens must be >= 1, got {self.max_tokens}")


@dataclass(frozen=True)
class Usage:
    """Tokens a backend reported for one completion; `cached_prompt_tokens` are the part of `prompt_tokens`
    the provider served from its prompt cache (billed at the cached-input price, `ive.models.accounting`)."""

    prompt_tokens: int = 0
    completion_tokens: int = 0
    cached_prompt_tokens: int = 0

    @property
    def total_tokens(self) -> int:
        return self.prompt_tokens + self.completion_tokens


@dataclass(frozen=True)
class Completion:
    """A model's reply with what it cost: tokens, seconds, and which model produced it.

    ``cached`` is true when the reply came from the record/replay cache (the usage, latency and
    cost are then those recorded with it); ``finish_reason`` is the backend's own word for why
    generation stopped (``"stop"``, ``"length"``...), empty when it gave none.
    """

    text: str
    model: str
    usage: Usage = field(default_factory=Usage)
    latency_s: float = 0.0
    cost_usd: float | None = None
    cached: bool = False
    finish_reason: str = ""


@runtime_checkable
class ChatModel(Protocol):
    """A model backend. ``name`` identifies it in run configs; ``complete`` answers one request.

    ``complete`` raises `ModelError` when no answer can be had (after the backend's own bounded
    retries); it never returns a partial completion silently.
    """

    @property
    def name(self) -> str: ...

    def complete(self, request: ChatRequest) -> Completion: ...


def accepts_grammar(model: ChatModel) -> bool:
    """Whether `model` constrains its replies by `ChatRequest.grammar` (a backend says so with an
    ``accepts_grammar`` attribute; one that does not is taken to ignore grammars)."""
    return bool(getattr(model, "accepts_grammar", False))
