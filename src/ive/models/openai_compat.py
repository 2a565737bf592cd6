"""The OpenAI-compatible backend: GPT-4o, or any vLLM / Ollama / llama.cpp server, via the `openai` SDK.

Retries are this module's own bounded loop (the SDK's are switched off, so the two never stack).
A reply longer than `MAX_REPLY_CHARS` is cut to it before anyone stores or re-sends it, and a call
that fails still reports how long it took (`ModelError.latency_s`). It knows nothing of prompts or
parsing: a `ChatRequest` goes out, a `Completion` comes back.
"""

from __future__ import annotations

import base64
import contextlib
import logging
import os
import time
from collections.abc import Callable, Mapping
from typing import Any, Literal

import openai

from .accounting import estimate_cost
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
        timeout: seconds allowed for one HTTP request (`ive explore --timeout`).
        max_retries: further attempts after a 408/409/429/5xx, a timeout or a refused connection
            (`ive explore --retries`)
            (so at most ``max_retries + 1`` requests), waiting ``backoff_s * 2**attempt`` seconds
            (capped at ``max_backoff_s``, or the server's ``Retry-After`` when it gives one).
        grammar: how to send `ChatRequest.grammar` (see `GrammarMode`); None: never sent.
        extra_body: further fields for every request body (server-specific sampling options).
        client: an `openai.OpenAI` to use instead of building one (its own retries are switched off).
        max_reply_chars: a longer reply is cut to this many characters (`finish_reason` ``length``).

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
    ) -> None:
        if max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {max_retries}")
        if not timeout > 0:
            raise ValueError(f"timeout must be a positive number of seconds, got {timeout}")
        if max_reply_chars < 1:
            raise ValueError(f"max_reply_chars must be at least 1, got {max_reply_chars}")
        self.max_reply_chars = max_reply_chars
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
                api_key=_resolve_key(api_key, base_url, env_url), base_url=self.base_url, timeout=timeout, max_retries=0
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
            response = self._create_with_retries(kwargs)
            latency = time.perf_counter() - started
            return self._completion_of(response, latency)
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
        attempts = self.max_retries + 1
        for attempt in range(attempts):
            try:
                return self.client.chat.completions.create(**kwargs)
            except openai.APIError as error:
                if not _retryable(error) or attempt == attempts - 1:
                    raise self._model_error(error, attempt + 1) from error
                wait = self._backoff(attempt, error)
                logger.warning("%r: %s; retry %d/%d in %.1fs", self, _describe(error), attempt + 1, attempts - 1, wait)
                self._sleep(wait)
            except ValueError as error:  # a 200 whose body is broken JSON (json.JSONDecodeError)
                raise ModelError(
                    f"{self.base_url or 'the OpenAI API'} sent a reply that is not chat-completion JSON for model "
                    f"{self.model!r}: {error}"
                ) from error
        raise AssertionError("unreachable")  # pragma: no cover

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
        if isinstance(error, openai.APIConnectionError):  # includes timeouts
            what = "timed out" if isinstance(error, openai.APITimeoutError) else "is unreachable"
            return ModelError(
                f"model server {where} {what}{tries} (model {self.model!r}): start the server, or set base_url "
                "to a running OpenAI-compatible server, or OPENAI_API_KEY for OpenAI"
            )
        return ModelError(f"{where} failed for model {self.model!r}{tries}: {_describe(error)}")

    # --- the response ---------------------------------------------------------------------------

    def _completion_of(self, response: Any, latency: float) -> Completion:
        if not getattr(response, "choices", None):
            got = repr(response)[:200]
            raise ModelError(
                f"{self.base_url or 'the OpenAI API'} returned no choices for model {self.model!r} (got {got}): "
                "is base_url an OpenAI-compatible /v1 endpoint?"
            )
        choice = response.choices[0]
        text = (choice.message.content if choice.message is not None else None) or ""
        finish_reason = choice.finish_reason or ""
        if not isinstance(text, str):
            text = str(text)
        if len(text) > self.max_reply_chars:
            if not self._warned_long:  # once per backend: a server that sends one endless reply sends many
                logger.warning("%r: a reply of %d characters was cut to %d", self, len(text), self.max_reply_chars)
                self._warned_long = True
            text, finish_reason = cap_reply(text, self.max_reply_chars), "length"
        details = getattr(response.usage, "prompt_tokens_details", None)  # OpenAI's prompt caching
        usage = Usage(
            prompt_tokens=int(getattr(response.usage, "prompt_tokens", 0) or 0),
            completion_tokens=int(getattr(response.usage, "completion_tokens", 0) or 0),
            cached_prompt_tokens=int(getattr(details, "cached_tokens", 0) or 0),
        )
        model = getattr(response, "model", None) or self.model
        return Completion(
            text=text,
            model=model,
            usage=usage,
            latency_s=latency,
            cost_usd=estimate_cost(model, usage),
            finish_reason=finish_reason,
        )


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
