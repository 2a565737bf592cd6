"""`ScriptedChatModel`: an `ive.models.ChatModel` that answers from a script and records every request.

For unit tests of what sits on the model protocol (the Describer, Explorer and Verifier, the
conversation's re-asks, the accounting) with no server at all. It knows nothing of prompts; for the
HTTP transport use `ive.testing.FakeOpenAIServer` instead.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

from ive.models.accounting import estimate_cost
from ive.models.base import ChatRequest, Completion, Usage

ScriptedReply = str | Completion | BaseException
"""A text (the completion's), a whole `Completion`, or an exception to raise (a `ModelError` is how
a backend fails)."""


class ScriptedChatModel:
    """A `ChatModel` that answers each request with the next scripted reply (or raises it).

    Args:
        replies: the replies in order (see `ScriptedReply`); they are consumed, so ``replies`` holds
            what is left. Or one callable of the `ChatRequest` returning a reply, asked every time.
        name: the model's name (and the completions' ``model``; a priced name such as ``gpt-4o``
            gives the completions a ``cost_usd``).
        usage, latency_s: what each text reply reports.
        accepts_grammar: what `ive.models.accepts_grammar` says of it.

    ``requests`` holds every request received, in order. A request after the last reply fails the
    test with an AssertionError naming it (never a `ModelError`, which the agent would absorb).
    """

    def __init__(
        self,
        replies: Iterable[ScriptedReply] | Callable[[ChatRequest], ScriptedReply] = (),
        *,
        name: str = "scripted",
        usage: Usage = Usage(100, 20),  # noqa: B008 (a frozen dataclass)
        latency_s: float = 0.5,
        accepts_grammar: bool = False,
    ) -> None:
        self.respond = replies if callable(replies) else None
        self.replies: list[ScriptedReply] = [] if callable(replies) else list(replies)
        self.requests: list[ChatRequest] = []
        self.model = name
        self.usage = usage
        self.latency_s = latency_s
        self.accepts_grammar = accepts_grammar

    @property
    def name(self) -> str:
        return self.model

    def complete(self, request: ChatRequest) -> Completion:
        """The next scripted reply as a `Completion` (an exception reply is raised)."""
        self.requests.append(request)
        reply = self._next(request)
        if isinstance(reply, BaseException):
            raise reply
        if isinstance(reply, Completion):
            return reply
        if isinstance(reply, str):
            cost = estimate_cost(self.model, self.usage)
            return Completion(reply, self.model, self.usage, latency_s=self.latency_s, cost_usd=cost)
        raise TypeError(f"a scripted reply must be a str, a Completion or an exception, got {reply!r}")

    def _next(self, request: ChatRequest) -> ScriptedReply:
        if self.respond is not None:
            return self.respond(request)
        if not self.replies:
            text = request.messages[-1].text
            raise AssertionError(
                f"ScriptedChatModel {self.model!r} has no reply left for request {len(self.requests)} "
                f"(module {request.module!r}, last message {text[:80]!r})"
            )
        return self.replies.pop(0)
