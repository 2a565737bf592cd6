"""`ive explore` as a library call: build the world and the agent from a config, run, record everything.

`explore(config, out)` starts a run directory; `resume(out)` continues one that was interrupted
(Ctrl-C or kill -9) from its last complete interaction. A run is a sequence of episodes of
`episode_length` interactions, each from a new seeded layout; memory carries over between episodes,
as the agent's memory would.

Resuming rebuilds what the agent knew (memory, effect model, recent history) by feeding it every
recorded interaction again, puts the objects back where the last interaction left them, and goes on
with a new cycle: a cycle interrupted part-way is cut short there, never replayed. Per-interaction
seeds (explorer and tools reseeded from `(seed, step)`) keep a resumed run reproducible.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from ive import __version__
from ive.agent.baselines import RandomExplorer, RuleExplorer
from ive.agent.loop import CyclePlan, ExplorationLoop, Interaction, LoopConfig
from ive.agent.symbolic import (
    PerceptionDescriber,
    SkillEffectModel,
    SymbolicExplorer,
    SymbolicVerifier,
    ToolFeasibility,
)
from ive.agent.types import ModelCall
from ive.models.accounting import ModelCallRecord
from ive.runs.config import RL_AGENTS, ConfigError, ExploreConfig
from ive.runs.store import CallRecord, CycleRecord, EpisodeRecord, PoseRecord, RunStore, StepRecord
from ive.runs.summary import write_metrics
from ive.scene.graph import SceneGraph
from ive.scene.memory import Memory
from ive.sim import OracleConfig, TabletopEnv
from ive.sim.scene import choose_objects
from ive.tools import DEFAULT_TOOLS, ActionTools, SkillOutcome, parse_skills
from ive.world import Observation, PickPlaceResult, Workspace

CONFIG_FILE = "config.json"
STORE_FILE = "run.sqlite"
MODEL_CACHE_FILE = "model_cache.sqlite"
MAX_EMPTY_CYCLES = 5
"""Consecutive cycles that execute nothing (every plan unusable) before the run stops with an error."""


@dataclass(frozen=True)
class Progress:
    """Where a run stands, for progress bars: interactions done, unique evaluation graphs, failures."""

    step: int
    total: int
    unique_graphs: int
    failures: int


@dataclass(frozen=True)
class ExploreResult:
    """A finished run: its directory, its metrics (as in metrics.json) and the plots written."""

    out: Path
    metrics: dict[str, Any]
    plots: tuple[Path, ...] = field(default=())


OnProgress = Callable[[Progress], None]


class RunError(RuntimeError):
    """A run that cannot go on (e.g. the agent never produced anything executable)."""


def explore(config: ExploreConfig, out: Path, on_progress: OnProgress | None = None) -> ExploreResult:
    """Run `config` into the new run directory `out` and write its metrics and plots."""
    out = Path(out)
    if (out / STORE_FILE).exists():
        raise ConfigError(f"{out} already holds a run: continue it with `ive explore --resume {out}`")
    out.mkdir(parents=True, exist_ok=True)
    config.save(out / CONFIG_FILE)
    with RunStore.create(out / STORE_FILE) as store:
        store.set_meta("config", config.to_dict())
        store.set_meta("method", config.method)
        store.set_meta("started", datetime.now(UTC).isoformat(timespec="seconds"))
        store.set_meta("version", __version__)
        return _run(config, out, store, on_progress, resuming=False)


def resume(out: Path, on_progress: OnProgress | None = None) -> ExploreResult:
    """Continue the interrupted run in `out` from its last complete interaction."""
    out = Path(out)
    config = ExploreConfig.load(out / CONFIG_FILE)
    with RunStore.open(out / STORE_FILE) as store:
        return _run(config, out, store, on_progress, resuming=True)


def _run(
    config: ExploreConfig, out: Path, store: RunStore, on_progress: OnProgress | None, resuming: bool
) -> ExploreResult:
    session_type = _rl_session() if config.agent in RL_AGENTS else _Session
    with session_type(config, out, store) as session:
        if resuming:
            session.restore()
        session.run(on_progress)
    metrics, plots = write_metrics(out, config, store)
    return ExploreResult(out, metrics, tuple(plots))


def _rl_session() -> type:
    from ive.rl.session import RLSession

    return RLSession


def episode_seed(seed: int, episode: int) -> int:
    """The layout seed of an episode: a pure function of the run seed and the episode index."""
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])


def action_key(outcome: SkillOutcome, workspace: Workspace) -> str:
    """The discrete action the metrics count: pick cell > place cell (``"noop"`` if nothing was executed)."""
    result = outcome.result
    if result is None:
        return "noop"
    return pick_place_key(result.pick_xy, result.place_xy, workspace)


def pick_place_key(pick_xy: tuple[float, float], place_xy: tuple[float, float], workspace: Workspace) -> str:
    """The discrete action of a pick-place at these points: pick cell > place cell (``"out"`` off the grid)."""
    pick = workspace.cell_at(*pick_xy) or "out"
    place = workspace.cell_at(*place_xy) or "out"
    return f"{pick}>{place}"


def poses_of(env: TabletopEnv) -> dict[str, PoseRecord]:
    """Ground-truth poses of every object, as the store records them."""
    poses = {}
    for name, pose in env.object_poses().items():
        extent = tuple(float(hi - lo) for lo, hi in zip(pose.extent_min, pose.extent_max, strict=True))
        poses[name] = PoseRecord(tuple(map(float, pose.position)), tuple(map(float, pose.orientation)), extent)
    return poses


def set_poses(env: TabletopEnv, poses: Mapping[str, PoseRecord]) -> None:
    """Put the objects at poses the store recorded (`TabletopEnv.restore_poses`: at rest, nothing simulated)."""
    env.restore_poses({name: (p.position, p.orientation) for name, p in poses.items()})


def put_world_back(env: TabletopEnv, seed: int, episode: int, poses: Mapping[str, PoseRecord]) -> None:
    """After a resume, mid-episode: the episode's layout (`episode_seed(seed, episode)`), then `poses`."""
    env.reset(episode_seed(seed, episode))
    set_poses(env, poses)


