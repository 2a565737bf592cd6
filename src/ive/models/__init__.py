"""Model backends: one chat protocol, many implementations.

- `ChatModel` / `ChatRequest` / `Completion` (base): the protocol every backend implements.
- `OpenAIChatModel`: GPT-4o or any OpenAI-compatible server (vLLM, Ollama, llama.cpp server).
- `LlamaCppChatModel`: a GGUF model in process (extra ``local``, imported when one is made).
- `CachedChatModel`: record / replay of calls in SQLite (``model_cache.sqlite`` in a run directory).
- `ModelCallRecord` / `CallTotals` / `CallLog`: accounting of the agent's `ModelCall`s, as store rows.
- `from_spec("ollama:qwen2.5vl")`: a backend from the short spec a user writes; `default_spec()`.
"""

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
from .specs import DEFAULT_OPENAI_MODEL, BackendSpec, ModelSpecError, default_spec, from_spec, parse_spec

__all__ = [
    "CACHE_FILENAME",
    "DEFAULT_OPENAI_MODEL",
    "PRICES_AS_OF",
    "PRICES_USD_PER_MILLION_TOKENS",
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
    "default_spec",
    "describe_request",
    "estimate_cost",
    "from_spec",
    "messages_text",
    "parse_spec",
    "price_of",
    "request_key",
]
