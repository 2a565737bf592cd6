"""The OpenAI-compatible backend: GPT-4o, or any vLLM / Ollama / llama.cpp server, via the `openai` SDK.

Retries are this module's own bounded loop (the SDK's are switched off, so the two never stack).
Each HTTP request has a deadline from connect to last byte (`timeout`; the SDK's own is per read,
so a server trickling a byte a second would never be cut off) and a cap on its body as it is read
and inflated (`MAX_REPLY_BYTES`), enforced by hooks on the SDK's httpx client (`_Transfer`). A
reply of the wrong shape (a ``message`` that is a list, negative or fractional token counts...) is
a `ModelError` quoting the offending field, never a traceback. A reply longer than
`MAX_REPLY_CHARS` is cut to it before anyone stores or re-sends it, and a call that fails still
reports how long it took (`ModelError.latency_s`). It knows nothing of prompts or parsing: a
`ChatRequest` goes out, a `Completion` comes back.
"""

from __future__ import annotations

import base64
import contextlib
import contextvars
import json
import logging
import os
import socket
import threading
import time
import zlib
from collections.abc import Callable, Iterator, Mapping
from typing import Any, Literal

import httpx
import openai

from .accounting import estimate_cost, quoted, usage_of
from .base import ChatRequest, Completion, Message, ModelError, Usage

logger = logging.getLogger(__name__)

GrammarMode = Literal["gbnf", "vllm", "vllm-guided"]
"""How a request's grammar is sent: ``gbnf`` as llama.cpp servers take it (``"grammar"`` in the
body); ``vllm`` as vLLM's structured outputs (``"structured_outputs": {"grammar": ...}``, vLLM >=
0.10; the only form since 0.12); ``vllm-guided`` as older vLLM's ``"guided_grammar"``."""

LOCAL_API_KEY = "sk-no-key-required"
"""The placeholder key sent to local servers, which ignore it (the SDK insists on some key)."""

_RETRY_STATUS = frozenset({408, 409, 429})

MAX_REPLY_CHARS = 32_768
"""The longest reply text kept (about 8k tokens, four times the modules' `max_tokens`): a server that
ignores `max_tokens` (or sends garbage) is cut here, so a run store, a model cache and a re-ask that
quotes the reply never carry more."""

MAX_REPLY_BYTES = 1_048_576
"""The largest response body read, counted after any ``Content-Encoding`` is undone (a gzip body is
counted as it inflates): room for a `MAX_REPLY_CHARS` reply even with every character escaped as
``\\uXXXX``, five times over. A longer body fails the call as soon as this much has come, so no
reply, error bodies included, ever holds more memory than this."""

DEFAULT_TIMEOUT_S = 120.0
DEFAULT_RETRIES = 4


def cap_reply(text: str, limit: int = MAX_REPLY_CHARS) -> str:
    """`text` cut to `limit` characters (unchanged when it is shorter)."""
    return text if len(text) <= limit else text[:limit]


def failed_after(error: ModelError, started: float) -> ModelError:
    """`error` with ``latency_s``: the seconds since `started` (`time.perf_counter`) the failed call took."""
    error.latency_s = time.perf_counter() - started  # type: ignore[attr-defined]
    return error


