"""Accounting for model calls: what was asked, what came back, what it cost, as flat records.

The agent's modules already describe every request they make as an `ive.agent.types.ModelCall`
(request, completion, error, attempt). This module turns such a call into a `ModelCallRecord` a run
store can write as one row (module, prompt text, image hashes, response, tokens, latency, cost),
sums records into `CallTotals`, and offers `CallLog`, a sink to pass as a module's ``on_call``;
`usage_of` reads the token counts a server reports, refusing any that is not one.
It reads calls structurally (`ModuleCall`), so ``ive.models`` does not import the agent.
"""

from __future__ import annotations

import json
import re
import threading
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from typing import Any, Protocol

from .base import ChatRequest, Completion, Message, Usage

# --- prices ---------------------------------------------------------------------------------------

PRICES_AS_OF = "2026-06"
"""When the price table was last checked: OpenAI's standard-tier list prices (platform.openai.com/docs/pricing),
as the pricing trackers quoting that page gave them in March to June 2026 (not batch, flex or priority tiers).
Update the table and this date together; `ive explore --max-cost` trusts them."""


@dataclass(frozen=True)
class Price:
    """A model's list price in USD per million tokens: prompt tokens (`input`), completion tokens (`output`),
    and prompt tokens served from the provider's prompt cache (`cached_input`; None: no discount)."""

    input: float
    output: float
    cached_input: float | None = None


PRICES_USD_PER_MILLION_TOKENS: dict[str, Price] = {
    # model id: Price(input, output, cached input), USD per 1M tokens, as of PRICES_AS_OF
    "gpt-4o": Price(2.50, 10.00, 1.25),
    "gpt-4o-2024-05-13": Price(5.00, 15.00),
    "gpt-4o-mini": Price(0.15, 0.60, 0.075),
    "gpt-4.1": Price(2.00, 8.00, 0.50),
    "gpt-4.1-mini": Price(0.40, 1.60, 0.10),
    "gpt-4.1-nano": Price(0.10, 0.40, 0.025),
    "o3": Price(2.00, 8.00, 0.50),
    "o3-mini": Price(1.10, 4.40, 0.55),
    "o4-mini": Price(1.10, 4.40, 0.275),
    "gpt-5": Price(1.25, 10.00, 0.125),
    "gpt-5-mini": Price(0.25, 2.00, 0.025),
    "gpt-5-nano": Price(0.05, 0.40, 0.005),
}
"""The one price table: every OpenAI model ive prices, by id. A dated snapshot of a listed id
(``gpt-4o-2024-08-06``) has its family's price unless listed itself; any other id has none."""

_SNAPSHOT = re.compile(r"-\d{4}-\d{2}-\d{2}$")


def price_of(model: str) -> Price | None:
    """The list price of `model` (`PRICES_USD_PER_MILLION_TOKENS`), or None when it has none.

    A dated snapshot resolves to its family (``gpt-4o-mini-2024-07-18`` -> ``gpt-4o-mini``) unless the
    snapshot is listed itself (``gpt-4o-2024-05-13``); a provider prefix (``openai/gpt-4o``) is ignored.
    Other variants (``gpt-4o-realtime-preview``), local and unknown models have no price: their calls
    cost $0 as far as ive counts.
    """
    key = model.strip().lower().rsplit("/", 1)[-1]
    if key in PRICES_USD_PER_MILLION_TOKENS:
        return PRICES_USD_PER_MILLION_TOKENS[key]
    return PRICES_USD_PER_MILLION_TOKENS.get(_SNAPSHOT.sub("", key))


def estimate_cost(model: str, usage: Usage) -> float | None:
    """USD cost of `usage` on `model` at the list prices of `PRICES_AS_OF` (cached prompt tokens at the
    cached-input price); None when the model has no price."""
    price = price_of(model)
    if price is None:
        return None
    cached = min(max(getattr(usage, "cached_prompt_tokens", 0), 0), usage.prompt_tokens)
    cached_price = price.input if price.cached_input is None else price.cached_input
    spent = (usage.prompt_tokens - cached) * price.input + cached * cached_price
    return (spent + usage.completion_tokens * price.output) / 1_000_000


# --- usage ---------------------------------------------------------------------------------------

MAX_TOKEN_COUNT = 1_000_000_000
"""The most tokens one call may report in a count: beyond any model's context and far inside SQLite's
integers, so a larger count is garbage from the server, never a bill."""