class Recorder:
    """Writes what happens in the world into the run directory: episodes, interactions, frames, progress.

    Shared by every kind of session (the IVE loop, RL agents), so all methods record the same things
    the same way and the metrics compare like with like.
    """

    def __init__(self, config: ExploreConfig, out: Path, store: RunStore, env: TabletopEnv) -> None:
        self.config = config
        self.out = out
        self.store = store
        self.env = env
        self.frames = out / "frames"
        if config.save_frames:
            self.frames.mkdir(exist_ok=True)
        self.seen: set[str] = set()
        self.failures = 0
        self.steps_done = 0
        self._clock = time.perf_counter()
        for episode in store.episodes():
            self.seen.add(episode.eval_graph)
        for step in store.steps():
            self.seen.add(step.eval_graph)
            self.failures += not step.succeeded
            self.steps_done += 1

    def eval_graph(self) -> SceneGraph:
        return self.env.evaluation_graph()

    def begin_episode(self, episode: int, seed: int, first_step: int, agent_graph: SceneGraph | None) -> None:
        evaluation = self.eval_graph().to_text()
        self.seen.add(evaluation)
        agent = agent_graph.to_text() if agent_graph is not None else ""
        self.store.begin_episode(EpisodeRecord(episode, seed, first_step, agent, evaluation, poses_of(self.env)))
        self._save_frames(self.env.observe(), f"episode{episode:03d}_start")
        self._clock = time.perf_counter()

    def record(
        self,
        step: int,
        cycle: int,
        skill: str,
        outcome: dict[str, Any],
        succeeded: bool,
        action: str,
        observation: Observation,
        agent_before: SceneGraph | None = None,
        agent_after: SceneGraph | None = None,
        new_cycle: dict[str, Any] | None = None,
        calls: Sequence[CallRecord] = (),
    ) -> None:
        """Record one interaction (and the cycle that planned it, when it is the cycle's first)."""
        evaluation = self.eval_graph().to_text()
        now = time.perf_counter()
        record = StepRecord(
            step=step,
            episode=step // self.config.episode_length,
            cycle=cycle,
            skill=skill,
            succeeded=succeeded,
            outcome=outcome,
            agent_before=agent_before.to_text() if agent_before is not None else "",
            agent_graph=agent_after.to_text() if agent_after is not None else "",
            eval_graph=evaluation,
            poses=poses_of(self.env),
            action_key=action,
            seconds=now - self._clock,
        )
        self._clock = now
        self._save_frames(observation, f"step{step:05d}")
        cycle_record = CycleRecord(cycle, step, new_cycle) if new_cycle is not None else None
        self.store.record_interaction(record, cycle_record, calls)
        self.seen.add(evaluation)
        self.failures += not succeeded
        self.steps_done = step + 1

    def progress(self) -> Progress:
        return Progress(self.steps_done, self.config.steps, len(self.seen), self.failures)

    def _save_frames(self, observation: Observation, stem: str) -> None:
        if not self.config.save_frames:
            return
        for name, view in observation.views.items():
            Image.fromarray(view.rgb).save(self.frames / f"{stem}_{name}.png")


