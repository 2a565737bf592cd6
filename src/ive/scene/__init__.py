"""Scene graphs, their text format, edit distance and the exploration memory.

Pure Python and NumPy: nothing here knows about simulators, robots or models.
"""

from .distance import edit_distance
from .graph import (
    DEFAULT_RELATIONS,
    NEAR,
    STACKED_ON,
    Relation,
    RelationVocabulary,
    SceneGraph,
    SceneGraphError,
    SceneGraphParseError,
    parse_recorded,
)
from .memory import Memory, MemoryStoreError, Retrieved, TransitionRecord

__all__ = [
    "DEFAULT_RELATIONS",
    "NEAR",
    "STACKED_ON",
    "Relation",
    "RelationVocabulary",
    "SceneGraph",
    "SceneGraphError",
    "SceneGraphParseError",
    "Memory",
    "MemoryStoreError",
    "Retrieved",
    "TransitionRecord",
    "edit_distance",
    "parse_recorded",
]