def usage_of(reported: object) -> Usage:
    """The `Usage` in an OpenAI-style ``usage`` object (``prompt_tokens``, ``completion_tokens``, and
    ``prompt_tokens_details.cached_tokens``); a missing or null object or count counts no tokens, and
    fields nobody reads are ignored.

    Raises:
        ValueError: `reported` is not an object, or a count is not a whole number from 0 to
            `MAX_TOKEN_COUNT` (a negative, a fraction, ``1e300``, a string, a boolean); the message names
            the field and quotes what came.
    """
    if reported is None:
        return Usage()
    if not isinstance(reported, dict):
        raise ValueError(f"usage is {quoted(reported)}, expected an object of token counts")
    details = reported.get("prompt_tokens_details")
    if details is not None and not isinstance(details, dict):
        raise ValueError(f"usage.prompt_tokens_details is {quoted(details)}, expected an object")
    return Usage(
        prompt_tokens=_token_count(reported.get("prompt_tokens"), "usage.prompt_tokens"),
        completion_tokens=_token_count(reported.get("completion_tokens"), "usage.completion_tokens"),
        cached_prompt_tokens=_token_count(
            (details or {}).get("cached_tokens"), "usage.prompt_tokens_details.cached_tokens"
        ),
    )


def _token_count(value: object, field: str) -> int:
    if value is None:
        return 0
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= MAX_TOKEN_COUNT:
        return value
    raise ValueError(f"{field} is {quoted(value)}, expected a whole number of tokens from 0 to {MAX_TOKEN_COUNT:,}")


def quoted(value: object, limit: int = 60) -> str:
    """`value` as JSON (else repr), cut to `limit` characters: how a reply's odd field is named in an error."""
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# --- records --------------------------------------------------------------------------------------


def messages_text(messages: Iterable[Message]) -> str:
    """The full text of a conversation, one ``[role]`` header per turn, images as ``<image LABEL SHA256>``."""
    parts = []
    for message in messages:
        images = "".join(
            f"\n<image {image.label + ' ' if image.label else ''}{image.sha256}>" for image in message.images
        )
        parts.append(f"[{message.role}]\n{message.text}{images}")
    return "\n\n".join(parts)


class ModuleCall(Protocol):
    """What accounting reads of one call; `ive.agent.types.ModelCall` has exactly this shape."""

    @property
    def module(self) -> str: ...
    @property
    def attempt(self) -> int: ...
    @property
    def request(self) -> ChatRequest: ...
    @property
    def completion(self) -> Completion | None: ...
    @property
    def error(self) -> str: ...
    @property
    def problems(self) -> tuple[str, ...]: ...


_NO_COMPLETION = Completion(text="", model="")
"""What a call that raised before answering is recorded as: no model, no reply, nothing spent."""


@dataclass(frozen=True)
class ModelCallRecord:
    """One model call as a run store keeps it: plain values only (``to_dict`` is JSON-ready).

    Attributes:
        module, attempt: who asked, and which ask of its conversation (1 first, 2.. re-asks).
        model: the model id the backend reported (empty when the call failed before answering).
        prompt: every turn sent, as `messages_text` writes it; images appear by SHA-256 only.
        image_sha256: the hashes of every image sent, in order.
        response: the reply text (empty when the model failed).
        prompt_tokens, completion_tokens, latency_s: what the backend reported or measured.
        cost_usd: estimated at list price; None when the model's price is unknown.
        cached: the reply came from the record/replay cache (its tokens and cost were spent when
            it was recorded, not now).
        finish_reason: the backend's reason for stopping (``stop``, ``length``), or empty.
        error: why the reply could not be used (parse error, or ``model error: ...``); empty if used.
        problems: what the parser dropped from a used reply.
    """

    module: str
    attempt: int
    model: str
    prompt: str
    image_sha256: tuple[str, ...]
    response: str
    prompt_tokens: int = 0
    completion_tokens: int = 0
    latency_s: float = 0.0
    cost_usd: float | None = None
    cached: bool = False
    finish_reason: str = ""
    error: str = ""
    problems: tuple[str, ...] = ()

    @classmethod
    def of(cls, call: ModuleCall) -> ModelCallRecord:
        """The record of one module call (an `ive.agent.types.ModelCall`)."""
        completion = call.completion if call.completion is not None else _NO_COMPLETION
        return cls(
            module=call.module,
            attempt=call.attempt,
            model=completion.model,
            prompt=messages_text(call.request.messages),
            image_sha256=tuple(image.sha256 for message in call.request.messages for image in message.images),
            response=completion.text,
            prompt_tokens=completion.usage.prompt_tokens,
            completion_tokens=completion.usage.completion_tokens,
            latency_s=completion.latency_s,
            cost_usd=completion.cost_usd,
            cached=completion.cached,
            finish_reason=completion.finish_reason,
            error=call.error,
            problems=tuple(call.problems),
        )

    @property
    def ok(self) -> bool:
        """The model answered and the module used the answer."""
        return not self.error

    @property
    def answered(self) -> bool:
        """The model produced a reply (usable or not); False when the backend failed."""
        return bool(self.model)

    def to_dict(self) -> dict[str, Any]:
        record = asdict(self)
        record["image_sha256"] = list(self.image_sha256)
        record["problems"] = list(self.problems)
        return record