def make_env(config: ExploreConfig) -> TabletopEnv:
    """The run's world. Without a preset the objects are drawn once from the run seed, so every
    episode re-lays the same objects (the agent's memory and the metrics are over one object set)."""
    objects = None if config.preset else choose_objects(np.random.default_rng(config.seed), config.n_objects)
    return TabletopEnv(
        preset=config.preset,
        objects=objects,
        seed=episode_seed(config.seed, 0),
        oracle=OracleConfig(level=config.oracle_level),
    )


class _Session:
    """One process's share of a run of the IVE loop (or the random tool selector): world, agent, recorder."""

    def __init__(self, config: ExploreConfig, out: Path, store: RunStore) -> None:
        self.config = config
        self.out = out
        self.store = store
        self.env = make_env(config)
        try:
            self.memory = Memory()
            self.loop = build_loop(config, self.env, self.memory, out)
            self.recorder = Recorder(config, out, store, self.env)
        except BaseException:
            self.env.close()
            raise

    def __enter__(self) -> _Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.env.close()

    # --- resuming ----------------------------------------------------------------------------

    def restore(self) -> None:
        """Rebuild the agent's knowledge from the store and put the world back where it was left."""
        objects = self.env.objects
        steps = list(self.store.steps())
        for episode in self.store.episodes():
            if episode.agent_graph and (not steps or episode.first_step <= steps[-1].step):
                self.loop.remember_start(SceneGraph.parse(episode.agent_graph, objects=objects))
        for step in steps:
            parsed = parse_skills(step.skill, objects, DEFAULT_TOOLS)
            before = SceneGraph.parse(step.agent_before, objects=objects)
            after = SceneGraph.parse(step.agent_graph, objects=objects)
            if parsed.skills:
                self.loop.learn(before, parsed.skills[0], after, step.succeeded, step.outcome.get("message", ""))
        for cycle in list(self.store.cycles())[-self.config.history :]:
            executed = parse_skills("\n".join(cycle.record.get("executed", [])), objects, DEFAULT_TOOLS)
            self.loop.history.actions.append(executed.skills)
        done = len(steps)
        if done and done % self.config.episode_length:
            episode = (done - 1) // self.config.episode_length
            put_world_back(self.env, self.config.seed, episode, steps[-1].poses)
            self.loop.forget_scene()

    # --- running -------------------------------------------------------------------------------

    def run(self, on_progress: OnProgress | None = None) -> None:
        config = self.config
        step = self.recorder.steps_done
        empty_cycles = 0
        if on_progress:
            on_progress(self.recorder.progress())
        while step < config.steps:
            if step % config.episode_length == 0:
                self._begin_episode(step)
            budget = min(config.episode_length - step % config.episode_length, config.steps - step)
            plan = self._cycle(step, budget, on_progress)
            empty_cycles = 0 if plan.skills else empty_cycles + 1
            if empty_cycles >= MAX_EMPTY_CYCLES:
                raise RunError(
                    f"{empty_cycles} cycles in a row produced nothing to execute (last attempts: "
                    f"{[a.error for a in plan.attempts]}); the run store keeps every attempt and model call"
                )
            step = self.recorder.steps_done

    def _cycle(self, step: int, budget: int, on_progress: OnProgress | None) -> CyclePlan:
        """Plan once and execute up to `budget` skills, recording each interaction as it happens."""
        store = self.store
        cycle = store.next_cycle()
        before = dict(self.loop.timings.seconds)
        recorded = False  # whether an interaction (and so the cycle with it) is in the store
        errors: list[str] = []

        def on_interaction(interaction: Interaction, plan: CyclePlan) -> None:
            nonlocal recorded
            first = not recorded
            calls = [*(plan.calls if first else ()), *interaction.calls]
            errors.extend(c.error for c in calls)
            self.recorder.record(
                step=interaction.index,
                cycle=cycle,
                skill=str(interaction.skill),
                outcome=outcome_record(interaction.outcome),
                succeeded=interaction.outcome.succeeded,
                action=action_key(interaction.outcome, self.env.workspace),
                observation=interaction.observation,
                agent_before=interaction.before,
                agent_after=interaction.after,
                new_cycle=plan.to_dict() if first else None,
                calls=[call_record(c, cycle, interaction.index) for c in calls],
            )
            recorded = True
            if on_progress:
                on_progress(self.recorder.progress())

        plan = self.loop.cycle(budget, on_interaction, step)
        seconds = {k: v - before.get(k, 0.0) for k, v in self.loop.timings.seconds.items()}
        record = {**plan.to_dict(), "seconds": seconds}
        if recorded:
            store.update_cycle(cycle, record)
        else:
            calls = [call_record(c, cycle, None) for c in plan.calls]
            store.record_cycle(CycleRecord(cycle, step, record), calls)
            errors.extend(c.error for c in plan.calls)
        misses = [e for e in errors if e.startswith("model error: replay miss")]
        if misses:
            raise RunError(f"the replay diverged from its recording ({misses[0].removeprefix('model error: ')})")
        return plan

    def _begin_episode(self, step: int) -> None:
        episode = step // self.config.episode_length
        seed = episode_seed(self.config.seed, episode)
        self.env.reset(seed)
        self.loop.forget_scene()
        _, graph = self.loop.observe()
        self.loop.remember_start(graph)
        self.recorder.begin_episode(episode, seed, step, graph)


