"""The IVE agent: the module protocols, the VLM-backed Describer, Explorer and Verifier, their prompts and parsers.

The loop, the symbolic reasoner and the baselines live beside these and use only `ive.agent.types`.
Nothing in this package knows about the simulator: it sees the world through `ive.world.Observation`
and acts through skills. Importing the package imports none of its modules: each name below is
loaded from its submodule on first use, so ``import ive.agent.types`` pays for the types alone.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .describer import VLMDescriber
    from .explorer import VLMExplorer, uses_cells
    from .parsing import (
        GraphReading,
        ReplyParseError,
        parse_describer_reply,
        parse_explorer_reply,
        parse_verifier_reply,
        read_describer_reply,
        read_graph,
    )
    from .prompting import PromptError, render
    from .types import (
        Describer,
        Explorer,
        ExplorerContext,
        Feedback,
        ModelCall,
        ModuleFailed,
        Proposal,
        RecordsCalls,
        Transition,
        Verdict,
        Verifier,
        VerifierContext,
    )
    from .verifier import VLMVerifier

_SUBMODULE_NAMES = {
    "describer": ("VLMDescriber",),
    "explorer": ("VLMExplorer", "uses_cells"),
    "parsing": (
        "GraphReading",
        "ReplyParseError",
        "parse_describer_reply",
        "parse_explorer_reply",
        "parse_verifier_reply",
        "read_describer_reply",
        "read_graph",
    ),
    "prompting": ("PromptError", "render"),
    "types": (
        "Describer",
        "Explorer",
        "ExplorerContext",
        "Feedback",
        "ModelCall",
        "ModuleFailed",
        "Proposal",
        "RecordsCalls",
        "Transition",
        "Verdict",
        "Verifier",
        "VerifierContext",
    ),
    "verifier": ("VLMVerifier",),
}
_LAZY = {name: module for module, names in _SUBMODULE_NAMES.items() for name in names}

__all__ = [
    "Describer",
    "Explorer",
    "ExplorerContext",
    "Feedback",
    "GraphReading",
    "ModelCall",
    "ModuleFailed",
    "PromptError",
    "Proposal",
    "RecordsCalls",
    "ReplyParseError",
    "Transition",
    "VLMDescriber",
    "VLMExplorer",
    "VLMVerifier",
    "Verdict",
    "Verifier",
    "VerifierContext",
    "parse_describer_reply",
    "parse_explorer_reply",
    "parse_verifier_reply",
    "read_describer_reply",
    "read_graph",
    "render",
    "uses_cells",
]


def __getattr__(name: str) -> Any:
    """Each public name, imported from its submodule on first use."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