@dataclass(frozen=True)
class CallTotals:
    """Sums over calls.

    ``model_errors`` are calls the backend could not answer; ``unusable_replies`` are answers the
    module could not use (parse failures). Tokens and latency count every answered call;
    ``cost_usd`` sums the known costs of live (not cached) calls only, ``priced_calls`` of them.
    """

    calls: int = 0
    model_errors: int = 0
    unusable_replies: int = 0
    cached_calls: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    latency_s: float = 0.0
    cost_usd: float = 0.0
    priced_calls: int = 0

    @property
    def total_tokens(self) -> int:
        return self.prompt_tokens + self.completion_tokens

    def add(self, record: ModelCallRecord) -> CallTotals:
        priced = record.cost_usd is not None and not record.cached
        return CallTotals(
            calls=self.calls + 1,
            model_errors=self.model_errors + (not record.answered),
            unusable_replies=self.unusable_replies + (record.answered and not record.ok),
            cached_calls=self.cached_calls + record.cached,
            prompt_tokens=self.prompt_tokens + record.prompt_tokens,
            completion_tokens=self.completion_tokens + record.completion_tokens,
            latency_s=self.latency_s + record.latency_s,
            cost_usd=self.cost_usd + ((record.cost_usd or 0.0) if priced else 0.0),
            priced_calls=self.priced_calls + priced,
        )

    @classmethod
    def of(cls, calls: Iterable[ModelCallRecord | ModuleCall]) -> CallTotals:
        """Totals over records or module calls (converted with `ModelCallRecord.of`)."""
        totals = cls()
        for call in calls:
            totals = totals.add(call if isinstance(call, ModelCallRecord) else ModelCallRecord.of(call))
        return totals


Subscriber = Callable[[ModelCallRecord], None]


class CallLog:
    """A sink for every call of a session: pass it as a module's ``on_call`` (it is callable).

    Each call becomes a `ModelCallRecord`, is kept (unless ``keep=False``), added to the totals overall
    and per module, and handed to every subscriber (a run store writing rows as they come). A
    subscriber that raises stops the module's call with it: an unrecorded call would be silent
    loss of data. Thread-safe.
    """

    def __init__(self, keep: bool = True) -> None:
        self._keep = keep
        self._records: list[ModelCallRecord] = []
        self._subscribers: list[Subscriber] = []
        self._totals: dict[str, CallTotals] = {}
        self._overall = CallTotals()
        self._lock = threading.Lock()

    def __call__(self, call: ModuleCall | ModelCallRecord) -> ModelCallRecord:
        """Record one call; returns its `ModelCallRecord`."""
        record = call if isinstance(call, ModelCallRecord) else ModelCallRecord.of(call)
        with self._lock:
            if self._keep:
                self._records.append(record)
            self._totals[record.module] = self._totals.get(record.module, CallTotals()).add(record)
            self._overall = self._overall.add(record)
            subscribers = list(self._subscribers)
        for subscriber in subscribers:
            subscriber(record)
        return record

    def subscribe(self, subscriber: Subscriber) -> Callable[[], None]:
        """Hand every later record to `subscriber`; returns the function that stops it."""
        with self._lock:
            self._subscribers.append(subscriber)

        def unsubscribe() -> None:
            with self._lock:
                if subscriber in self._subscribers:
                    self._subscribers.remove(subscriber)

        return unsubscribe

    @property
    def records(self) -> tuple[ModelCallRecord, ...]:
        """The records kept so far, in order (none when made with ``keep=False``)."""
        with self._lock:
            return tuple(self._records)

    def totals(self, module: str | None = None) -> CallTotals:
        """Totals over every call recorded (kept or not), or over one module's calls."""
        with self._lock:
            return self._overall if module is None else self._totals.get(module, CallTotals())

    def modules(self) -> tuple[str, ...]:
        """The modules seen so far, in the order of their first call."""
        with self._lock:
            return tuple(self._totals)

    def __len__(self) -> int:
        with self._lock:
            return self._overall.calls