class OpenAIChatModel:
    """A chat model behind an OpenAI-compatible endpoint.

    Args:
        model: the model id the server knows (``gpt-4o``, ``Qwen/Qwen2.5-VL-7B-Instruct``...).
        base_url: the server's ``/v1`` URL; None means ``OPENAI_BASE_URL`` when set, else OpenAI
            itself, which needs a key.
        api_key: the key; None means ``OPENAI_API_KEY`` for OpenAI (and for ``OPENAI_BASE_URL``, as
            the SDK does), a placeholder for a server given as ``base_url`` (the user's OpenAI key
            is not sent to it; pass ``api_key`` for a remote server that needs one).
        timeout: seconds allowed for one HTTP request, from connect to last byte (`ive explore --timeout`);
            a server still sending at the deadline is cut off, and the attempt counts as timed out.
        max_retries: further attempts after a 408/409/429/5xx, a timeout or a refused connection
            (`ive explore --retries`)
            (so at most ``max_retries + 1`` requests), waiting ``backoff_s * 2**attempt`` seconds
            (capped at ``max_backoff_s``, or the server's ``Retry-After`` when it gives one).
        grammar: how to send `ChatRequest.grammar` (see `GrammarMode`); None: never sent.
        extra_body: further fields for every request body (server-specific sampling options).
        client: an `openai.OpenAI` to use instead of building one (its own retries are switched off).
            Its httpx client is its own: the deadline and `max_reply_bytes` hold only for the one built here.
        max_reply_chars: a longer reply is cut to this many characters (`finish_reason` ``length``).
        max_reply_bytes: a longer response body (decoded) fails the call; None: `MAX_REPLY_BYTES`.

    Raises:
        ModelError: at construction, when OpenAI is meant but no key is configured.
    """

    def __init__(
        self,
        model: str = "gpt-4o",
        *,
        base_url: str | None = None,
        api_key: str | None = None,
        timeout: float = DEFAULT_TIMEOUT_S,
        max_retries: int = DEFAULT_RETRIES,
        backoff_s: float = 1.0,
        max_backoff_s: float = 30.0,
        grammar: GrammarMode | None = None,
        extra_body: Mapping[str, Any] | None = None,
        client: openai.OpenAI | None = None,
        sleep: Callable[[float], None] = time.sleep,
        max_reply_chars: int = MAX_REPLY_CHARS,
        max_reply_bytes: int | None = None,
    ) -> None:
        if max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {max_retries}")
        if not timeout > 0:
            raise ValueError(f"timeout must be a positive number of seconds, got {timeout}")
        if max_reply_chars < 1:
            raise ValueError(f"max_reply_chars must be at least 1, got {max_reply_chars}")
        self.max_reply_chars = max_reply_chars
        self.max_reply_bytes = MAX_REPLY_BYTES if max_reply_bytes is None else max_reply_bytes
        if self.max_reply_bytes < 1:
            raise ValueError(f"max_reply_bytes must be at least 1, got {self.max_reply_bytes}")
        if grammar not in (None, "gbnf", "vllm", "vllm-guided"):
            raise ValueError(f"grammar must be None, 'gbnf', 'vllm' or 'vllm-guided', got {grammar!r}")
        self.model = model
        env_url = os.environ.get("OPENAI_BASE_URL", "").strip() or None
        self.base_url = base_url or env_url
        self.timeout = timeout
        self.max_retries = max_retries
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self.grammar = grammar
        self.extra_body = dict(extra_body or {})
        self._sleep = sleep
        self._warned_grammar = False
        self._warned_long = False
        if client is not None:
            self.client = client.with_options(max_retries=0, timeout=timeout)
        else:
            self.client = openai.OpenAI(
                api_key=_resolve_key(api_key, base_url, env_url),
                base_url=self.base_url,
                timeout=timeout,
                max_retries=0,
                http_client=openai.DefaultHttpxClient(
                    timeout=timeout, event_hooks={"request": [_on_request], "response": [_on_response]}
                ),
            )

    @property
    def name(self) -> str:
        return self.model

    @property
    def accepts_grammar(self) -> bool:
        """True when grammars are sent (`grammar` mode set): the server is trusted to apply them."""
        return self.grammar is not None

    def __repr__(self) -> str:
        where = self.base_url or "api.openai.com"
        return f"OpenAIChatModel(model={self.model!r}, at {where}, grammar={self.grammar!r})"

    def complete(self, request: ChatRequest) -> Completion:
        """Answer `request`, retrying transient failures a bounded number of times.

        ``latency_s`` is the wall time of the whole call, retries and waits included; a reply longer
        than `max_reply_chars` is cut to it.

        Raises:
            ModelError: the key was refused, the model or server is missing, the request was
                rejected, or every attempt failed; the message says which and what to check, and
                its ``latency_s`` how long the failed call took.
        """
        kwargs = self._request_kwargs(request)
        started = time.perf_counter()
        try:
            body = self._create_with_retries(kwargs)
            latency = time.perf_counter() - started
            return self._completion_of(body, latency)
        except ModelError as error:
            failed_after(error, started)
            raise

    # --- the request ----------------------------------------------------------------------------

    def _request_kwargs(self, request: ChatRequest) -> dict[str, Any]:
        extra = dict(self.extra_body)
        if request.grammar is not None:
            extra.update(self._grammar_fields(request.grammar))
        kwargs: dict[str, Any] = {
            "model": self.model,
            "messages": [to_openai_message(message) for message in request.messages],
            "temperature": request.temperature,
            "max_tokens": request.max_tokens,
        }
        if extra:
            kwargs["extra_body"] = extra
        return kwargs

    def _grammar_fields(self, grammar: str) -> dict[str, Any]:
        if self.grammar == "gbnf":
            return {"grammar": grammar}
        if self.grammar == "vllm":
            return {"structured_outputs": {"grammar": grammar}}
        if self.grammar == "vllm-guided":
            return {"guided_grammar": grammar}
        if not self._warned_grammar:
            logger.info("%r: request has a grammar but this backend sends none (set grammar=...)", self)
            self._warned_grammar = True
        return {}

    def _create_with_retries(self, kwargs: dict[str, Any]) -> Any:
        """The JSON body of the first attempt that gets one, retrying what `_retryable` calls transient."""
        attempts = self.max_retries + 1
        for attempt in range(attempts):
            try:
                return self._attempt(kwargs)
            except openai.APIError as error:
                if not _retryable(error) or attempt == attempts - 1:
                    raise self._model_error(error, attempt + 1) from error
                wait = self._backoff(attempt, error)
                logger.warning("%r: %s; retry %d/%d in %.1fs", self, _describe(error), attempt + 1, attempts - 1, wait)
                self._sleep(wait)
        raise AssertionError("unreachable")  # pragma: no cover

    def _attempt(self, kwargs: dict[str, Any]) -> Any:
        """One HTTP request under its deadline and body cap (`_Transfer`): the reply's parsed JSON.

        Raises:
            openai.APIError: what the retry loop judges (a timeout, as `openai.APITimeoutError`, when
                the deadline passed, whatever else broke as a result).
            ModelError: a reply no retry mends: too large, in an encoding not asked for, not JSON.
        """
        transfer = _Transfer(self.timeout, self.max_reply_bytes)
        try:
            with transfer:
                raw = self.client.chat.completions.with_raw_response.create(**kwargs)
                content = raw.http_response.content
        except openai.APIStatusError:  # the server answered, with an error: judged as it is
            raise
        except Exception as error:
            refused = _cause(error, _BodyRefused)
            if refused is not None:
                where = self.base_url or "the OpenAI API"
                raise ModelError(f"{where} {refused} for model {self.model!r}: {refused.hint}") from error
            request = transfer.request or httpx.Request("POST", str(self.client.base_url))
            if transfer.expired or isinstance(error, httpx.TimeoutException):
                raise openai.APITimeoutError(request=request) from error
            if isinstance(error, httpx.HTTPError):  # reading an error body failed: the SDK does not wrap that
                raise openai.APIConnectionError(request=request) from error
            raise
        try:
            return json.loads(content)
        except ValueError as error:  # a 200 whose body is broken JSON (json.JSONDecodeError, UnicodeDecodeError)
            raise ModelError(
                f"{self.base_url or 'the OpenAI API'} sent a reply that is not chat-completion JSON for model "
                f"{self.model!r}: {error}"
            ) from error

    def _backoff(self, attempt: int, error: openai.APIError) -> float:
        wait = min(self.backoff_s * 2**attempt, self.max_backoff_s)
        response = getattr(error, "response", None)
        retry_after = response.headers.get("retry-after") if response is not None else None
        if retry_after:
            with contextlib.suppress(ValueError):  # an HTTP date instead of seconds: keep the backoff
                wait = min(float(retry_after), self.max_backoff_s)
        return max(wait, 0.0)

    def _model_error(self, error: openai.APIError, attempts: int) -> ModelError:
        where = self.base_url or "the OpenAI API"
        tries = f" after {attempts} attempt{'s' if attempts > 1 else ''}" if attempts > 1 else ""
        if isinstance(error, openai.AuthenticationError):
            hint = (
                "check OPENAI_API_KEY (or pass api_key=...)" if self.base_url is None else "check the server's api key"
            )
            return ModelError(f"{where} refused the API key for model {self.model!r}: {hint}")
        if isinstance(error, openai.NotFoundError):
            return ModelError(
                f"{where} has no model {self.model!r} (or no /chat/completions route): {_describe(error)}; "
                "check the model id and that base_url ends in /v1"
            )
        if isinstance(error, openai.APITimeoutError):
            return ModelError(
                f"model server {where} timed out{tries} (model {self.model!r}): no complete reply within "
                f"{self.timeout:g} s; check the server, or allow more time (ive explore --timeout)"
            )
        if isinstance(error, openai.APIConnectionError):
            return ModelError(
                f"model server {where} is unreachable{tries} (model {self.model!r}): start the server, or set "
                "base_url to a running OpenAI-compatible server, or OPENAI_API_KEY for OpenAI"
            )
        return ModelError(f"{where} failed for model {self.model!r}{tries}: {_describe(error)}")

    # --- the response ---------------------------------------------------------------------------

    def _completion_of(self, body: Any, latency: float) -> Completion:
        where = self.base_url or "the OpenAI API"
        if not isinstance(body, dict) or not body.get("choices"):
            raise ModelError(
                f"{where} returned no choices for model {self.model!r} (got {quoted(body, 200)}): "
                "is base_url an OpenAI-compatible /v1 endpoint?"
            )
        try:
            text, finish_reason, model, usage = _reply_fields(body)
        except ValueError as error:
            raise ModelError(
                f"{where} sent a chat completion of the wrong shape for model {self.model!r}: {error}"
            ) from None
        if len(text) > self.max_reply_chars:
            if not self._warned_long:  # once per backend: a server that sends one endless reply sends many
                logger.warning("%r: a reply of %d characters was cut to %d", self, len(text), self.max_reply_chars)
                self._warned_long = True
            text, finish_reason = cap_reply(text, self.max_reply_chars), "length"
        model = model or self.model
        return Completion(
            text=text,
            model=model,
            usage=usage,
            latency_s=latency,
            cost_usd=estimate_cost(model, usage),
            finish_reason=finish_reason,
        )


