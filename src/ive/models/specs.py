"""Backend specs: the short strings a user or `ive compare` writes to name a model backend, and the
registry of backend kinds they name.

Grammar (``[...]`` optional)::

    gpt-4o | openai:MODEL[@URL]          OpenAI (needs OPENAI_API_KEY), or any server at URL
    ollama:MODEL[@URL]                   Ollama (default http://127.0.0.1:11434/v1)
    vllm:MODEL[@URL]                     vLLM (default http://127.0.0.1:8000/v1), grammars as structured outputs
    llama-server:MODEL[@URL]             llama.cpp / llama-cpp-python server (default :8080), GBNF grammars
    openai-compat:MODEL@URL              any other OpenAI-compatible server
    llamacpp:PATH.gguf[,mmproj=PATH]     a GGUF in process (extra ``local``), with a projector for images
    llamacpp:gemma3-270m                 a GGUF a PyPI package ships, by name (`llama_cpp_local.PACKAGED_MODELS`)
    PATH.gguf                            the same
    replay:DIR_OR_FILE                   replay a recording: DIR/model_cache.sqlite, or the file itself

Model ids may contain colons and slashes (``ollama:qwen2.5vl:7b``, ``vllm:Qwen/Qwen2.5-VL-7B-Instruct``);
the URL follows the last ``@http://`` or ``@https://``.

Each kind is one `Backend` in a registry: how its spec reads (a server's ``MODEL[@URL]`` or a
``PATH``), its default URL, how its server takes grammars, its help line, and the function that
builds it. The built-in kinds are registered with `register_backend`, the same call outside code
uses to add one::

    register_backend(Backend("lmstudio", build_openai_compatible, default_url="http://127.0.0.1:1234/v1",
                             help="LM Studio"))

`check_spec` checks a spec as far as can be done without building its backend (an API key for
OpenAI, llama-cpp-python and the GGUF file for ``llamacpp``, a readable recording for ``replay``), so
a run can refuse a spec before it creates anything; `connection_options` gives the ``timeout`` and
``max_retries`` options to the backends that take them; `has_price` says whether a spec's calls cost
anything ive can count (what ``--max-cost`` can enforce).

This module only parses specs and builds the backend; it knows nothing of what the backends are
asked, and it imports a backend's SDK only when that backend is built.
"""

from __future__ import annotations

import importlib.util
import inspect
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from ive.registry import Registry

from .base import ChatModel, ModelError

DEFAULT_OPENAI_MODEL = "gpt-4o"
"""The model the paper uses, and the default when ``OPENAI_API_KEY`` is set."""

_PROJECTOR = ",mmproj="
_BARE_NAME_KIND = "openai"
"""The kind a bare model name (``gpt-4o``) names."""
_BARE_GGUF_KIND = "llamacpp"
"""The kind a bare ``*.gguf`` path (or one with ``,mmproj=``) names."""


class ModelSpecError(ModelError, ValueError):
    """A backend spec that names no backend; the message lists the accepted forms."""


@dataclass(frozen=True)
class BackendSpec:
    """A parsed backend spec: which kind of backend, the model (id, GGUF path or recording), its
    server URL (servers only) and its multimodal projector (``llamacpp`` only)."""

    kind: str
    model: str
    base_url: str | None = None
    projector: str | None = None

    def __str__(self) -> str:
        backend = BACKENDS.get(self.kind)
        if backend is not None and backend.takes == "path":
            return f"{self.kind}:{self.model}" + (f"{_PROJECTOR}{self.projector}" if self.projector else "")
        if self.base_url is None or (backend is not None and self.base_url == backend.default_url):
            return f"{self.kind}:{self.model}"
        return f"{self.kind}:{self.model}@{self.base_url}"


BuildBackend = Callable[..., ChatModel]
"""``build(spec: BackendSpec, **options) -> ChatModel``: makes the backend a parsed spec names,
with the caller's options (the backend's keyword arguments)."""


