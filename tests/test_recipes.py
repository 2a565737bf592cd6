"""The README's "Extending ive" recipes, run as a user runs them.

Each recipe's code block is written to a module of its own (`my_shift.py`, ...) in a temporary folder,
and the `ive` command, in a fresh process, loads it as a plugin (``IVE_PLUGINS``). Nothing here imports
the recipes into the test process: what passes is what a user who copies the README gets.
"""

from __future__ import annotations

import base64
import json
import os
import re
import sqlite3
import subprocess
import sys
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from ive.testing import FakeOpenAIServer

README = Path(__file__).resolve().parents[1] / "README.md"
MODULES = {
    "tool": "my_shift", "backend": "my_backends", "robot": "my_worlds", "method": "my_stacker", "scene": "my_scene",
}  # fmt: skip
OBJECTS = ("blue ring", "green star", "red round", "white heart", "yellow block")  # the vima5 preset
CLI = "import sys; from ive.cli import app; sys.argv[0] = 'ive'; app()"


def recipes() -> dict[str, str]:
    """The README's recipe blocks by name: a ```python block right after ``<!-- recipe: NAME -->``."""
    found = re.findall(r"<!-- recipe: ([\w-]+) -->\s*```python\n(.*?)```", README.read_text(), flags=re.DOTALL)
    return dict(found)


