"""One bounded conversation with a model: ask, parse the reply, re-ask with the parse error, give up.

Shared by the VLM-backed Describer, Explorer and Verifier. It knows the `ChatModel` protocol and
the reply parsers' `ReplyParseError`, and nothing of what the modules ask or how replies are read.

Accounting: every request becomes one `ModelCall` (request, completion, error, problems); one whose
backend raised is a `FailedModelCall`, which keeps the seconds it took. The calls of the latest
`ask` are in `Conversation.last_calls` (also when it failed), each one is passed to `on_call` as soon
as it is made, and a failure carries them in `ModuleFailed.calls`.

A reply longer than `max_reply_chars` is cut before it is parsed, recorded or quoted back in a re-ask,
so an endless reply cannot grow the requests that follow it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TypeVar

from ive.models.base import ChatModel, ChatRequest, Completion, ImagePart, Message, ModelError

from .parsing import ReplyParseError
from .prompting import render
from .types import ModelCall, ModuleFailed

T = TypeVar("T")

Parse = Callable[[str], tuple[T, tuple[str, ...]]]
"""Reads a reply's text into a result and the problems dropped on the way; raises `ReplyParseError`."""

OnCall = Callable[[ModelCall], None]

MAX_REPLY_CHARS = 32_768
"""Replies are cut to this many characters (the OpenAI-compatible backend's own cap, for every backend)."""


@dataclass(frozen=True)
class FailedModelCall(ModelCall):
    """A call whose backend raised (no completion): `latency_s` is how long it took, retries and waits included."""

    latency_s: float = 0.0


@dataclass
class Conversation:
    """How one module talks to its model: sampling settings, the re-ask bound and the call record.

    Attributes:
        model: the backend.
        module: ``"describer"``, ``"explorer"`` or ``"verifier"`` (sent as `ChatRequest.module`).
        max_reasks: re-asks after an unusable reply, so at most ``1 + max_reasks`` requests per ask.
        temperature, max_tokens, grammar: sent with every request.
        on_call: called with each `ModelCall` as soon as it is made (for a run store), or None.
        max_reply_chars: a longer reply is cut to this many characters before anything reads it.
    """

    model: ChatModel
    module: str
    max_reasks: int = 2
    temperature: float = 0.0
    max_tokens: int = 2048
    grammar: str | None = None
    on_call: OnCall | None = None
    max_reply_chars: int = MAX_REPLY_CHARS
    last_calls: tuple[ModelCall, ...] = field(default=(), init=False)

    def __post_init__(self) -> None:
        if self.max_reasks < 0:
            raise ValueError(f"max_reasks must be >= 0, got {self.max_reasks}")
        if self.max_reply_chars < 1:
            raise ValueError(f"max_reply_chars must be at least 1, got {self.max_reply_chars}")

    def request(self, messages: tuple[Message, ...]) -> ChatRequest:
        return ChatRequest(messages, self.temperature, self.max_tokens, self.grammar, self.module)

    def ask(self, text: str, images: tuple[ImagePart, ...], parse: Parse[T]) -> T:
        """Send one user turn (prompt text and images), and return the parsed reply.

        An unusable reply is answered with the `reask` prompt quoting the parse error, up to
        `max_reasks` times, in the same conversation. A `ModelError` ends the ask at once (the
        backend has already retried).

        Raises:
            ModuleFailed: with every attempt's `ModelCall`, when no reply could be used.
        """
        self.last_calls = ()
        messages: tuple[Message, ...] = (Message("user", text, images),)
        last_error = ""
        for attempt in range(1, self.max_reasks + 2):
            request = self.request(messages)
            completion = self._complete(request, attempt)
            try:
                result, problems = parse(completion.text)
            except ReplyParseError as error:
                last_error = str(error)
                self._record(ModelCall(self.module, attempt, request, completion, error=last_error))
                reask = Message("user", render("reask", parse_error=last_error))
                messages = (*messages, Message("assistant", completion.text), reask)
                continue
            self._record(ModelCall(self.module, attempt, request, completion, problems=tuple(problems)))
            return result
        raise ModuleFailed(
            self.module, f"no usable reply in {self.max_reasks + 1} attempts; last: {last_error}", self.last_calls
        )

    def _complete(self, request: ChatRequest, attempt: int) -> Completion:
        started = time.perf_counter()
        try:
            completion = self.model.complete(request)
        except ModelError as error:
            latency = getattr(error, "latency_s", None)
            latency = float(latency) if isinstance(latency, int | float) else time.perf_counter() - started
            self._record(
                FailedModelCall(self.module, attempt, request, None, f"model error: {error}", latency_s=latency)
            )
            raise ModuleFailed(self.module, f"the model failed: {error}", self.last_calls) from error
        if len(completion.text) > self.max_reply_chars:
            completion = replace(completion, text=completion.text[: self.max_reply_chars], finish_reason="length")
        return completion

    def _record(self, call: ModelCall) -> None:
        self.last_calls = (*self.last_calls, call)
        if self.on_call is not None:
            self.on_call(call)