@dataclass(frozen=True)
class Backend:
    """One kind of model backend: how its spec reads and how it is built.

    Args:
        kind: the spec prefix (``"ollama"`` in ``ollama:MODEL``); letters, digits, ``-`` and ``_``.
        build: ``build(spec, **options) -> ChatModel``. It should import its SDK inside, so that
            registering costs nothing. A build without ``**options`` gets a `ModelSpecError` for
            an option it does not name, before it is called.
        default_url: a server's URL when the spec gives none (``takes="server"`` only).
        grammar: how the server takes a request's grammar (an ``OpenAIChatModel`` ``GrammarMode``:
            ``"gbnf"``, ``"vllm"``...), the default of ``grammar=`` for `build_openai_compatible`.
        needs_url: the spec must give ``@URL`` (a server with no default, ``openai-compat``).
        takes: ``"server"``: ``KIND:MODEL[@URL]``; ``"path"``: ``KIND:PATH``, a file or directory.
        projector: a path may be followed by ``,mmproj=PATH`` (``takes="path"`` only).
        help: what the kind is, for the help line of every spec error (``"needs OPENAI_API_KEY"``).
        check: ``check(spec)`` raises `ModelError` when the backend could not be built (a missing key,
            package or file) without building it; None checks nothing beyond parsing.
    """

    kind: str
    build: BuildBackend
    default_url: str | None = None
    grammar: str | None = None
    needs_url: bool = False
    takes: Literal["server", "path"] = "server"
    projector: bool = False
    help: str = ""
    check: Callable[[BackendSpec], None] | None = None

    def __post_init__(self) -> None:
        if not self.kind or not self.kind.replace("-", "").replace("_", "").isalnum():
            raise ValueError(f"a backend kind is letters, digits, '-' and '_'; got {self.kind!r}")
        if self.kind.lower() in ("http", "https"):
            raise ValueError(f"{self.kind!r} cannot be a backend kind: it would read as a URL")
        if self.takes not in ("server", "path"):
            raise ValueError(f"backend {self.kind!r}: takes must be 'server' or 'path', got {self.takes!r}")
        if self.takes == "path" and (self.default_url or self.needs_url):
            raise ValueError(f"backend {self.kind!r} takes a path, so it has no URL (default_url, needs_url)")
        if self.takes == "server" and self.projector:
            raise ValueError(f"backend {self.kind!r} takes a server, so it has no projector path")
        if self.needs_url and self.default_url:
            raise ValueError(f"backend {self.kind!r} has a default URL, so it cannot need one (needs_url)")
        if not callable(self.build):
            raise ValueError(f"backend {self.kind!r}: build must be callable, got {self.build!r}")

    @property
    def form(self) -> str:
        """The spec form of this kind, as the help line shows it (``ollama:MODEL[@URL]``)."""
        if self.takes == "path":
            return f"{self.kind}:PATH" + (f"[{_PROJECTOR}PATH]" if self.projector else "")
        return f"{self.kind}:MODEL" + ("@URL" if self.needs_url else "[@URL]")

    def describe(self) -> str:
        """The help line's entry for this kind: its form and what it is (``'ollama:MODEL[@URL]'``)."""
        return f"'{self.form}'" + (f" ({self.help})" if self.help else "")


BACKENDS: Registry[Backend] = Registry("model backend", lambda backend: backend.describe())
"""Every registered kind of model backend, by spec prefix (`ive list models`)."""


def register_backend(backend: Backend) -> Backend:
    """Add a kind of backend, so `parse_spec` reads ``KIND:...`` and `from_spec` builds it.

    Returns the backend (so it can be kept for reference). Raises ValueError when the kind is
    registered already: a kind names one backend, and a second registration is a mistake.
    """
    if not isinstance(backend, Backend):
        raise TypeError(f"register_backend takes a Backend, got {type(backend).__name__}")
    if backend.kind in BACKENDS:
        raise ValueError(
            f"model backend {backend.kind!r} is registered already (as {BACKENDS[backend.kind].build!r}, "
            f"{BACKENDS.origin(backend.kind)}); choose another kind"
        )
    return BACKENDS.register(backend.kind, backend, stacklevel=2)


def backends() -> Mapping[str, Backend]:
    """Every registered kind of backend, by kind, in the order they were registered (a copy)."""
    return dict(BACKENDS)


def spec_help() -> str:
    """The accepted spec forms, one entry per registered kind: the tail of every `ModelSpecError`."""
    bare = {_BARE_NAME_KIND: f"'{DEFAULT_OPENAI_MODEL}' or ", _BARE_GGUF_KIND: "'PATH.gguf' or "}
    entries = (bare.get(kind, "") + backend.describe() for kind, backend in BACKENDS.items())
    return "expected one of: " + "; ".join(entries)