@pytest.fixture(scope="module")
def plugins(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("plugins")
    for name, code in recipes().items():
        (folder / f"{MODULES[name]}.py").write_text(code)
    return folder


def run(plugins: Path, module: str | None, *args: str, code: str = CLI) -> subprocess.CompletedProcess:
    """`ive ARGS` (or the Python `code`) in a fresh process with `module` as its plugin."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(plugins), os.environ.get("PYTHONPATH", "")]))
    env.pop("IVE_PLUGINS", None)
    env.pop("OPENAI_API_KEY", None)
    if module is not None:
        env["IVE_PLUGINS"] = module
    return subprocess.run(
        [sys.executable, "-c", code, *args], env=env, capture_output=True, text=True, timeout=300, check=False
    )


def ok(result: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert result.returncode == 0, f"exit {result.returncode}\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


def skills_of(out: Path) -> list[str]:
    with sqlite3.connect(out / "run.sqlite") as db:
        return [row[0] for row in db.execute("SELECT skill FROM steps ORDER BY step")]


def test_the_readme_has_the_five_recipes_and_each_compiles() -> None:
    found = recipes()
    assert sorted(found) == sorted(MODULES)
    for name, code in found.items():
        compile(code, f"{MODULES[name]}.py", "exec")


# --- a tool ------------------------------------------------------------------------------------


TOOLS = "relation,grid,arrange,shift"
ONLY_SHIFT = "arrange,shift"  # beside arrange (the loop's fallback), so that every explorer must choose shift


@pytest.mark.parametrize("agent", ["ive", "random", "rule", "no-memory", "no-verifier"])
@pytest.mark.slow
def test_a_tool_of_ones_own_reaches_a_run_with_every_offline_agent(plugins: Path, tmp_path: Path, agent: str) -> None:
    out = tmp_path / agent
    ok(
        run(
            plugins,
            "my_shift",
            "explore",
            "--agent",
            agent,
            "--tools",
            ONLY_SHIFT,
            "--steps",
            "12",
            "--no-frames",
            "--seed",
            "1",
            "--out",
            str(out),
        )
    )
    assert json.loads((out / "config.json").read_text())["agent"]["tools"] == ONLY_SHIFT.split(",")
    shifted = [s for s in skills_of(out) if s.startswith("shift(")]
    if agent == "rule":  # it writes only its three changes (OnTop, Beside, Cleared): an Offset is none of them
        assert not shifted and len(skills_of(out)) == 12
    else:
        assert shifted, f"{agent} never used the new tool: {skills_of(out)}"


@pytest.mark.slow
def test_a_run_with_a_tool_of_ones_own_resumes_with_it_and_says_so_without_it(plugins: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    interrupt = (
        "import sys; import my_shift\n"
        "from ive.methods import config_for, explore\n"
        "def stop(progress):\n"
        "    if progress.step >= 6: raise KeyboardInterrupt\n"
        "try:\n"
        f"    explore(config_for('random', tools={tuple(TOOLS.split(','))!r}, steps=20, seed=4, save_frames=False),"
        f" sys.argv[1], stop)\n"
        "except KeyboardInterrupt:\n"
        "    pass\n"
    )
    ok(run(plugins, None, str(out), code=interrupt))
    assert len(skills_of(out)) == 6
    refused = run(plugins, None, "explore", "--resume", str(out))
    assert refused.returncode != 0 and "Traceback" not in refused.stdout + refused.stderr
    assert "shift" in refused.stdout + refused.stderr
    ok(run(plugins, "my_shift", "explore", "--resume", str(out)))
    skills = skills_of(out)
    assert len(skills) == 20 and any(s.startswith("shift(") for s in skills[6:])


def test_ive_list_names_what_each_plugin_registered_and_where_it_came_from(plugins: Path) -> None:
    listed = ok(run(plugins, "my_shift,my_stacker,my_worlds,my_backends", "list", "--json")).stdout
    entries = {(e["registry"], e["name"]): e for e in map(json.loads, listed.splitlines())}
    for registry, name, module in [
        ("tools", "shift", "my_shift"),
        ("methods", "stacker", "my_stacker"),
        ("worlds", "noisy-depth", "my_worlds"),
        ("models", "plain", "my_backends"),
    ]:
        assert entries[registry, name]["origin"] == f"plugin {module} (IVE_PLUGINS)", entries[registry, name]
    assert (
        entries["tools", "shift"]["doc"]
        == "shift(obj_a, DIRECTION): Slides an object 5 cm in a direction, as seen in the images."
    )
    assert entries["methods", "stacker"]["doc"] == "always stack"
    assert entries["methods", "ive"]["origin"] == "built in"


def test_the_recipes_tool_and_explorer_pass_their_checkers(plugins: Path) -> None:
    check = (
        "from my_shift import Shift\nfrom my_stacker import Stacker\nfrom ive.sim import TabletopEnv\n"
        "from ive.testing import PAINTED_OBJECTS, check_explorer, check_tool\nfrom ive.tools import DEFAULT_TOOLS\n"
        "with TabletopEnv('vima5', seed=0) as env:\n    check_tool(Shift(), env)\n"
        "plan = check_explorer(Stacker(PAINTED_OBJECTS, DEFAULT_TOOLS, 0), tools=DEFAULT_TOOLS, max_skills=1)\n"
        "print('checked', plan.skills[0])\n"
    )
    assert "checked move(" in ok(run(plugins, None, code=check)).stdout


# --- a model backend ---------------------------------------------------------------------------


def paper_reply(prompt: str) -> str:
    """An answer in the paper's format for the module whose prompt this is: no relations seen, a stack
    planned, every plan approved."""
    if "expert image analyzer" in prompt:
        return f"<start_graph>\nNodes: {', '.join(OBJECTS)}\nRelations:\n<end_graph>"
    if "verifying action plans" in prompt:
        return "<start_decision>\nYES\n<end_decision>\n<start_reason>\n\n<end_reason>"
    assert "expert spatial planner" in prompt, prompt[:300]
    return (
        "<start_scratch_pad>\nNever stacked.\n<end_scratch_pad>\n<start_desired_scene_graph>\n"
        f"Nodes: {', '.join(OBJECTS)}\nRelations: <red round, Stacked On, yellow block>\n"
        "<end_desired_scene_graph>\n<start_action_sequence>\nmove(red round, Stacked On, yellow block)\n"
        "<end_action_sequence>"
    )


def text_of(body: dict) -> str:
    first = body["messages"][0]["content"]
    return first if isinstance(first, str) else " ".join(p.get("text", "") for p in first if p["type"] == "text")


@pytest.mark.slow
def test_an_openai_compatible_server_is_one_registered_line(plugins: Path, tmp_path: Path) -> None:
    with FakeOpenAIServer(lambda body: paper_reply(text_of(body))) as server:
        ok(
            run(
                plugins,
                "my_backends",
                "explore",
                "--model",
                f"lmstudio:qwen2.5-vl-7b-instruct@{server.url}",
                "--steps",
                "3",
                "--no-frames",
                "--out",
                str(tmp_path / "run"),
            )
        )
        assert server.bodies and {b["model"] for b in server.bodies} == {"qwen2.5-vl-7b-instruct"}
    unknown = run(plugins, "my_backends", "explore", "--model", "nope:m", "--out", str(tmp_path / "no"))
    assert unknown.returncode != 0 and "'lmstudio:MODEL[@URL]' (LM Studio)" in unknown.stdout + unknown.stderr


class PlainServer(ThreadingHTTPServer):
    """A lab's own inference server on loopback: POST {"prompt", "images"}, answer {"text", "tokens"}."""

    def __init__(self) -> None:
        super().__init__(("127.0.0.1", 0), _PlainHandler)
        self.requests: list[dict] = []
        self.thread = threading.Thread(target=self.serve_forever, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}/generate"

    def __enter__(self) -> PlainServer:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()
        self.server_close()


class _PlainHandler(BaseHTTPRequestHandler):
    server: PlainServer

    def do_POST(self) -> None:  # noqa: N802 (http.server's name)
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        self.server.requests.append(body)
        answer = json.dumps({"text": paper_reply(body["prompt"]), "tokens": 40}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(answer)))
        self.end_headers()
        self.wfile.write(answer)

    def log_message(self, *args: object) -> None:
        pass


