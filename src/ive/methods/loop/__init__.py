"""The imagine-verify-execute loop as a method: its config (`LoopAgent`), how it is built, and its session.

`LoopAgent` holds every knob of the loop and its ablations (each module's implementation, offline or a
model backend of its own, the tools, N, h, tau, replans, memory, verifier, limits on the model calls);
the random tool selector and the rule-based explorer are explorers of the same loop. `build_loop` wires
the modules a config names over a world (one backend per spec, shared by the modules that name it);
`LoopSession` runs it, records every interaction and rebuilds the agent's knowledge on resume.

Resuming continues exactly as the uninterrupted run would have. The agent is fed every recorded
interaction again, in the order it first learnt them (memory, effect model, recent history); the world
is restored from the exact state saved with the last interaction (`ive.world.RestorableWorld`; a world
without one gets the recorded poses, which is close, not exact); the agent's scene is the graph it had
then (no new describe call); a cycle interrupted part-way executes the rest of its plan with the
tools' random generator as it was; the explorer, the tools and the fallback are reseeded from
`(seed, step)` anyway; and the run's model cache is cut back to the calls the store kept
(`CachedChatModel.resume_after`), so a resumed live run replays like an uninterrupted one.

A run stops (`RunError`) when a module produced nothing usable in `LoopAgent.max_failed_cycles`
cycles in a row (a model that never answers usably must not look like a run that explored), and
when a replay diverges from its recording, before the fallback's interaction is written. It stops
cleanly, as asked, after the interaction in which its model calls reach `LoopAgent.max_calls` or their
cost `max_cost` (the store's meta ``stopped`` says which); a resume with a higher limit goes on from there
as the uninterrupted run would have, the rest of a plan cut short included.
"""

from .config import (
    ALIASES,
    DEFAULT_MODULES,
    EXPLORERS,
    GIVEN,
    MAX_CALLS_LIMIT,
    MAX_EMPTY_CYCLES,
    MAX_FAILED_CYCLES,
    MODEL_CACHE_FILE,
    MODEL_RETRIES,
    MODEL_TIMEOUT_S,
    MODULES,
    OFFLINE,
    REPLAY_MISS,
    SYMBOLIC_REPLANS,
    VLM_REPLANS,
    ExplorerFactory,
    LoopAgent,
    limit_reached,
    module_models,
    unenforced_limits,
    usd,
)
from .records import action_key, call_record, outcome_record
from .session import LoopSession
from .wiring import PaperGraphs, build_loop, open_model, open_models, paper_graph

__all__ = [
    "ALIASES",
    "DEFAULT_MODULES",
    "EXPLORERS",
    "GIVEN",
    "MAX_CALLS_LIMIT",
    "MAX_EMPTY_CYCLES",
    "MAX_FAILED_CYCLES",
    "MODEL_CACHE_FILE",
    "MODEL_RETRIES",
    "MODEL_TIMEOUT_S",
    "MODULES",
    "OFFLINE",
    "REPLAY_MISS",
    "SYMBOLIC_REPLANS",
    "VLM_REPLANS",
    "ExplorerFactory",
    "LoopAgent",
    "LoopSession",
    "PaperGraphs",
    "action_key",
    "build_loop",
    "call_record",
    "limit_reached",
    "module_models",
    "open_model",
    "open_models",
    "outcome_record",
    "paper_graph",
    "unenforced_limits",
    "usd",
]