def __getattr__(name: str) -> Any:
    """`SPEC_HELP`: the help line as a name, computed from the registry when read."""
    if name == "SPEC_HELP":
        return spec_help()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# --- parsing --------------------------------------------------------------------------------------


def parse_spec(spec: str) -> BackendSpec:
    """Read a backend spec (see the module docstring); the inverse of ``str(BackendSpec)``.

    A bare name is an OpenAI model, a bare ``*.gguf`` path an in-process llama.cpp model. Model
    ids may contain colons (``ollama:qwen2.5vl:7b``); the server URL follows the last ``@http``.

    Raises:
        ModelSpecError: for an empty spec, an unknown kind, a missing model or a missing URL.
    """
    text = spec.strip()
    if not text:
        raise ModelSpecError(f"empty model spec; {spec_help()}")
    kind, sep, rest = text.partition(":")
    backend = BACKENDS.get(kind) if sep else None
    if backend is None:
        return _parse_bare(text, spec)
    if backend.takes == "path":
        return _parse_path(backend, rest, spec)
    return _parse_server(backend, rest, spec)


def _parse_bare(text: str, spec: str) -> BackendSpec:
    """A spec with no registered kind: a GGUF path, an OpenAI model name, or a mistake."""
    if text.lower().endswith(".gguf") or _PROJECTOR in text:
        return _parse_path(BACKENDS[_BARE_GGUF_KIND], text, spec)
    kind, sep, _ = text.partition(":")
    if sep and kind not in ("http", "https") and "/" not in kind:
        raise ModelSpecError(f"unknown model backend {kind!r} in spec {spec!r}; {spec_help()}")
    if "@" in text or "/" in text:
        raise ModelSpecError(f"cannot read model spec {spec!r}; {spec_help()}")
    return BackendSpec(_BARE_NAME_KIND, text)


def _parse_path(backend: Backend, rest: str, spec: str) -> BackendSpec:
    if not rest.strip():
        raise ModelSpecError(f"spec {spec!r} needs a path after '{backend.kind}:'; {spec_help()}")
    if not backend.projector:
        return BackendSpec(backend.kind, rest.strip())
    model, sep, projector = rest.partition(_PROJECTOR)
    model, projector = model.strip(), projector.strip()
    if not model or (sep and not projector):
        raise ModelSpecError(f"spec {spec!r} needs a GGUF path (and a projector path after ',mmproj='); {spec_help()}")
    return BackendSpec(backend.kind, model, projector=projector or None)


def _parse_server(backend: Backend, rest: str, spec: str) -> BackendSpec:
    model, url = _split_url(rest)
    if not model:
        raise ModelSpecError(f"spec {spec!r} names no model after '{backend.kind}:'; {spec_help()}")
    url = url or backend.default_url
    if url is None and backend.needs_url:
        raise ModelSpecError(f"spec {spec!r} needs a server URL: '{backend.kind}:{model}@http://HOST:PORT/v1'")
    return BackendSpec(backend.kind, model, url)


def _split_url(rest: str) -> tuple[str, str | None]:
    index = max(rest.rfind("@http://"), rest.rfind("@https://"))
    if index < 0:
        if "@" in rest:
            raise ModelSpecError(f"the server URL in {rest!r} must start with http:// or https://")
        return rest.strip(), None
    return rest[:index].strip(), rest[index + 1 :].strip().rstrip("/")


# --- building -------------------------------------------------------------------------------------


def from_spec(spec: str | BackendSpec, **options: Any) -> ChatModel:
    """The backend a spec names, built with `options` passed to its constructor.

    ``from_spec("gpt-4o")`` needs ``OPENAI_API_KEY``; ``from_spec("ollama:qwen2.5vl")`` talks to a
    local Ollama; ``from_spec("replay:runs/r1")`` replays the calls recorded in that run directory.
    Options are the backend's keyword arguments: `OpenAIChatModel`'s (``timeout=``,
    ``max_retries=``, ``grammar=``, ``api_key=``...), `LlamaCppChatModel`'s (``n_ctx=``,
    ``chat_format=``...), `CachedChatModel`'s (``model_name=``) or a registered build's.

    Raises:
        ModelSpecError: the spec names no backend, or an option does not apply to that backend.
        ModelError: the backend cannot be set up (no key, no recording, llama-cpp-python missing).
    """
    parsed = parse_spec(spec) if isinstance(spec, str) else spec
    backend = BACKENDS.get(parsed.kind)
    if backend is None:
        raise ModelSpecError(f"unknown model backend {parsed.kind!r} in spec {str(parsed)!r}; {spec_help()}")
    if not _takes_any_keyword(backend.build):
        _check_options(backend.build, options, parsed, fixed=_positional_names(backend.build)[:1])
    return backend.build(parsed, **options)


