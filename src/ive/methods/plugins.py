"""Plugins: modules outside ive that register tools, model backends, worlds or methods when imported.

A plugin is any importable module whose import registers what it brings (`ive.tools.register_tool`,
`ive.models.register_backend`, `register_world`, `register_method`, `register_agent_config`). ive
imports it when `ive.methods` loads, so the CLI can name what it registered and `resume` can rebuild
its runs. Two ways to name one:

- an installed package's entry point, in its pyproject.toml::

      [project.entry-points."ive.plugins"]
      my_tools = "my_package.ive_plugin"

- the ``IVE_PLUGINS`` environment variable: comma-separated module names (on ``sys.path``), for a
  module you have not packaged: ``IVE_PLUGINS=my_stacker ive explore --agent stacker``.

A plugin that fails to import does not stop ive: it is logged, and named (with its error) by the
error of anything that then goes missing (an unknown method, tool or agent kind: `failure_notes`).
"""

from __future__ import annotations

import importlib
import logging
import os
from importlib.metadata import entry_points

from ive.registry import registering_from

ENTRY_POINT_GROUP = "ive.plugins"
ENVIRONMENT_VARIABLE = "IVE_PLUGINS"

log = logging.getLogger(__name__)

_loaded: set[str] = set()
_failed: dict[str, str] = {}


def load_plugins() -> list[str]:
    """Import every plugin not imported yet (entry points first, then ``IVE_PLUGINS``); returns the names
    of those imported now. One that fails is logged and kept for `failure_notes`."""
    named = [(ep.value, f"entry point {ep.name!r} of group {ENTRY_POINT_GROUP!r}") for ep in _entry_points()]
    named += [(name.strip(), ENVIRONMENT_VARIABLE) for name in os.environ.get(ENVIRONMENT_VARIABLE, "").split(",")]
    loaded = []
    for target, source in named:
        module = target.split(":")[0].strip()
        if not module or module in _loaded or module in _failed:
            continue
        try:
            with registering_from(f"plugin {module} ({source})"):
                importlib.import_module(module)
        except (Exception, KeyboardInterrupt) as error:  # a broken plugin (one that raises even KeyboardInterrupt
            # as it imports) must say which it is, and leave the rest of ive working
            _failed[module] = (
                f"the plugin {module!r} named by {source} failed to import: {type(error).__name__}: {error}"
            )
            log.warning("%s", _failed[module])
            continue
        _loaded.add(module)
        loaded.append(module)
    return loaded


def failure_notes() -> str:
    """ "" when every plugin imported, else a sentence per plugin that failed (to end an error message with)."""
    return "".join(f" ({note})" for note in _failed.values())


def _entry_points():
    return entry_points(group=ENTRY_POINT_GROUP)