@pytest.mark.slow
def test_a_server_of_ones_own_is_a_short_class_recorded_and_replayed_like_any(plugins: Path, tmp_path: Path) -> None:
    live, replayed = tmp_path / "live", tmp_path / "replayed"
    with PlainServer() as server:
        ok(
            run(
                plugins,
                "my_backends",
                "explore",
                "--model",
                f"plain:my-model@{server.url}",
                "--steps",
                "3",
                "--no-frames",
                "--out",
                str(live),
            )
        )
        asked = len(server.requests)
    assert asked and all(base64.b64decode(i)[:8] == b"\x89PNG\r\n\x1a\n" for r in server.requests for i in r["images"])
    assert any(r["images"] for r in server.requests)
    # the server is gone: the run's recording answers
    ok(
        run(
            plugins,
            "my_backends",
            "explore",
            "--model",
            f"replay:{live}",
            "--steps",
            "3",
            "--no-frames",
            "--out",
            str(replayed),
        )
    )
    assert skills_of(replayed) == skills_of(live)


# --- a robot or simulator ----------------------------------------------------------------------


@pytest.mark.slow
def test_a_world_of_ones_own_passes_check_robot_and_is_explored_by_name(plugins: Path, tmp_path: Path) -> None:
    check = (
        "from my_worlds import noisy_tabletop\nfrom ive.runs import WorldConfig\nfrom ive.testing import check_robot\n"
        "world = noisy_tabletop(WorldConfig(), 0)\ncheck_robot(world)\n"
        "noisy, true = world.observe().views['top'].depth, world.unwrapped.observe().views['top'].depth\n"
        "assert (noisy != true).mean() > 0.5, 'the depth noise is not there'\n"
        "assert (noisy == world.observe().views['top'].depth).all(), 'the same scene, other noise'\n"
        "world.close()\nprint('checked')\n"
    )
    assert "checked" in ok(run(plugins, None, code=check)).stdout
    out = tmp_path / "run"
    ok(run(plugins, "my_worlds", "explore", "--world", "noisy-depth", "--steps", "5", "--no-frames", "--out", str(out)))
    assert json.loads((out / "config.json").read_text())["world"]["kind"] == "noisy-depth"
    assert len(skills_of(out)) == 5
    unknown = run(plugins, None, "explore", "--world", "noisy-depth", "--steps", "5", "--out", str(tmp_path / "no"))
    assert unknown.returncode != 0 and "noisy-depth" in unknown.stdout + unknown.stderr
    assert "Traceback" not in unknown.stdout + unknown.stderr