def build_openai_compatible(spec: BackendSpec, **options: Any) -> ChatModel:
    """An `OpenAIChatModel` for a server kind: the spec's model and URL, the kind's grammar mode."""
    from .openai_compat import OpenAIChatModel

    _check_options(OpenAIChatModel, options, spec, fixed=("model", "base_url"))
    backend = BACKENDS.get(spec.kind)
    options.setdefault("grammar", backend.grammar if backend is not None else None)
    return OpenAIChatModel(spec.model, base_url=spec.base_url, **options)


def build_llama_cpp(spec: BackendSpec, **options: Any) -> ChatModel:
    """A `LlamaCppChatModel` for the spec's GGUF path (and projector); imports llama-cpp-python."""
    from .llama_cpp_local import LlamaCppChatModel

    _check_options(LlamaCppChatModel, options, spec, fixed=("model_path",))
    if spec.projector is not None:
        options.setdefault("clip_model_path", spec.projector)
    return LlamaCppChatModel(spec.model, **options)


def build_replay(spec: BackendSpec, **options: Any) -> ChatModel:
    """A `CachedChatModel` replaying the recording at the spec's path (a run directory or the file)."""
    from .cache import CachedChatModel

    _check_options(CachedChatModel, options, spec, fixed=("inner", "path", "mode"))
    return CachedChatModel(None, Path(spec.model), mode="replay", **options)


def check_spec(spec: str | BackendSpec) -> BackendSpec:
    """Check `spec` as far as can be done without building its backend; returns it parsed.

    It must read (`parse_spec`), and its kind's `Backend.check` must pass: OpenAI needs a key (unless a
    URL is given), ``llamacpp`` needs llama-cpp-python and its GGUF files, ``replay`` a readable
    recording. Nothing is connected to and no model is loaded.

    Raises:
        ModelSpecError: the spec names no backend.
        ModelError: the backend could not be set up; the message says what is missing.
    """
    parsed = parse_spec(spec) if isinstance(spec, str) else spec
    backend = BACKENDS.get(parsed.kind)
    if backend is None:
        raise ModelSpecError(f"unknown model backend {parsed.kind!r} in spec {str(parsed)!r}; {spec_help()}")
    if backend.check is not None:
        backend.check(parsed)
    return parsed


def connection_options(
    spec: str | BackendSpec, *, timeout: float | None = None, retries: int | None = None
) -> dict[str, Any]:
    """The options of `from_spec` that set a request's timeout (s) and its retries, for a backend that takes
    them (the OpenAI-compatible servers: ``timeout``, ``max_retries``); empty for one that does not (llama.cpp
    in process, a replay) and for the values left None."""
    parsed = parse_spec(spec) if isinstance(spec, str) else spec
    backend = BACKENDS.get(parsed.kind)
    if backend is None:
        return {}
    wanted = {"timeout": timeout, "max_retries": retries}
    if backend.build is build_openai_compatible:
        accepted = set(wanted)
    elif _takes_any_keyword(backend.build):
        accepted = set()
    else:
        accepted = set(inspect.signature(backend.build).parameters) & set(wanted)
    return {name: value for name, value in wanted.items() if name in accepted and value is not None}


def has_price(spec: str | BackendSpec) -> bool:
    """Whether the calls of `spec`'s backend cost anything ive can count: a server's model with a list price
    (`ive.models.accounting.price_of`: ``gpt-4o``, or ``openai-compat:gpt-4o@URL`` behind a proxy; a call is
    priced by the model its reply names). Local models (``ollama:qwen2.5vl``), llama.cpp in process and
    replays (nothing is spent again) cost $0 here; their calls still count."""
    from .accounting import price_of

    parsed = parse_spec(spec) if isinstance(spec, str) else spec
    backend = BACKENDS.get(parsed.kind)
    return backend is not None and backend.takes == "server" and price_of(parsed.model) is not None