def _reply_fields(body: dict[str, Any]) -> tuple[str, str, str, Usage]:
    """(text, finish_reason, model, `Usage`) of a chat completion's JSON; a missing content is an empty
    reply, a missing usage counts no tokens, fields nobody reads are ignored.

    Raises:
        ValueError: naming the first field of the wrong shape, and quoting it.
    """
    choices = _typed(body, "choices", list, "a list of choices")
    choice = choices[0]
    if not isinstance(choice, dict):
        raise ValueError(f"choices[0] is {_shown(choice)}, expected an object")
    message = choice.get("message", _ABSENT)
    if not isinstance(message, dict):
        raise ValueError(f"choices[0].message is {_shown(message)}, expected an object holding the reply")
    content = message.get("content")
    if isinstance(content, list) and all(_is_text_part(part) for part in content):
        content = "".join(part["text"] for part in content)  # content as a list of text parts
    elif content is not None and not isinstance(content, str):
        raise ValueError(f"choices[0].message.content is {_shown(content)}, expected a string")
    finish_reason = _typed(choice, "finish_reason", str, "a string", "choices[0].")
    model = _typed(body, "model", str, "a string")
    return content or "", finish_reason or "", model or "", usage_of(body.get("usage"))


_ABSENT: Any = type("Absent", (), {})()


