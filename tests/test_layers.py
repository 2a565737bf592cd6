"""The layer contract: each package of ive imports only the packages below it, read from the source.

registry, world, scene and metrics at the bottom (registry and scene import nothing), models above the
registry alone; perception <- tools
<- agent; the simulator knows no agent; runs <- rl <- methods <- compare <- report <- cli, with play
beside compare and downstream above it (it reads comparisons). Every import counts, lazy ones inside
functions and typing-only ones too: a dependency deferred is still a dependency. `ive.testing` may use
anything; nothing in the package may use it.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

SOURCE = Path(__file__).resolve().parent.parent / "src" / "ive"

_BASE = {"ive.registry", "ive.world", "ive.scene"}
_AGENT = _BASE | {"ive.metrics", "ive.models", "ive.perception", "ive.tools", "ive.agent"}
_RUNS = _BASE | {"ive.metrics", "ive.models", "ive.runs"}
_METHODS = _AGENT | _RUNS | {"ive.sim", "ive.rl", "ive.methods"}
_ABOVE = _METHODS | {"ive.compare"}

ALLOWED: dict[str, set[str]] = {
    "ive.registry": set(),
    "ive.scene": set(),
    "ive.world": {"ive.scene"},
    "ive.metrics": {"ive.scene"},
    "ive.models": {"ive.registry"},
    "ive.perception": _BASE,
    "ive.tools": _BASE | {"ive.perception"},
    "ive.agent": _AGENT,
    "ive.sim": _BASE,
    "ive.runs": _RUNS,
    "ive.rl": _RUNS | {"ive.sim", "ive.tools", "ive.perception"},
    "ive.methods": _METHODS,
    "ive.compare": _ABOVE,
    "ive.play": _ABOVE | {"ive.report"},
    "ive.downstream": _ABOVE,
    "ive.report": _ABOVE | {"ive.downstream"},
    "ive.cli": _ABOVE | {"ive.report", "ive.play", "ive.downstream"},
}
"""What each package may import (besides itself and the top-level `ive` for its version)."""

WITHIN: dict[str, set[str]] = {
    "ive.agent.loop": {"ive.agent.types"},
    "ive.agent.types": set(),
    "ive.tools.skills": set(),
    "ive.tools.tool": {"ive.tools.skills", "ive.tools.outcomes"},
}
"""Modules that may import only these modules of their own package: the generic loop knows the module
protocols, not the symbolic reasoner or the VLM modules; the skill language knows no tool."""


def package_of(module: str) -> str:
    """``ive.agent.loop`` -> ``ive.agent``; ``ive.cli`` -> ``ive.cli``; ``ive`` -> ``ive``."""
    parts = module.split(".")
    return ".".join(parts[:2])


def module_name(path: Path, root: Path = SOURCE) -> str:
    relative = path.relative_to(root.parent).with_suffix("")
    parts = list(relative.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path, root: Path = SOURCE) -> list[tuple[int, str]]:
    """Every ive module `path` imports (line, module), relative imports resolved."""
    tree = ast.parse(path.read_text(), filename=str(path))
    here = module_name(path, root)
    package = here if path.name == "__init__.py" else here.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found.append((node.lineno, name))
    return [(line, name) for line, name in found if name == "ive" or name.startswith("ive.")]


def back_edges(root: Path = SOURCE) -> list[str]:
    """Each import that breaks the contract, as ``file:line: A imports B (A may import ...)``."""
    problems = []
    for path in sorted(root.rglob("*.py")):
        here = module_name(path, root)
        importer = package_of(here)
        for line, imported in imports_of(path, root):
            target = package_of(imported)
            if target == importer and here in WITHIN and imported != importer:
                if not any(imported == m or imported.startswith(m + ".") for m in WITHIN[here]):
                    may = ", ".join(sorted(WITHIN[here])) or "nothing of its package"
                    problems.append(
                        f"{path.relative_to(root.parent)}:{line}: {here} imports {imported} ({here} may import {may})"
                    )
                continue
            if target in ("ive", importer):
                continue
            if target == "ive.testing":
                problems.append(f"{path.relative_to(root.parent)}:{line}: {importer} imports ive.testing (tests only)")
                continue
            if importer == "ive.testing":
                continue
            allowed = ALLOWED.get(importer)
            if allowed is None:
                problems.append(f"{path.relative_to(root.parent)}: package {importer} has no place in the contract")
            elif target not in allowed:
                may = ", ".join(sorted(allowed)) or "nothing of ive"
                where = f"{path.relative_to(root.parent)}:{line}"
                problems.append(f"{where}: {importer} imports {imported} ({importer} may import {may})")
    return problems


def test_every_package_imports_only_the_layers_below_it():
    problems = back_edges()
    assert not problems, "layer contract broken:\n" + "\n".join(problems)


def test_the_contract_check_sees_a_back_edge(tmp_path: Path):
    root = tmp_path / "ive"
    (root / "runs").mkdir(parents=True)
    (root / "runs" / "__init__.py").write_text("from .config import ExploreConfig\nfrom ive.scene import SceneGraph\n")
    (root / "runs" / "bad.py").write_text("def f():\n    from ive.agent.loop import ExplorationLoop\n")
    problems = back_edges(root)
    assert len(problems) == 1 and "ive/runs/bad.py:2: ive.runs imports ive.agent.loop" in problems[0]


def test_reading_runs_imports_no_agent_simulator_or_model_sdk():
    code = "import sys, ive.runs; print(' '.join(sorted(m for m in sys.modules if m.split('.')[0] in "
    code += "('openai', 'pybullet', 'torch', 'matplotlib') or m.startswith(('ive.agent', 'ive.sim', 'ive.methods')))))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == []
