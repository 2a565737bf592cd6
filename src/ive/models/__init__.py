"""Model backends: one chat protocol, many implementations.

- `ChatModel` / `ChatRequest` / `Completion` (base): the protocol every backend implements.
- `OpenAIChatModel`: GPT-4o or any OpenAI-compatible server (vLLM, Ollama, llama.cpp server).
- `LlamaCppChatModel`: a GGUF model in process (extra ``local``, imported when one is made).
- `CachedChatModel`: record / replay of calls in SQLite (``model_cache.sqlite`` in a run directory).
- `ModelCallRecord` / `CallTotals` / `CallLog`: accounting of the agent's `ModelCall`s, as store rows.
- `from_spec("ollama:qwen2.5vl")`: a backend from the short spec a user writes; `default_spec()`.
- `explorer_grammar`, `describer_grammar`, `verifier_grammar`, `skill_grammar`: GBNF grammars for
  constrained decoding, for backends that `accepts_grammar`.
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
from .grammar import (
    GRID_CELLS,
    OBJECT,
    PAPER_SKILL_FORMS,
    PLACEMENT_RELATIONS,
    SkillForm,
    describer_grammar,
    explorer_grammar,
    skill_forms_of,
    skill_grammar,
    verifier_grammar,
)
from .llama_cpp_local import LlamaCppChatModel
from .openai_compat import GrammarMode, OpenAIChatModel
from .specs import DEFAULT_OPENAI_MODEL, BackendSpec, ModelSpecError, default_spec, from_spec, parse_spec

__all__ = [
    "CACHE_FILENAME",
    "DEFAULT_OPENAI_MODEL",
    "GRID_CELLS",
    "OBJECT",
    "PAPER_SKILL_FORMS",
    "PLACEMENT_RELATIONS",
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
    "SkillForm",
    "Usage",
    "accepts_grammar",
    "default_spec",
    "describe_request",
    "describer_grammar",
    "estimate_cost",
    "explorer_grammar",
    "from_spec",
    "messages_text",
    "parse_spec",
    "price_of",
    "request_key",
    "skill_forms_of",
    "skill_grammar",
    "verifier_grammar",
]
