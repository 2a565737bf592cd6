"""RL exploration baselines: reward-free SAC (Stable-Baselines3) driven by RND or RE3 intrinsic rewards.

`ive explore --agent sac-rnd|sac-re3` runs `RLSession` (`ive.rl.session`): SB3 SAC on the run's
tabletop through Gymnasium wrappers over `ive.sim.TabletopGymEnv` (``ive/Tabletop-v0``): the top
camera downscaled to a small channel-first image (`DownscaleTopView`, `ive.rl.wrappers`), the
intrinsic reward (`AddIntrinsicReward`), and the run's episode schedule and record
(`RecordInteractions`, `ive.rl.recording`), acting with one continuous pick-place per step, learning
online within the same interaction budget as every other method and recording every interaction into
the same run store. `RND` and `RE3` (`ive.rl.intrinsic`) are the intrinsic rewards; `RLSettings`
(`ive.rl.settings`) holds every hyperparameter.

torch and stable-baselines3 are the optional extra `rl` (``pip install -e '.[rl]'``); importing this
package needs neither, and `RLSession` raises `RLExtraMissingError` (a `ConfigError`) without them.
The wrappers need neither either.
"""

from __future__ import annotations

from typing import Any

from .settings import RL_EXTRA_HINT, RLExtraMissingError, RLSettings, require_rl

__all__ = [
    "RE3",
    "RL_EXTRA_HINT",
    "RND",
    "AddIntrinsicReward",
    "DownscaleTopView",
    "RLExtraMissingError",
    "RLSession",
    "RLSettings",
    "RecordInteractions",
    "require_rl",
]

_LAZY = {"RLSession": "ive.rl.session", "RND": "ive.rl.intrinsic", "RE3": "ive.rl.intrinsic"}
_LAZY_LIGHT = {
    "RecordInteractions": "ive.rl.recording",
    "DownscaleTopView": "ive.rl.wrappers",
    "AddIntrinsicReward": "ive.rl.wrappers",
}


def __getattr__(name: str) -> Any:
    """`RLSession`, `RND` and `RE3` import torch, and the wrappers Gymnasium, so they are loaded on first use."""
    if name in _LAZY or name in _LAZY_LIGHT:
        import importlib

        if name in _LAZY:
            require_rl()
        return getattr(importlib.import_module(_LAZY.get(name) or _LAZY_LIGHT[name]), name)
    raise AttributeError(f"module 'ive.rl' has no attribute {name!r}")