def _typed(parent: dict[str, Any], key: str, kind: type, expected: str, path: str = "") -> Any:
    """``parent[key]`` when it is a `kind` (or null or missing: None); ValueError quoting it otherwise."""
    value = parent.get(key)
    if value is None or isinstance(value, kind):
        return value
    raise ValueError(f"{path}{key} is {_shown(value)}, expected {expected}")


def _is_text_part(part: object) -> bool:
    return isinstance(part, dict) and part.get("type") == "text" and isinstance(part.get("text"), str)


def _shown(value: object) -> str:
    """A JSON value as an error message names it: its kind and (cut short) the value itself."""
    if value is _ABSENT:
        return "missing"
    kinds = {dict: "an object", list: "a list", str: "a string", bool: "a boolean", type(None): "null"}
    kind = kinds.get(type(value), "a number")
    return kind if value is None else f"{kind}, {quoted(value)}"


def to_openai_message(message: Message) -> dict[str, Any]:
    """One `Message` as the chat API takes it: plain text, or text then each image as a PNG data URL.

    An image's label, when it has one, goes just before it as its own text part.
    """
    if not message.images:
        return {"role": message.role, "content": message.text}
    content: list[dict[str, Any]] = [{"type": "text", "text": message.text}] if message.text else []
    for image in message.images:
        if image.label:
            content.append({"type": "text", "text": image.label})
        url = "data:image/png;base64," + base64.b64encode(image.png).decode("ascii")
        content.append({"type": "image_url", "image_url": {"url": url}})
    return {"role": message.role, "content": content}


