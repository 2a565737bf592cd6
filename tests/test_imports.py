"""Imports do no work: importing `ive.models` or `ive.agent` loads no model SDK, and a package's
names are loaded from their submodules only when used. Each check runs in a fresh interpreter, since
this test process has imported everything already."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

import ive.agent
import ive.models

HEAVY = ("openai", "llama_cpp")


def loaded_after(code: str) -> list[str]:
    """The modules a fresh interpreter holds after running `code` (the names ``sys.modules`` has)."""
    script = f"import json, sys\n{code}\nprint(json.dumps(sorted(sys.modules)))"
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize(
    "code",
    [
        "import ive.models",
        "import ive.models.base",
        "import ive.models.accounting",
        "import ive.models.specs",
        "import ive.agent",
        "import ive.agent.types",
        "from ive.models import parse_spec, default_spec; parse_spec('ollama:qwen2.5vl'); parse_spec('m.gguf')",
    ],
)
def test_importing_the_models_and_the_agent_loads_no_model_sdk(code):
    loaded = loaded_after(code)
    assert [name for name in loaded if name.split(".")[0] in HEAVY] == []


def test_importing_the_agent_loads_none_of_its_modules():
    assert [name for name in loaded_after("import ive.agent") if name.startswith("ive.agent.")] == []
    types_only = [name for name in loaded_after("import ive.agent.types") if name.startswith("ive.agent.")]
    assert types_only == ["ive.agent.types"]  # no prompts, parsers or VLM modules


def test_a_backend_name_loads_its_sdk_when_used():
    loaded = loaded_after(
        "from ive.models import OpenAIChatModel; assert OpenAIChatModel.__name__ == 'OpenAIChatModel'"
    )
    assert "openai" in loaded


@pytest.mark.parametrize("package", [ive.models, ive.agent], ids=lambda package: package.__name__)
def test_every_public_name_is_importable_and_listed(package):
    assert set(package.__all__) <= set(dir(package))
    for name in package.__all__:
        assert getattr(package, name) is not None, name
    namespace: dict = {}
    exec(f"from {package.__name__} import *", namespace)
    assert set(package.__all__) <= set(namespace)
    with pytest.raises(AttributeError, match="has no attribute 'NoSuchName'"):
        package.NoSuchName  # noqa: B018 (the access is the test)


def test_lazy_names_are_the_submodules_own_objects():
    from ive.agent import VLMExplorer, render
    from ive.agent.explorer import VLMExplorer as explorer_class
    from ive.agent.prompting import render as render_function
    from ive.models import CachedChatModel, from_spec
    from ive.models.cache import CachedChatModel as cache_class
    from ive.models.specs import from_spec as from_spec_function

    assert (VLMExplorer, render, CachedChatModel, from_spec) == (
        explorer_class,
        render_function,
        cache_class,
        from_spec_function,
    )


def test_importing_the_runs_package_loads_no_agent_simulator_or_heavy_library():
    loaded = loaded_after("import ive.runs; from ive.runs import ExploreConfig, RunStore")
    layers = [name for name in loaded if name.startswith(("ive.agent.", "ive.sim", "ive.rl", "ive.methods"))]
    heavy = [name for name in loaded if name.split(".")[0] in (*HEAVY, "pybullet", "torch", "matplotlib", "gymnasium")]
    assert layers == [] and heavy == []
