"""Model backends: one chat protocol, many implementations.

- `ChatModel` / `ChatRequest` / `Completion` (base): the protocol every backend implements.
- `OpenAIChatModel`: GPT-4o or any OpenAI-compatible server (vLLM, Ollama, llama.cpp server).
- `LlamaCppChatModel`: a GGUF model in process (extra ``local``, imported when one is made).
- `CachedChatModel`: record / replay of calls in SQLite (``model_cache.sqlite`` in a run directory).
- `ModelCallRecord` / `CallTotals` / `CallLog`: accounting of the agent's `ModelCall`s, as store rows.
- `from_spec("ollama:qwen2.5vl")`: a backend from the short spec a user writes; `default_spec()`;
  `register_backend(Backend(...))` adds a kind of spec, `backends()` lists them.

Importing this package imports nothing else: each name is loaded from its submodule on first use,
so ``import ive.models`` (or ``ive.models.base``) never pays for the ``openai`` SDK or llama.cpp.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .accounting import (
        PRICES_AS_OF,
        PRICES_USD_PER_MILLION_TOKENS,
        CallLog,
        CallTotals,
        ModelCallRecord,
        ModuleCall,
        estimate_cost,
        messages_text,
        price_of,
    )
    from .base import ChatModel, ChatRequest, Completion, ImagePart, Message, ModelError, Usage, accepts_grammar
    from .cache import CACHE_FILENAME, CachedChatModel, CacheMode, ReplayMissError, describe_request, request_key
    from .llama_cpp_local import LlamaCppChatModel
    from .openai_compat import GrammarMode, OpenAIChatModel
    from .specs import (
        DEFAULT_OPENAI_MODEL,
        Backend,
        BackendSpec,
        ModelSpecError,
        backends,
        build_openai_compatible,
        default_spec,
        from_spec,
        parse_spec,
        register_backend,
    )

_SUBMODULE_NAMES = {
    "accounting": (
        "PRICES_AS_OF",
        "PRICES_USD_PER_MILLION_TOKENS",
        "CallLog",
        "CallTotals",
        "ModelCallRecord",
        "ModuleCall",
        "estimate_cost",
        "messages_text",
        "price_of",
    ),
    "base": (
        "ChatModel",
        "ChatRequest",
        "Completion",
        "ImagePart",
        "Message",
        "ModelError",
        "Usage",
        "accepts_grammar",
    ),
    "cache": ("CACHE_FILENAME", "CachedChatModel", "CacheMode", "ReplayMissError", "describe_request", "request_key"),
    "llama_cpp_local": ("LlamaCppChatModel",),
    "openai_compat": ("GrammarMode", "OpenAIChatModel"),
    "specs": (
        "DEFAULT_OPENAI_MODEL",
        "Backend",
        "BackendSpec",
        "ModelSpecError",
        "backends",
        "build_openai_compatible",
        "default_spec",
        "from_spec",
        "parse_spec",
        "register_backend",
    ),
}
_LAZY = {name: module for module, names in _SUBMODULE_NAMES.items() for name in names}

__all__ = [
    "CACHE_FILENAME",
    "DEFAULT_OPENAI_MODEL",
    "PRICES_AS_OF",
    "PRICES_USD_PER_MILLION_TOKENS",
    "Backend",
    "BackendSpec",
    "CacheMode",
    "CachedChatModel",
    "CallLog",
    "ModelCallRecord",
    "CallTotals",
    "ChatModel",
    "ChatRequest",
    "Completion",
    "GrammarMode",
    "ImagePart",
    "LlamaCppChatModel",
    "Message",
    "ModelError",
    "ModelSpecError",
    "ModuleCall",
    "OpenAIChatModel",
    "ReplayMissError",
    "Usage",
    "accepts_grammar",
    "backends",
    "build_openai_compatible",
    "default_spec",
    "describe_request",
    "estimate_cost",
    "from_spec",
    "messages_text",
    "parse_spec",
    "price_of",
    "register_backend",
    "request_key",
]


def __getattr__(name: str) -> Any:
    """Each public name, imported from its submodule on first use (``openai_compat`` imports the SDK)."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