def _resolve_key(api_key: str | None, base_url: str | None, env_url: str | None) -> str:
    if api_key:
        return api_key
    if base_url is not None:
        return LOCAL_API_KEY
    key = os.environ.get("OPENAI_API_KEY", "").strip()
    if env_url is not None:
        return key or LOCAL_API_KEY
    if not key:
        raise ModelError(
            "no OpenAI API key: set OPENAI_API_KEY (or pass api_key=...), or use a local OpenAI-compatible "
            "server instead, e.g. --model ollama:qwen2.5vl or vllm:MODEL@http://127.0.0.1:8000/v1"
        )
    return key


def _retryable(error: openai.APIError) -> bool:
    if isinstance(error, openai.APIConnectionError):  # refused connections and timeouts
        return True
    status = getattr(error, "status_code", None)
    return isinstance(status, int) and (status in _RETRY_STATUS or status >= 500)


def _describe(error: openai.APIError) -> str:
    status = getattr(error, "status_code", None)
    message = str(getattr(error, "message", "") or error).strip()
    if len(message) > 300:
        message = message[:300] + "..."
    return f"HTTP {status}: {message}" if status else f"{type(error).__name__}: {message}"


# --- the wire: one request's deadline and body cap, kept by hooks on the SDK's httpx client ---------


ACCEPTED_ENCODINGS = ("gzip", "deflate")
"""The ``Content-Encoding``\\ s asked for (``Accept-Encoding``) and undone here, counted as they inflate;
a body in any other is refused (ive never asked for it)."""

_PIECE = 64 * 1024
"""The most bytes inflated at a time: a gzip bomb grows by this much between two checks of the cap."""

_TRANSFER: contextvars.ContextVar[_Transfer | None] = contextvars.ContextVar("ive_transfer", default=None)
"""The transfer of the request the current thread is making, for the hooks (which see only httpx objects)."""


class _BodyRefused(Exception):
    """A response body that is not read on: what the server did (the message, a sentence that starts with
    the server's URL), and `hint`, what the user can make of it."""

    def __init__(self, what: str, hint: str) -> None:
        super().__init__(what)
        self.hint = hint


_TOO_LARGE = "the call fails there, holding no more; is the server ignoring max_tokens, or base_url serving a file?"