# --- building the agent -----------------------------------------------------------------------


def build_loop(config: ExploreConfig, env: TabletopEnv, memory: Memory, out: Path | None = None) -> ExplorationLoop:
    """The loop `config` describes, over `env`: which describer, explorer and verifier, and their knobs."""
    objects = env.objects
    tools = ActionTools(env, env.workspace, seed=config.seed)
    effects = SkillEffectModel()
    loop_config = LoopConfig(
        max_skills=config.max_skills,
        history=config.history,
        tau=config.tau,
        max_replans=config.replans,
        use_memory=config.use_memory,
        use_verifier=config.use_verifier,
    )
    if config.agent == "random":
        explorer = RandomExplorer(objects, DEFAULT_TOOLS, seed=config.seed)
        loop_config = LoopConfig(max_skills=1, history=config.history, use_memory=False, use_verifier=False)
        return ExplorationLoop(env, PerceptionDescriber(objects, env.workspace), explorer, None, tools, memory,
                               loop_config, None, seed=config.seed)  # fmt: skip
    model = open_model(config, out) if config.model else None
    if model is not None:
        from ive.agent import VLMDescriber, VLMVerifier
        from ive.agent.grammar import describer_grammar, explorer_grammar, verifier_grammar
        from ive.models import accepts_grammar
        from ive.sim import grid_overlay

        constrained = accepts_grammar(model)
        describer = VLMDescriber(model, objects, grammar=describer_grammar(objects) if constrained else None)
        verifier = VLMVerifier(
            model, objects, DEFAULT_TOOLS, history=config.history, grammar=verifier_grammar() if constrained else None
        )
        explorer_constraint = (
            explorer_grammar(objects, tools=DEFAULT_TOOLS, max_skills=config.max_skills) if constrained else None
        )
        grid = lambda observation: grid_overlay(observation.top, env.workspace)  # noqa: E731
    else:
        describer = PerceptionDescriber(objects, env.workspace)
        feasible = ToolFeasibility(tools.plan, env.workspace)
        verifier = SymbolicVerifier(effects, workspace=env.workspace, feasible=feasible)
        grid = None
        explorer_constraint = None
    explorer_name = config.resolved_explorer
    if explorer_name == "rule":
        explorer = RuleExplorer(objects, seed=config.seed)
    elif explorer_name == "vlm":
        from ive.agent import VLMExplorer

        explorer = VLMExplorer(
            model, objects, DEFAULT_TOOLS, config.max_skills, grid_renderer=grid, grammar=explorer_constraint
        )
    else:
        explorer = SymbolicExplorer(
            objects,
            effects,
            memory if config.use_memory else None,
            DEFAULT_TOOLS,
            max_skills=config.max_skills,
            lookahead=config.lookahead,
            seed=config.seed,
            workspace=env.workspace,
        )
    return ExplorationLoop(env, describer, explorer, verifier, tools, memory, loop_config, effects, seed=config.seed)


