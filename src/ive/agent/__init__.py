"""The IVE agent: the module protocols, the VLM-backed Describer, Explorer and Verifier, their prompts and parsers.

The loop, the symbolic reasoner and the baselines live beside these and use only `ive.agent.types`.
Nothing in this package knows about the simulator: it sees the world through `ive.world.Observation`
and acts through skills.
"""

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