class _Transfer:
    """One HTTP request's budget: `seconds` from its sending to its last byte, and `max_bytes` of body.

    Used as a context manager around one SDK call, which the hooks find through `_TRANSFER`; the clock
    starts when the request goes out (`start`, from the request hook). The sockets the request reads
    from are registered (`watch`): at the deadline a timer shuts them down, which wakes a read blocked
    on a server that trickles or sends nothing, and `expired` says why the request then failed. A
    socket is forgotten before its connection goes back to the pool, and nothing is shut down once the
    call has returned. (A request sent on a kept-alive connection is watched only once its headers
    have come: until then each read waits at most `seconds`, as httpx's own timeout has it.)
    """

    def __init__(self, seconds: float, max_bytes: int) -> None:
        self.seconds = seconds
        self.max_bytes = max_bytes
        self.deadline = float("inf")
        self.expired = False
        self.request: httpx.Request | None = None
        self._sockets: list[socket.socket] = []
        self._over = False
        self._lock = threading.Lock()
        self._timer: threading.Timer | None = None
        self._token: contextvars.Token[_Transfer | None] | None = None

    def __enter__(self) -> _Transfer:
        self._token = _TRANSFER.set(self)
        return self

    def __exit__(self, *exc: object) -> None:
        with self._lock:
            self._over = True
            self._sockets.clear()
        if self._timer is not None:
            self._timer.cancel()
        if self._token is not None:
            _TRANSFER.reset(self._token)

    def start(self, request: httpx.Request) -> None:
        """`request` is going out: the clock starts (once: a redirect's request shares the deadline)."""
        self.request = request
        if self._timer is None:
            self.deadline = time.monotonic() + self.seconds
            self._timer = threading.Timer(self.seconds, self._expire)
            self._timer.daemon = True
            self._timer.start()

    def check(self) -> None:
        """`httpx.ReadTimeout` once the deadline has passed (the timer may not have fired yet)."""
        if time.monotonic() >= self.deadline:
            self.expired = True
            raise httpx.ReadTimeout(f"no complete reply within {self.seconds:g} s", request=self.request)

    def watch(self, stream: Any) -> socket.socket | None:
        """Shut `stream`'s socket down at the deadline (now, if it has passed); returns the socket."""
        sock = stream.get_extra_info("socket") if stream is not None else None
        if not isinstance(sock, socket.socket):
            return None
        with self._lock:
            if self._over:
                return None
            if self.expired:
                _shut(sock)
            self._sockets.append(sock)
        return sock

    def forget(self, sock: socket.socket | None) -> None:
        """Never shut `sock` down (nor another object on its file descriptor): its connection is done with."""
        if sock is None:
            return
        with self._lock:
            fd = sock.fileno()
            self._sockets = [other for other in self._sockets if other is not sock and (fd < 0 or other.fileno() != fd)]

    def trace(self, event: str, info: dict[str, Any]) -> None:
        """httpcore's ``trace`` extension: a new connection's socket is watched from its first byte."""
        if event in ("connection.connect_tcp.complete", "connection.start_tls.complete"):
            self.watch(info.get("return_value"))

    def _expire(self) -> None:
        with self._lock:
            if self._over:
                return
            self.expired = True
            for sock in self._sockets:
                _shut(sock)


def _shut(sock: socket.socket) -> None:
    """End `sock` in both directions (a blocked read returns at once); the base class's method, so that a
    TLS socket keeps its state for the reader that is woken."""
    with contextlib.suppress(OSError):
        socket.socket.shutdown(sock, socket.SHUT_RDWR)


def _on_request(request: httpx.Request) -> None:
    transfer = _TRANSFER.get()
    if transfer is None:  # the client used outside `complete` (a test, a user's own call)
        return
    transfer.start(request)
    request.headers["accept-encoding"] = ", ".join(ACCEPTED_ENCODINGS)
    request.extensions["trace"] = transfer.trace