def open_model(config: ExploreConfig, out: Path | None):
    """The model backend of `config.model`; live backends record every call into the run's cache."""
    from ive.models import CachedChatModel, from_spec, parse_spec

    spec = parse_spec(config.model)
    model = from_spec(spec)
    if spec.kind == "replay" or out is None:
        return model
    return CachedChatModel(model, out / MODEL_CACHE_FILE, mode="record")


# --- records ----------------------------------------------------------------------------------


def outcome_record(outcome: SkillOutcome) -> dict[str, Any]:
    """A skill outcome as JSON: success, failure kind, message, points and what the robot reported."""
    result = outcome.result
    return {
        "succeeded": outcome.succeeded,
        "failure": str(outcome.failure) if outcome.failure is not None else None,
        "message": outcome.message,
        "pick_point": list(outcome.pick_point) if outcome.pick_point is not None else None,
        "place_point": list(outcome.place_point) if outcome.place_point is not None else None,
        **robot_record(result),
        "disturbed": list(outcome.disturbed),
    }


def robot_record(result: PickPlaceResult | None) -> dict[str, Any]:
    """What the robot reported of a pick-place, as JSON: the object picked, where it came to rest, and
    what left the workspace or toppled (None, None, [], [] when nothing was executed)."""
    return {
        "picked": result.picked if result is not None else None,
        "rest_position": list(result.rest_position) if result is not None and result.rest_position else None,
        "left_workspace": list(result.left_workspace) if result is not None else [],
        "toppled": list(result.toppled) if result is not None else [],
    }


def call_record(call: ModelCall, cycle: int, step: int | None) -> CallRecord:
    """One model call as the store accounts it: prompt text, image hashes, reply, tokens, latency, cost."""
    return CallRecord.at(ModelCallRecord.of(call), cycle, step)
