"""A resumed run equals the uninterrupted run of the same seed, interaction for interaction (issue #14).

Runs are interrupted at several points (mid-cycle, at an episode boundary, during a model call), by
an exception the way Ctrl-C arrives and by SIGKILL, resumed, and compared with an uninterrupted run:
every interaction's ground-truth poses (to 1e-9 m; they are in fact bit-identical), agent and
evaluation graphs, skill and outcome, every cycle's plan and every model call. A live run against a
loopback fake VLM, killed during a model call and resumed, replays (``replay:DIR``) to the same run.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ive.methods import config_for, explore, resume
from ive.models import CACHE_FILENAME, CachedChatModel
from ive.runs.store import RunStore
from ive.sim import TabletopEnv
from ive.sim.env import StateError
from ive.testing import FakeOpenAIServer
from ive.world import RestorableWorld, WorldWrapper

OBJECTS = ("yellow block", "white heart", "blue ring", "red round", "green star")  # the vima5 preset
CELLS = ("B3", "C7", "D5", "A9")
OFFLINE = {"steps": 16, "episode_length": 6, "lookahead": 3}
"""Plans of up to 3 skills (so kills land mid-cycle) and episodes of 6 (so they land on a boundary)."""


class Interrupted(Exception):
    """What the progress callback raises to stop a run at a chosen interaction (as Ctrl-C would)."""


def interrupted_at(points: list[int]):
    """A progress callback that interrupts the run once after each interaction count in `points`."""
    pending = sorted(points)

    def on_progress(progress) -> None:
        if pending and progress.step >= pending[0]:
            pending.pop(0)
            raise Interrupted

    return on_progress


def record_of(out: Path) -> dict:
    """Everything a run logged, timings left out."""
    with RunStore.open(out / "run.sqlite") as store:
        steps = list(store.steps())
        return {
            "steps": [
                (
                    s.step,
                    s.episode,
                    s.cycle,
                    s.skill,
                    s.succeeded,
                    s.outcome,
                    s.agent_before,
                    s.agent_graph,
                    s.eval_graph,
                    s.action_key,
                )
                for s in steps
            ],  # fmt: skip
            "poses": [s.poses for s in steps],
            "episodes": [(e.episode, e.seed, e.first_step, e.agent_graph, e.eval_graph) for e in store.episodes()],
            "cycles": [
                (c.cycle, c.first_step, {k: v for k, v in c.record.items() if k != "seconds"}) for c in store.cycles()
            ],  # fmt: skip
            "calls": [
                (c.cycle, c.step, c.module, c.attempt, c.prompt, c.image_sha256, c.response, c.error)
                for c in store.model_calls()
            ],  # fmt: skip
        }


def assert_same_run(resumed: dict, uninterrupted: dict) -> None:
    assert len(resumed["steps"]) == len(uninterrupted["steps"])
    for mine, theirs in zip(resumed["steps"], uninterrupted["steps"], strict=True):
        assert mine == theirs, f"interaction {theirs[0]} differs"
    for step, (mine, theirs) in enumerate(zip(resumed["poses"], uninterrupted["poses"], strict=True)):
        assert mine.keys() == theirs.keys()
        for name in theirs:
            offset = np.abs(np.subtract(mine[name].position, theirs[name].position)).max()
            turn = np.abs(np.subtract(mine[name].orientation, theirs[name].orientation)).max()
            assert offset <= 1e-9 and turn <= 1e-9, f"step {step}: {name} is {offset:.2e} m off"
    assert resumed["poses"] == uninterrupted["poses"], "resumed poses are bit-identical"
    for key in ("episodes", "cycles", "calls"):
        assert resumed[key] == uninterrupted[key], key


def cycles_cut_by(out: Path, points: list[int]) -> int:
    """How many of the interruption points fell inside a cycle (between two of its interactions)."""
    with RunStore.open(out / "run.sqlite") as store:
        cycle_of = {s.step: s.cycle for s in store.steps()}
    return sum(1 for k in points if k in cycle_of and k - 1 in cycle_of and cycle_of[k] == cycle_of[k - 1])


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("exact") / "uninterrupted"
    explore(config_for("ive", save_frames=False, **OFFLINE), out)
    return record_of(out)


# --- interrupted in process, as Ctrl-C does ---------------------------------------------------------------------


@pytest.mark.slow
def test_a_run_interrupted_at_five_points_and_resumed_equals_the_uninterrupted_run(tmp_path: Path, uninterrupted):
    out = tmp_path / "interrupted"
    points = [2, 5, 6, 8, 13]  # 6: an episode boundary; the others mostly inside multi-skill cycles
    on_progress = interrupted_at(points)
    with pytest.raises(Interrupted):
        explore(config_for("ive", save_frames=False, **OFFLINE), out, on_progress)
    resumes = 0
    while True:
        try:
            resume(out, on_progress)
            break
        except Interrupted:
            resumes += 1
    assert resumes == len(points) - 1
    assert cycles_cut_by(out, points) >= 2, "some interruptions must land inside a cycle"
    assert_same_run(record_of(out), uninterrupted)


# --- killed with SIGKILL ------------------------------------------------------------------------------------------


def _steps(out: Path) -> int:
    """Interactions in the store so far (read-only: connecting must not create the file the run will)."""
    try:
        with contextlib.closing(sqlite3.connect(f"{(out / 'run.sqlite').as_uri()}?mode=ro", uri=True)) as db:
            return db.execute("SELECT COUNT(*) FROM steps").fetchone()[0]
    except sqlite3.Error:
        return 0


def _run_until_killed(command: list[str], out: Path, at: int) -> int:
    """Start `command`, SIGKILL it once the store holds `at` interactions; returns how many it holds."""
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and process.poll() is None and _steps(out) < at:
        time.sleep(0.02)
    if process.poll() is not None:
        pytest.fail(f"the run ended (exit code {process.returncode}) before it was killed: {process.stderr.read()}")
    process.kill()
    process.communicate()
    return _steps(out)


@pytest.mark.slow
def test_a_run_killed_with_sigkill_at_three_points_resumes_to_the_uninterrupted_run(tmp_path: Path, uninterrupted):
    out = tmp_path / "killed"
    cli = [sys.executable, "-m", "ive.cli", "explore"]
    options = ["--steps", "16", "--episode-length", "6", "--lookahead", "3", "--no-frames"]
    done = [_run_until_killed([*cli, *options, "--out", str(out)], out, 3)]
    for at in (7, 12):
        done.append(_run_until_killed([*cli, "--resume", str(out)], out, at))
    assert done == sorted(done) and done[0] >= 3 and done[-1] < 16, f"killed after {done} interactions"
    finished = subprocess.run([*cli, "--resume", str(out)], capture_output=True, text=True, timeout=300)
    assert finished.returncode == 0, finished.stderr
    assert_same_run(record_of(out), uninterrupted)


# --- a live model run, killed during a model call, resumed and replayed ----------------------------------------


def prompt_of(body: dict) -> str:
    first = body["messages"][0]["content"]
    return first if isinstance(first, str) else " ".join(p.get("text", "") for p in first if p["type"] == "text")


def _pick(digest: bytes, index: int, choices: tuple[str, ...]) -> str:
    return choices[digest[index] % len(choices)]


def fake_vlm_reply(body: dict, answered: dict[str, int]) -> str:
    """A reply in the paper's format for the module whose prompt this is, chosen by the request's hash; the
    server's first Explorer reply is unusable and its first verdict NO (so it answers a re-asked request
    differently after a kill: a live model is not a function of the request)."""
    prompt = prompt_of(body)
    digest = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).digest()
    if "expert image analyzer" in prompt:
        a, b = _pick(digest, 0, OBJECTS), _pick(digest, 1, OBJECTS)
        relations = f"<{a}, Near, {b}>" if a != b else ""
        return f"<start_graph>\nNodes: {', '.join(OBJECTS)}\nRelations: {relations}\n<end_graph>"
    if "verifying action plans" in prompt:
        answered["verifier"] = answered.get("verifier", 0) + 1
        decision = "NO" if answered["verifier"] == 1 else _pick(digest, 3, ("YES", "YES", "NO"))
        return f"<start_decision>\n{decision}\n<end_decision>\n<start_reason>\nThe ring may topple.\n<end_reason>"
    answered["explorer"] = answered.get("explorer", 0) + 1
    if answered["explorer"] == 1:
        return "I would rather not plan today."
    a = _pick(digest, 0, OBJECTS)
    b = _pick(digest, 1, tuple(o for o in OBJECTS if o != a))
    return (
        "<start_scratch_pad>\nThe two have never been stacked.\n<end_scratch_pad>\n"
        f"<start_desired_scene_graph>\nNodes: {', '.join(OBJECTS)}\nRelations: <{a}, Stacked On, {b}>\n"
        "<end_desired_scene_graph>\n<start_action_sequence>\n"
        f"move({a}, Stacked On, {b})\nmove({b}, {_pick(digest, 2, CELLS)})\n<end_action_sequence>"
    )


@pytest.mark.slow
def test_a_live_run_killed_during_a_model_call_resumes_and_replays_to_the_same_run(tmp_path: Path):
    out = tmp_path / "live"
    answered: dict[str, int] = {}
    child: dict[str, int] = {}

    def answer(body: dict) -> str:
        verifying = "verifying action plans" in prompt_of(body)
        if verifying and "pid" in child and _steps(out) >= 2:  # the Explorer's answers of this cycle are not stored
            os.kill(child.pop("pid"), signal.SIGKILL)
        return fake_vlm_reply(body, answered)

    with FakeOpenAIServer(answer, usage=(1000, 50)) as server:
        command = [sys.executable, "-m", "ive.cli", "explore", "--model", f"openai-compat:fake-vlm@{server.url}",
                   "--steps", "6", "--no-frames", "--out", str(out)]  # fmt: skip
        process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        child["pid"] = process.pid
        assert process.wait(timeout=300) == -signal.SIGKILL, "the run must be killed during a model call"
        killed_at = _steps(out)
        with sqlite3.connect(out / CACHE_FILENAME) as cache:
            recorded = cache.execute("SELECT COUNT(*) FROM completions").fetchone()[0]
        with RunStore.open(out / "run.sqlite") as store:
            stored = sum(1 for c in store.model_calls() if c.model)
        assert 2 <= killed_at < 6 and recorded > stored, "answers the store never kept are in the cache"
        finished = subprocess.run(
            [sys.executable, "-m", "ive.cli", "explore", "--resume", str(out)], capture_output=True, text=True
        )
        assert finished.returncode == 0, finished.stderr
        assert server.errors == []
    live = record_of(out)
    with CachedChatModel(None, out, mode="replay") as cache:
        assert len(cache) == sum(1 for c in live["calls"] if not c[7].startswith("model error"))

    replay = config_for("ive", steps=6, model=f"replay:{out}", save_frames=False)
    explore(replay, tmp_path / "replayed")
    assert_same_run(record_of(tmp_path / "replayed"), live)
    assert any(c["attempts"] and len(c["executed"]) > 1 for _, _, c in live["cycles"])

    interrupted = tmp_path / "replayed-in-parts"  # a replay interrupted and resumed replays the same run too
    on_progress = interrupted_at([2, 4])
    with pytest.raises(Interrupted):
        explore(replay, interrupted, on_progress)
    with pytest.raises(Interrupted):
        resume(interrupted, on_progress)
    resume(interrupted, on_progress)
    assert_same_run(record_of(interrupted), live)


# --- the simulator's exact state ------------------------------------------------------------------------------


def _shuffle(env: TabletopEnv, rng: np.random.Generator, count: int) -> None:
    for _ in range(count):
        poses = env.object_poses()
        a, b = (poses[n] for n in rng.choice(list(poses), 2))
        env.pick_place(a.position[:2], (b.position[0] + rng.uniform(-0.02, 0.02), b.position[1]), rng.uniform(-1, 1))


def test_a_saved_state_restores_a_fresh_env_bit_for_bit_and_its_future_too():
    rng = np.random.default_rng(3)
    with TabletopEnv("vima5", seed=11) as env, TabletopEnv("vima5", seed=5) as fresh:
        _shuffle(env, rng, 4)
        state = env.save_state()
        assert len(state) < 2_000  # 4 commands and 5 bodies, compressed
        fresh.restore_state(state)
        assert fresh.object_poses() == env.object_poses()
        assert np.array_equal(fresh.observe().top.rgb, env.observe().top.rgb)
        future = rng.bit_generator.state
        _shuffle(env, rng, 4)
        rng.bit_generator.state = future
        _shuffle(fresh, rng, 4)
        assert fresh.object_poses() == env.object_poses(), "the next primitives must not diverge either"


def test_a_state_that_is_not_this_envs_is_refused():
    with TabletopEnv("vima5", seed=1) as env, TabletopEnv("vima4", seed=1) as other:
        with pytest.raises(StateError, match="not a saved state"):
            env.restore_state(b"not a state")
        with pytest.raises(StateError, match="objects"):
            env.restore_state(other.save_state())


def test_a_world_without_exact_state_still_resumes_from_poses(tmp_path: Path, caplog):
    class PosesOnly:
        """A tabletop that hides its state methods, like a world that has none."""

        def __init__(self, env: TabletopEnv) -> None:
            self._env = env

        def __getattr__(self, name: str):
            if name in ("save_state", "restore_state"):
                raise AttributeError(name)
            return getattr(self._env, name)

    config = config_for("ive", steps=4, save_frames=False)
    out = tmp_path / "run"
    with TabletopEnv("vima5", seed=0) as env:
        world = PosesOnly(env)
        with pytest.raises(Interrupted):
            explore(config, out, interrupted_at([2]), robot=world)
        with caplog.at_level(logging.WARNING):
            resume(out, robot=world)
    assert "from the recorded poses" in caplog.text
    with RunStore.open(out / "run.sqlite") as store:
        assert store.count_steps() == 4 and store.snapshot().world is None
        assert [r["step"] for r in store.get_meta("inexact_resumes")] == [2]


def test_a_wrapper_claims_no_exact_state_its_world_lacks(tmp_path: Path, caplog):
    """`WorldWrapper` forwards save_state/restore_state only to a world that has them: around one that has
    none, a run records no state and resumes from the poses, with the warning, instead of failing."""

    class PosesOnly(WorldWrapper):
        save_state = restore_state = None  # type: ignore[assignment]

    with TabletopEnv("vima5", seed=0) as env:
        inner = PosesOnly(env)
        assert not isinstance(inner, RestorableWorld)
        world = WorldWrapper(inner)
        with pytest.raises(ValueError, match="PosesOnly cannot save its exact state"):
            world.save_state()
        out = tmp_path / "run"
        with pytest.raises(Interrupted):
            explore(config_for("ive", steps=4, save_frames=False), out, interrupted_at([2]), robot=world)
        with caplog.at_level(logging.WARNING):
            resume(out, robot=world)
    assert "from the recorded poses" in caplog.text
    with RunStore.open(out / "run.sqlite") as store:
        assert store.count_steps() == 4 and store.snapshot().world is None