def _check_openai(spec: BackendSpec) -> None:
    """OpenAI itself needs a key: ``OPENAI_API_KEY`` (a server given as a URL, or ``OPENAI_BASE_URL``, does not)."""
    if spec.base_url is not None or os.environ.get("OPENAI_BASE_URL", "").strip():
        return
    if not os.environ.get("OPENAI_API_KEY", "").strip():
        raise ModelError(
            f"model {spec.model!r} is OpenAI's and there is no API key: set OPENAI_API_KEY, or use a local "
            "OpenAI-compatible server instead, e.g. --model ollama:qwen2.5vl or vllm:MODEL@http://127.0.0.1:8000/v1"
        )


def _check_llama_cpp(spec: BackendSpec) -> None:
    """llama-cpp-python must be importable, and the GGUF (and its projector) must be files."""
    if importlib.util.find_spec("llama_cpp") is None:
        raise ModelError(
            "the in-process llama.cpp backend needs llama-cpp-python: pip install 'ive[local]' "
            "(or: pip install 'llama-cpp-python[server]>=0.3,<0.4')"
        )
    from .llama_cpp_local import check_model  # a path, or a packaged model's name (llamacpp:gemma3-270m)

    check_model(spec.model)
    if spec.projector is not None and not Path(spec.projector).expanduser().is_file():
        raise ModelError(f"no projector file at {spec.projector}")


def _check_replay(spec: BackendSpec) -> None:
    """The recording must exist and read as one (opened read-only, then closed)."""
    from .cache import _open_for_replay, resolve_cache_path

    _open_for_replay(resolve_cache_path(Path(spec.model))).close()


def default_spec(environ: Mapping[str, str] = os.environ) -> str | None:
    """The backend to use when the user names none: GPT-4o when ``OPENAI_API_KEY`` is set, else None
    (the caller then runs the offline symbolic reasoner, which needs no model)."""
    return DEFAULT_OPENAI_MODEL if environ.get("OPENAI_API_KEY", "").strip() else None


_NAMED = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)


def _takes_any_keyword(target: Callable[..., Any]) -> bool:
    """Whether `target` takes ``**options`` (then it checks its own), or has no signature to check against."""
    try:
        parameters = inspect.signature(target).parameters.values()
    except (TypeError, ValueError):
        return True
    return any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters)


def _positional_names(target: Callable[..., Any]) -> tuple[str, ...]:
    kinds = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    return tuple(name for name, p in inspect.signature(target).parameters.items() if p.kind in kinds)


def _check_options(
    target: Callable[..., Any], options: Mapping[str, Any], spec: BackendSpec, fixed: tuple[str, ...]
) -> None:
    """A clear error for an option the backend (a class or a build) does not take, or one the spec sets."""
    parameters = inspect.signature(target).parameters.items()
    accepted = [name for name, p in parameters if p.kind in _NAMED and name not in fixed]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ModelSpecError(
            f"option{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} do{'' if len(unknown) > 1 else 'es'} "
            f"not apply to {spec.kind} backend {str(spec)!r}; it takes {', '.join(accepted) or 'none'}"
        )


# --- the built-in kinds ---------------------------------------------------------------------------

register_backend(Backend("openai", build_openai_compatible, help="needs OPENAI_API_KEY", check=_check_openai))
register_backend(  # Ollama takes JSON schemas only, no GBNF: no grammar mode
    Backend("ollama", build_openai_compatible, default_url="http://127.0.0.1:11434/v1")
)
register_backend(
    Backend(
        "vllm",
        build_openai_compatible,
        default_url="http://127.0.0.1:8000/v1",
        grammar="vllm",
        help="grammars as structured outputs",
    )
)
register_backend(
    Backend(
        "llama-server",
        build_openai_compatible,
        default_url="http://127.0.0.1:8080/v1",
        grammar="gbnf",
        help="llama.cpp / llama-cpp-python server, with grammars",
    )
)
register_backend(
    Backend("openai-compat", build_openai_compatible, needs_url=True, help="any other OpenAI-compatible server")
)
register_backend(
    Backend(
        "llamacpp",
        build_llama_cpp,
        takes="path",
        projector=True,
        help="a GGUF in process, extra 'local'",
        check=_check_llama_cpp,
    )
)
register_backend(
    Backend(
        "replay",
        build_replay,
        takes="path",
        help="a run directory or a recording's .sqlite file",
        check=_check_replay,
    )
)