@pytest.mark.slow
def test_a_wrapped_world_resumes_exactly_as_its_uninterrupted_run(plugins: Path, tmp_path: Path) -> None:
    """`WorldWrapper` forwards the tabletop's exact state, so a run interrupted twice (mid-episode) and resumed
    records what the uninterrupted run records, interaction for interaction, poses bit for bit."""
    options = ("--world", "noisy-depth", "--steps", "12", "--episode-length", "7", "--seed", "3", "--no-frames")
    whole = tmp_path / "whole"
    ok(run(plugins, "my_worlds", "explore", *options, "--out", str(whole)))
    cut = tmp_path / "cut"
    interrupt = (
        "import sys; import my_worlds\n"
        "from ive.methods import config_for, explore, resume\n"
        "def stop_at(step):\n"
        "    def stop(progress):\n"
        "        if progress.step >= step: raise KeyboardInterrupt\n"
        "    return stop\n"
        "try:\n"
        "    explore(config_for('ive', kind='noisy-depth', steps=12, episode_length=7, seed=3, save_frames=False),"
        " sys.argv[1], stop_at(4))\n"
        "except KeyboardInterrupt:\n"
        "    pass\n"
        "try:\n"
        "    resume(sys.argv[1], stop_at(9))\n"
        "except KeyboardInterrupt:\n"
        "    pass\n"
    )
    ok(run(plugins, None, str(cut), code=interrupt))
    assert len(skills_of(cut)) == 9
    resumed = ok(run(plugins, "my_worlds", "explore", "--resume", str(cut)))
    assert "inexact" not in (resumed.stdout + resumed.stderr).lower()

    def record(out: Path) -> list[tuple]:
        with sqlite3.connect(out / "run.sqlite") as db:
            columns = "step, episode, cycle, skill, succeeded, outcome, agent_before, agent_graph, eval_graph, poses"
            return list(db.execute(f"SELECT {columns} FROM steps ORDER BY step"))

    assert len(record(whole)) == 12
    assert record(cut) == record(whole)
    with sqlite3.connect(cut / "run.sqlite") as db:
        assert not db.execute("SELECT value FROM meta WHERE key = 'inexact_resumes'").fetchall()


# --- a method ----------------------------------------------------------------------------------


