"""The composition root: the one place that turns a config (or objects a user passes) into a running method.

- `explore(config, out, *, robot=None, tools=None, models=None)` and `resume(out)`: a recorded run.
- `Method`, `register_method`, `methods()`: the methods ive can run, by name (the CLI, `ive compare`
  and a run's config all read this registry); `parse_method("rule+no-memory@gpt-4o")` (one backend for every
  module) or `parse_method("ive@explorer=gpt-4o,verifier=symbolic")` (one per module) is the agent
  config a name means and `method_name(agent)` the name a config goes by; `config_for(method, ...)`
  builds an `ive.runs.ExploreConfig` from a name and flat knobs.
- `WorldKind`, `register_world`: the worlds a config can name (`tabletop` is ive's simulator).
- `LoopAgent` (the IVE loop and its ablations) and `ive.rl.RLSettings` (SAC + RND / RE3): the built-in
  agent configs.

Layers below (`runs`, `rl`, `agent`, `sim`, `tools`, ...) never import this package; `compare`,
`report` and the CLI sit above it.

Plugins: importing this package also imports the modules named by installed packages' ``ive.plugins``
entry points and by the ``IVE_PLUGINS`` environment variable (comma-separated module names), so the
tools, backends, worlds and methods they register are known to `ive explore`, `ive compare` and to
`resume` of their runs (`plugins.load_plugins`).
"""

from . import builtin as _builtin  # noqa: F401  (registers the paper's methods)
from .loop import ExplorerFactory, LoopAgent, LoopSession, build_loop
from .plugins import load_plugins
from .registry import (
    Method,
    MethodError,
    RunContext,
    Session,
    config_for,
    get_method,
    method_for,
    method_name,
    methods,
    parse_method,
    register_method,
)
from .run import DiskFullError, ExploreResult, RunError, check_config, explore, resume
from .worlds import WorldKind, check_world, make_world, register_world, world_kinds

load_plugins()

__all__ = [
    "ExploreResult",
    "ExplorerFactory",
    "LoopAgent",
    "LoopSession",
    "Method",
    "MethodError",
    "RunContext",
    "RunError",
    "DiskFullError",
    "Session",
    "WorldKind",
    "build_loop",
    "check_config",
    "check_world",
    "config_for",
    "explore",
    "get_method",
    "load_plugins",
    "make_world",
    "method_for",
    "method_name",
    "methods",
    "parse_method",
    "register_method",
    "register_world",
    "resume",
    "world_kinds",
]
