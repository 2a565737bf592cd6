"""Backend specs: the short strings a user or `ive compare` writes to name a model backend.

Grammar (``[...]`` optional)::

    gpt-4o | openai:MODEL[@URL]          OpenAI (needs OPENAI_API_KEY), or any server at URL
    ollama:MODEL[@URL]                   Ollama (default http://127.0.0.1:11434/v1)
    vllm:MODEL[@URL]                     vLLM (default http://127.0.0.1:8000/v1), grammars as structured outputs
    llama-server:MODEL[@URL]             llama.cpp / llama-cpp-python server (default :8080), GBNF grammars
    openai-compat:MODEL@URL              any other OpenAI-compatible server
    llamacpp:PATH.gguf[,mmproj=PATH]     a GGUF in process (extra ``local``), with a projector for images
    PATH.gguf                            the same
    replay:DIR_OR_FILE                   replay a recording: DIR/model_cache.sqlite, or the file itself

Model ids may contain colons and slashes (``ollama:qwen2.5vl:7b``, ``vllm:Qwen/Qwen2.5-VL-7B-Instruct``);
the URL follows the last ``@http://`` or ``@https://``. This module only parses specs and builds the
backend; it knows nothing of what the backends are asked.
"""

from __future__ import annotations

import inspect
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from .base import ChatModel, ModelError

BackendKind = Literal["openai", "ollama", "vllm", "openai-compat", "llama-server", "llamacpp", "replay"]

DEFAULT_URLS: dict[str, str] = {
    "ollama": "http://127.0.0.1:11434/v1",
    "vllm": "http://127.0.0.1:8000/v1",
    "llama-server": "http://127.0.0.1:8080/v1",
}
"""Where each local server listens by default (``MODEL@URL`` overrides it)."""

_GRAMMAR_MODES: dict[str, str | None] = {
    "openai": None,
    "ollama": None,  # Ollama takes JSON schemas only, no GBNF
    "vllm": "vllm",
    "openai-compat": None,
    "llama-server": "gbnf",
}

SPEC_HELP = (
    "expected one of: 'gpt-4o' or 'openai:MODEL' (needs OPENAI_API_KEY); 'ollama:MODEL[@URL]'; "
    "'vllm:MODEL[@URL]'; 'llama-server:MODEL[@URL]' (llama.cpp / llama-cpp-python server, with grammars); "
    "'openai-compat:MODEL@URL'; 'llamacpp:/path/model.gguf[,mmproj=/path/mmproj.gguf]' (in process, extra "
    "'local'); 'replay:RUN_DIR' (or a recording's .sqlite file)"
)

DEFAULT_OPENAI_MODEL = "gpt-4o"
"""The model the paper uses, and the default when ``OPENAI_API_KEY`` is set."""

_PROJECTOR = ",mmproj="


class ModelSpecError(ModelError, ValueError):
    """A backend spec that names no backend; the message lists the accepted forms."""


@dataclass(frozen=True)
class BackendSpec:
    """A parsed backend spec: which kind of backend, the model (id, GGUF path or recording), its
    server URL (servers only) and its multimodal projector (``llamacpp`` only)."""

    kind: BackendKind
    model: str
    base_url: str | None = None
    projector: str | None = None

    def __str__(self) -> str:
        if self.kind == "llamacpp":
            return f"llamacpp:{self.model}" + (f"{_PROJECTOR}{self.projector}" if self.projector else "")
        if self.kind == "replay":
            return f"replay:{self.model}"
        if self.base_url is None or self.base_url == DEFAULT_URLS.get(self.kind):
            return f"{self.kind}:{self.model}"
        return f"{self.kind}:{self.model}@{self.base_url}"