@pytest.mark.slow
def test_a_method_of_ones_own_explores_resumes_and_is_compared(plugins: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    interrupt = (
        "import sys; import my_stacker\n"
        "from ive.methods import config_for, explore\n"
        "def stop(progress):\n"
        "    if progress.step >= 4: raise KeyboardInterrupt\n"
        "try:\n"
        "    explore(config_for('stacker', steps=10, seed=2, save_frames=False), sys.argv[1], stop)\n"
        "except KeyboardInterrupt:\n"
        "    pass\n"
    )
    ok(run(plugins, None, str(out), code=interrupt))
    assert json.loads((out / "config.json").read_text())["agent"]["type"] == "stacker"
    ok(run(plugins, "my_stacker", "explore", "--resume", str(out)))
    skills = skills_of(out)
    assert len(skills) == 10
    stacks = [s for s in skills if ", Stacked On, " in s]
    assert len(stacks) >= 5, skills  # it stacks, unless its plan is rejected (then the loop's fallback arranges)

    comparison = tmp_path / "comparison"
    ok(
        run(
            plugins,
            "my_stacker",
            "compare",
            "--methods",
            "random,stacker",
            "--seeds",
            "1",
            "--steps",
            "6",
            "--workers",
            "0",
            "--empowerment-states",
            "0",
            "--no-report",
            "--out",
            str(comparison),
        )
    )
    table = (comparison / "table.md").read_text()
    assert re.search(r"^\|\s*stacker\s*\|", table, flags=re.MULTILINE), table


@pytest.mark.slow
def test_a_methods_own_typed_knob_is_a_flag_of_explore_and_compare(plugins: Path, tmp_path: Path) -> None:
    helped = " ".join(re.sub("[│╭╮╰╯─]", " ", ok(run(plugins, "my_stacker", "explore", "--help")).stdout).split())
    assert "--max-height INTEGER the most objects a stack it builds may hold, 1 (it builds none) to 5." in helped
    flat = tmp_path / "flat"
    ok(run(plugins, "my_stacker", "explore", "--agent", "stacker", "--max-height", "1", "--steps", "6",
           "--no-frames", "--out", str(flat)))  # fmt: skip
    assert json.loads((flat / "config.json").read_text())["agent"]["max_height"] == 1
    assert not [s for s in skills_of(flat) if ", Stacked On, " in s]  # a stack of one: it builds none
    for refused, says in [
        (("--agent", "ive", "--max-height", "2"), "--max-height does not apply to the method 'ive'"),
        (("--agent", "stacker", "--max-height", "9"), "max_height must be 1 to 5, got 9"),
        (("--agent", "stacker", "--max-height", "two"), "--max-height takes a whole number, got 'two'"),
        (("--agent", "stacker", "--explorer", "rule"), "--explorer does not apply to the method 'stacker'"),
    ]:
        result = run(plugins, "my_stacker", "explore", *refused, "--steps", "2", "--out", str(tmp_path / "no"))
        assert result.returncode == 2 and says in result.stderr, result.stderr
        assert "Traceback" not in result.stderr and not (tmp_path / "no").exists()
    comparison = tmp_path / "comparison"
    ok(run(plugins, "my_stacker", "compare", "--methods", "random,stacker", "--seeds", "1", "--steps", "4",
           "--max-height", "2", "--workers", "0", "--empowerment-states", "0", "--no-oracles", "--no-report",
           "--out", str(comparison)))  # fmt: skip
    stacker = json.loads((comparison / "stacker" / "seed0" / "config.json").read_text())["agent"]
    random = json.loads((comparison / "random" / "seed0" / "config.json").read_text())["agent"]
    assert stacker["max_height"] == 2 and "max_height" not in random
    none = run(plugins, "my_stacker", "compare", "--methods", "random,ive", "--seeds", "1", "--steps", "2",
               "--max-height", "2", "--out", str(tmp_path / "none"))  # fmt: skip
    assert none.returncode == 2 and "--max-height applies to none of the methods random, ive" in none.stderr


# --- a scene ------------------------------------------------------------------------------------


def test_a_scene_of_ones_own_is_explored_by_its_preset_and_listed_as_the_plugins(plugins: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    ok(run(plugins, "my_scene", "explore", "--preset", "dominoes", "--steps", "4", "--no-frames", "--out", str(out)))
    assert json.loads((out / "config.json").read_text())["world"]["preset"] == "dominoes"
    assert len(skills_of(out)) == 4
    assert all("domino" in skill for skill in skills_of(out))
    listed = ok(run(plugins, "my_scene", "list", "presets", "--json")).stdout
    entries = {e["name"]: e for e in map(json.loads, listed.splitlines())}
    assert "my_scene" in entries["dominoes"]["origin"] and entries["dominoes"]["doc"] == "four dominoes"
    unknown = run(plugins, None, "explore", "--preset", "dominoes", "--steps", "4", "--out", str(tmp_path / "no"))
    assert unknown.returncode != 0 and "dominoes" in unknown.stdout + unknown.stderr
    assert "Traceback" not in unknown.stdout + unknown.stderr
