"""The paper's methods, registered by name: IVE, its ablations, the random tool selector, SAC + RND / RE3.

Each is a `Method` over an agent config, registered with the same `register_method` call a user's
method uses (README, "Extending ive").
"""

from __future__ import annotations

from ive.rl.settings import RL_EXTRA_HINT, RLSettings

from .loop import LoopAgent, LoopSession
from .registry import Method, RunContext, register_method


def _rl_session(context: RunContext):
    from ive.rl.session import RLSession  # torch and stable-baselines3: loaded only for an RL run

    return RLSession(context.config, context.out, context.store, context.world, context.recorder)


_RL_NEEDS = ("torch", "stable_baselines3")

for method in (
    Method("ive", LoopAgent(), LoopSession, "IVE: imagine, verify, execute (offline symbolic reasoner, or a VLM)"),
    Method(
        "random",
        LoopAgent(explorer="random"),
        LoopSession,
        "the random tool selector: one uniform skill",
        combines=False,
    ),
    Method("rule", LoopAgent(explorer="rule"), LoopSession, "ablation: rules write the target graph"),
    Method("no-memory", LoopAgent(use_memory=False), LoopSession, "ablation: no retrieval, no learned corrections"),
    Method("no-verifier", LoopAgent(use_verifier=False), LoopSession, "ablation: proposals execute unverified"),
    Method("sac-rnd", RLSettings(algorithm="rnd"), _rl_session, "SAC with RND", _RL_NEEDS, RL_EXTRA_HINT, False),
    Method("sac-re3", RLSettings(algorithm="re3"), _rl_session, "SAC with RE3", _RL_NEEDS, RL_EXTRA_HINT, False),
):
    register_method(method)
from . import human as _human  # noqa: E402, F401  (registers the human baselines: human-novice, -expert, -hand)