def parse_spec(spec: str) -> BackendSpec:
    """Read a backend spec (see the module docstring); the inverse of ``str(BackendSpec)``.

    A bare name is an OpenAI model, a bare ``*.gguf`` path an in-process llama.cpp model. Model
    ids may contain colons (``ollama:qwen2.5vl:7b``); the server URL follows the last ``@http``.

    Raises:
        ModelSpecError: for an empty spec, an unknown kind, a missing model or a missing URL.
    """
    text = spec.strip()
    if not text:
        raise ModelSpecError(f"empty model spec; {SPEC_HELP}")
    kind, sep, rest = text.partition(":")
    if not sep or kind not in (*_GRAMMAR_MODES, "llamacpp", "replay"):
        if text.lower().endswith(".gguf") or _PROJECTOR in text:
            return _llamacpp(text, spec)
        if sep and kind not in ("http", "https") and "/" not in kind:
            raise ModelSpecError(f"unknown model backend {kind!r} in spec {spec!r}; {SPEC_HELP}")
        if "@" in text or "/" in text:
            raise ModelSpecError(f"cannot read model spec {spec!r}; {SPEC_HELP}")
        return BackendSpec("openai", text)
    if kind in ("llamacpp", "replay"):
        if not rest.strip():
            raise ModelSpecError(f"spec {spec!r} needs a path after '{kind}:'; {SPEC_HELP}")
        return _llamacpp(rest, spec) if kind == "llamacpp" else BackendSpec("replay", rest.strip())
    model, url = _split_url(rest)
    if not model:
        raise ModelSpecError(f"spec {spec!r} names no model after '{kind}:'; {SPEC_HELP}")
    if kind == "openai":
        return BackendSpec("openai", model, url)
    if url is None:
        url = DEFAULT_URLS.get(kind)
        if url is None:
            raise ModelSpecError(f"spec {spec!r} needs a server URL: '{kind}:{model}@http://HOST:PORT/v1'")
    return BackendSpec(kind, model, url)  # type: ignore[arg-type]


def _llamacpp(rest: str, spec: str) -> BackendSpec:
    model, sep, projector = rest.partition(_PROJECTOR)
    model, projector = model.strip(), projector.strip()
    if not model or (sep and not projector):
        raise ModelSpecError(f"spec {spec!r} needs a GGUF path (and a projector path after ',mmproj='); {SPEC_HELP}")
    return BackendSpec("llamacpp", model, projector=projector or None)


def _split_url(rest: str) -> tuple[str, str | None]:
    index = max(rest.rfind("@http://"), rest.rfind("@https://"))
    if index < 0:
        if "@" in rest:
            raise ModelSpecError(f"the server URL in {rest!r} must start with http:// or https://")
        return rest.strip(), None
    return rest[:index].strip(), rest[index + 1 :].strip().rstrip("/")


def from_spec(spec: str | BackendSpec, **options: Any) -> ChatModel:
    """The backend a spec names, built with `options` passed to its constructor.

    ``from_spec("gpt-4o")`` needs ``OPENAI_API_KEY``; ``from_spec("ollama:qwen2.5vl")`` talks to a
    local Ollama; ``from_spec("replay:runs/r1")`` replays the calls recorded in that run directory.
    Options are the backend's keyword arguments: `OpenAIChatModel`'s (``timeout=``,
    ``max_retries=``, ``grammar=``, ``api_key=``...), `LlamaCppChatModel`'s (``n_ctx=``,
    ``chat_format=``...) or `CachedChatModel`'s (``model_name=``).

    Raises:
        ModelSpecError: the spec names no backend, or an option does not apply to that backend.
        ModelError: the backend cannot be set up (no key, no recording, llama-cpp-python missing).
    """
    parsed = parse_spec(spec) if isinstance(spec, str) else spec
    if parsed.kind == "replay":
        from .cache import CachedChatModel

        _check_options(CachedChatModel, options, parsed, fixed=("inner", "path", "mode"))
        return CachedChatModel(None, Path(parsed.model), mode="replay", **options)
    if parsed.kind == "llamacpp":
        from .llama_cpp_local import LlamaCppChatModel

        _check_options(LlamaCppChatModel, options, parsed, fixed=("model_path",))
        if parsed.projector is not None:
            options.setdefault("clip_model_path", parsed.projector)
        return LlamaCppChatModel(parsed.model, **options)
    from .openai_compat import OpenAIChatModel

    _check_options(OpenAIChatModel, options, parsed, fixed=("model", "base_url"))
    options.setdefault("grammar", _GRAMMAR_MODES[parsed.kind])
    return OpenAIChatModel(parsed.model, base_url=parsed.base_url, **options)


def default_spec(environ: Mapping[str, str] = os.environ) -> str | None:
    """The backend to use when the user names none: GPT-4o when ``OPENAI_API_KEY`` is set, else None
    (the caller then runs the offline symbolic reasoner, which needs no model)."""
    return DEFAULT_OPENAI_MODEL if environ.get("OPENAI_API_KEY", "").strip() else None


def _check_options(backend: type, options: Mapping[str, Any], spec: BackendSpec, fixed: tuple[str, ...]) -> None:
    """A clear error for an option the backend does not take (or one the spec itself sets)."""
    accepted = [name for name in inspect.signature(backend.__init__).parameters if name not in ("self", *fixed)]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ModelSpecError(
            f"option{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} do{'' if len(unknown) > 1 else 'es'} "
            f"not apply to {spec.kind} backend {str(spec)!r}; it takes {', '.join(accepted)}"
        )