def _on_response(response: httpx.Response) -> None:
    """Before the body is read: put it behind `_BoundedBody` (which undoes the encoding itself, so httpx
    sees plain bytes), then refuse what is late, announced too large, or encoded as nobody asked."""
    transfer = _TRANSFER.get()
    if transfer is None:
        return
    sock = transfer.watch(response.extensions.get("network_stream"))
    encoding = response.headers.get("content-encoding", "identity").strip().lower() or "identity"
    status = f"HTTP {response.status_code}"
    response.stream = _BoundedBody(response.stream, transfer, sock, encoding, status)  # closed by httpx on a raise
    if encoding not in (*ACCEPTED_ENCODINGS, "identity"):
        hint = f"ive asks for {' or '.join(ACCEPTED_ENCODINGS)} only"
        raise _BodyRefused(f"sent a body in Content-Encoding {encoding!r} ({status})", hint)
    length = response.headers.get("content-length", "")
    if encoding == "identity" and length.isdigit() and int(length) > transfer.max_bytes:
        what = f"announced a reply of {int(length):,} bytes ({status}), over the {transfer.max_bytes:,}-byte cap"
        raise _BodyRefused(what, _TOO_LARGE)
    transfer.check()
    response.headers.pop("content-encoding", None)


class _BoundedBody(httpx.SyncByteStream):
    """A response body read under its transfer's deadline and cap, inflated here (gzip, deflate) at most
    `_PIECE` bytes at a time, so that a body is never held past the cap, however well it compresses."""

    def __init__(self, raw: Any, transfer: _Transfer, sock: socket.socket | None, encoding: str, status: str) -> None:
        self._raw = raw
        self._transfer = transfer
        self._sock = sock
        self._encoding = encoding
        self._status = status
        # gzip, or deflate in its zlib wrapper (the stream's header says which); raw deflate is tried on a miss
        self._inflater: Any = zlib.decompressobj(zlib.MAX_WBITS | 32) if encoding in ACCEPTED_ENCODINGS else None
        self._started = False

    def __iter__(self) -> Iterator[bytes]:
        read = 0
        try:
            for chunk in self._raw:
                self._transfer.check()
                for piece in self._inflated(chunk):
                    read += len(piece)
                    if read > self._transfer.max_bytes:
                        raise self._too_large()
                    yield piece
        except (httpx.HTTPError, OSError) as error:
            if self._transfer.expired:  # the timer shut the socket: say why
                raise httpx.ReadTimeout(f"no complete reply within {self._transfer.seconds:g} s") from error
            raise

    def _inflated(self, chunk: bytes) -> Iterator[bytes]:
        if self._inflater is None:
            yield chunk
            return
        started, self._started = self._started, True
        try:
            piece = self._inflater.decompress(chunk, _PIECE)
        except zlib.error as error:
            if started or self._encoding != "deflate":
                what = f"sent a {self._encoding} body that does not inflate ({self._status}): {error}"
                raise _BodyRefused(what, "a broken reply, not retried") from None
            self._inflater = zlib.decompressobj(-zlib.MAX_WBITS)  # deflate without its zlib wrapper, as some send
            piece = self._inflater.decompress(chunk, _PIECE)
        while piece:
            yield piece
            piece = self._inflater.decompress(self._inflater.unconsumed_tail, _PIECE)

    def _too_large(self) -> _BodyRefused:
        how = f", {self._encoding}-encoded" if self._inflater is not None else ""
        return _BodyRefused(
            f"sent a reply of more than {self._transfer.max_bytes:,} bytes ({self._status}{how})", _TOO_LARGE
        )

    def close(self) -> None:
        self._transfer.forget(self._sock)  # before the connection can go back to the pool
        self._raw.close()


def _cause(error: BaseException | None, kind: type[BaseException]) -> Any:
    """The first exception of type `kind` in `error`'s chain of causes (the SDK wraps what httpx raised)."""
    while error is not None:
        if isinstance(error, kind):
            return error
        error = error.__cause__ or error.__context__
    return None
