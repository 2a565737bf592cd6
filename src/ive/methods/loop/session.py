"""`LoopSession`: runs the loop of a `LoopAgent`, records every interaction through the run's recorder,
and rebuilds what the agent knew on resume (see the package docstring for what resuming keeps)."""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ive.agent.loop import CyclePlan, Interaction
from ive.agent.types import ModuleFailed, RecordsCalls
from ive.models.base import ChatModel
from ive.perception import VOCABULARIES
from ive.runs.recorder import OnProgress, episode_seed, put_world_back
from ive.runs.store import CallRecord, CycleRecord, StepRecord
from ive.scene.graph import RelationVocabulary, SceneGraph, SceneGraphError, parse_recorded
from ive.scene.memory import Memory
from ive.tools import Skill

from ..registry import RunContext
from ..run import RunError
from .config import (
    MAX_EMPTY_CYCLES,
    MODEL_CACHE_FILE,
    MODULES,
    REPLAY_MISS,
    ExplorerFactory,
    LoopAgent,
    chat_model_name,
    limit_reached,
    module_models,
    unenforced_limits,
)
from .records import action_key, call_record, cycles_text, outcome_record
from .wiring import build_loop, open_models

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class _Unfinished:
    """A cycle the interrupted process left part-way: its number, the skills of its plan still to execute
    (from interaction `step` on), its record, and the tools' random generator state after its last
    interaction."""

    cycle: int
    step: int
    skills: tuple[Skill, ...]
    record: dict[str, Any]
    tools_rng: dict[str, Any]


class _LimitReached(Exception):
    """A limit of the run (`LoopAgent.max_calls`, `max_cost`) is reached: the run stops, cleanly, after the
    interaction recorded last. `limit` is its flag (``max-cost``), the message says by how much."""

    def __init__(self, limit: str, message: str) -> None:
        super().__init__(message)
        self.limit = limit


class _Diverged(Exception):
    """A replay asked for a request its recording lacks; raised before the interaction is recorded.

    `calls` are the interaction's calls (with no step: it is not recorded), `plan` its cycle's record.
    """

    def __init__(self, message: str, calls: Sequence[CallRecord], plan: dict[str, Any] | None) -> None:
        super().__init__(message)
        self.calls = tuple(replace(c, step=None) for c in calls)
        self.plan = plan


class LoopSession:
    """One process's share of a run of the IVE loop (or an ablation, or the random tool selector).

    `explorer` builds an Explorer of a method's own in place of the one the config names (see
    `build_loop`): a method that is the loop with a new explorer is ``lambda context:
    LoopSession(context, explorer=MyExplorer)``.
    """

    def __init__(self, context: RunContext, explorer: ExplorerFactory | None = None) -> None:
        self.context = context
        self.config = context.config
        self.agent: LoopAgent = context.config.agent  # type: ignore[assignment]
        self.store = context.store
        self.world = context.world
        self.recorder = context.recorder
        # every vocabulary a describer of the loop writes: the paper's lies within each of the agent's
        self.memory = Memory(relations=VOCABULARIES[self.agent.vocabulary].relations)
        served = module_models(self.agent, context.models) if context.models is not None else {}
        opened = open_models(self.agent, context.out, skip=served)
        self._opened: dict[int, tuple[ChatModel, set[str]]] = {}
        """The backends this session opened (it closes them): by object, with the modules each one serves."""
        for module, model in opened.items():
            self._opened.setdefault(id(model), (model, set()))[1].add(module)
        self.backends = {m: self.agent.backends.get(m) or chat_model_name(model) for m, model in served.items()}
        """How the stop message names each module's backend: its spec, or the name of a model passed in."""
        self.backends.update({m: self.agent.backends[m] for m in opened})
        self.loop = build_loop(
            self.agent, self.world, self.memory, self.config.seed, context.out, context.tools,
            {**opened, **served}, explorer,
        )  # fmt: skip
        for note in unenforced_limits(self.agent):  # the CLI prints them before the run starts
            logger.info(note)
        self.exact_resume = True
        """False once a resume could not continue exactly (a world that saves no state, an old store)."""
        self._unfinished: _Unfinished | None = None
        self._vocabulary: RelationVocabulary | None = None
        self._failed_cycles = 0
        self._empty_cycles = 0

    def __enter__(self) -> LoopSession:
        return self

    def __exit__(self, *exc: object) -> None:
        for model, _ in self._opened.values():
            close = getattr(model, "close", None)
            if callable(close):
                close()

    # --- resuming ----------------------------------------------------------------------------

    def restore(self) -> None:
        """Rebuild the agent's knowledge from the store, put the world (and the agent's view of it) back
        exactly where the last interaction left them, and find the cycle it left part-way, if any."""
        steps = list(self.store.steps())
        cycles = list(self.store.cycles())
        self._vocabulary = self._describer_vocabulary()
        self._relearn(steps)
        for cycle in cycles[-self.agent.history :]:
            self.loop.history.actions.append(self._skills(cycle.record.get("executed", []), cycle.first_step))
        self._cut_model_cache()
        done = len(steps)
        if not done or done % self.config.episode_length == 0:
            self._count_cycles(cycles, ())
            return  # the next cycle begins a new episode from its seeded layout
        last = steps[-1]
        snapshot = self.store.snapshot()
        if snapshot is not None and snapshot.step != last.step:
            snapshot = None
        episode = (done - 1) // self.config.episode_length
        exact_state = snapshot.world if snapshot is not None else None
        if not put_world_back(self.world, self.config.seed, episode, last.poses, exact_state):
            self._inexact(done, "from the recorded poses: no exact state of the world was saved")
        if last.agent_graph:  # the graph the agent carried into its next cycle, and the view of the world now
            self.loop.carry_scene(self._graph(last.agent_graph))  # the view now, as a model is shown it
        else:
            self.loop.forget_scene()
        self._unfinished = self._unfinished_cycle(cycles, steps, snapshot.agent if snapshot is not None else None)
        self._count_cycles(cycles, (self._unfinished.cycle,) if self._unfinished is not None else ())

    def _inexact(self, step: int, why: str) -> None:
        """Say (a warning, and the store's meta ``inexact_resumes``) that this resume is not exact, and why."""
        self.exact_resume = False
        logger.warning(
            "resuming %s at interaction %d %s; the run goes on, but not as it would have", self.context.out, step, why
        )
        earlier = self.store.get_meta("inexact_resumes", [])
        self.store.set_meta("inexact_resumes", [*earlier, {"step": step, "why": why}])

    def _relearn(self, steps: Sequence[StepRecord]) -> None:
        """Feed the recorded interactions to the agent in the order it learnt them: each episode's first
        graph just before that episode's first interaction."""
        starts = {e.episode: e for e in self.store.episodes()}
        started: set[int] = set()
        for step in steps:
            if step.episode not in started:
                started.add(step.episode)
                episode = starts.get(step.episode)
                if episode is not None and episode.agent_graph:
                    self.loop.remember_start(self._graph(episode.agent_graph))
            skill = self._skills([step.skill], step.step)[0]
            before = self._graph(step.agent_before)
            after = self._graph(step.agent_graph)
            self.loop.learn(before, skill, after, step.succeeded, step.outcome.get("message", ""))

    def _graph(self, text: str) -> SceneGraph:
        """A recorded agent graph read back as the agent had it: in its describer's relation vocabulary (the
        very object: modules may tell vocabularies apart by identity), else in the one the text uses."""
        if self._vocabulary is not None:
            try:
                return SceneGraph.parse(text, self.world.objects, self._vocabulary)
            except SceneGraphError:
                pass
        return parse_recorded(text, self.world.objects)

    def _describer_vocabulary(self) -> RelationVocabulary | None:
        """The relation vocabulary the describer writes: its `relations`, or (for one that calls no model)
        that of a graph it describes now."""
        describer = self.loop.describer
        vocabulary = getattr(describer, "relations", None)
        if isinstance(vocabulary, RelationVocabulary):
            return vocabulary
        if isinstance(describer, RecordsCalls):
            return None  # describing would be a model call the uninterrupted run never made
        try:
            return describer.describe(self.world.observe()).relations
        except ModuleFailed:
            return None

    def _skills(self, texts: Iterable[str], step: int) -> tuple[Skill, ...]:
        """The recorded skills `texts`, read with the run's tools; RunError for one that does not read."""
        tools = self.loop.tools.tools
        skills = []
        for text in texts:
            parsed = tools.parse(text, self.world.objects)
            if not parsed.skills:
                problem = parsed.errors[0].message if parsed.errors else "no skill in it"
                raise RunError(
                    f"cannot resume: step {step}'s skill {text!r} does not read with the run's tools "
                    f"({problem}); is the plugin that registers its tool imported?"
                )
            skills.append(parsed.skills[0])
        return tuple(skills)

    def _unfinished_cycle(
        self, cycles: Sequence[CycleRecord], steps: Sequence[StepRecord], agent_state: Mapping[str, Any] | None
    ) -> _Unfinished | None:
        """The last cycle, when the process was killed before it executed all it would have: its record has
        no timings yet, its last interaction did not end the plan (a failure does) and skills within its
        budget remain."""
        last = steps[-1]
        if not cycles or cycles[-1].cycle != last.cycle or "seconds" in cycles[-1].record:
            return None
        cycle = cycles[-1]
        first = cycle.first_step
        budget = min(self.config.episode_length - first % self.config.episode_length, self.config.steps - first)
        planned = list(cycle.record.get("executed", []))[:budget]
        executed = sum(1 for s in steps if s.cycle == cycle.cycle)
        if executed >= len(planned) or (not last.succeeded and self.loop.config.stop_on_failure):
            return None
        rng = (agent_state or {}).get("tools_rng")
        if not isinstance(rng, dict):
            self._inexact(len(steps), f"with cycle {cycle.cycle} cut short: its tools' random state was not saved")
            return None
        skills = self._skills(planned[executed:], last.step + 1)
        return _Unfinished(cycle.cycle, last.step + 1, skills, cycle.record, rng)

    def _cut_model_cache(self) -> None:
        """Cut the run's own model cache back to the answered calls its store holds
        (`CachedChatModel.resume_after`): a replay of the resumed run then finds what the run used. Caches on
        one file (several backends record into the run's one) count the answered calls of the modules they
        serve together."""
        from ive.models.cache import CachedChatModel

        by_path: dict[Path, list[tuple[CachedChatModel, set[str]]]] = {}
        for cache, modules in self._opened.values():
            if not isinstance(cache, CachedChatModel):
                continue
            if cache.mode == "record" and cache.path != self.context.out / MODEL_CACHE_FILE:
                continue
            by_path.setdefault(cache.path, []).append((cache, modules))
        if not by_path:
            return
        calls = [call for call in self.store.model_calls() if call.model]
        for caches in by_path.values():
            served = set().union(*(modules for _, modules in caches))
            answered = sum(1 for call in calls if call.module in served)
            for cache, _ in caches:
                dropped = cache.resume_after(answered)
                if cache.mode == "record" and dropped:
                    logger.info("dropped %d model calls recorded after the last stored interaction", dropped)

    def _count_cycles(self, cycles: Sequence[CycleRecord], skip: Sequence[int]) -> None:
        """The counters `run` stops on, as the uninterrupted run had them after the cycles in the store
        (`skip`: a cycle still to finish, counted when it ends)."""
        calls: dict[int, list[tuple[str, str]]] = {}
        for call in self.store.model_calls():
            calls.setdefault(call.cycle, []).append((call.module, call.error))
        for cycle in cycles:
            if cycle.cycle in skip:
                continue
            self._empty_cycles = 0 if cycle.record.get("executed") else self._empty_cycles + 1
            self._failed_cycles = self._failed_cycles + 1 if _failed_modules(calls.get(cycle.cycle, [])) else 0

    # --- running -------------------------------------------------------------------------------

    def run(self, on_progress: OnProgress | None = None) -> None:
        """Explore until the budget is spent, or a limit (`LoopAgent.max_calls`, `max_cost`) is reached: then the
        store's meta ``stopped`` says which and why, and the run can be resumed with a higher one."""
        self.store.set_meta("stopped", None)
        try:
            self._run(on_progress)
        except _LimitReached as reached:
            totals = self.recorder.calls
            self.store.set_meta(
                "stopped",
                {
                    "limit": reached.limit,
                    "message": str(reached),
                    "step": self.recorder.steps_done,
                    "model_calls": totals.calls,
                    "cost_usd": totals.cost_usd if totals.priced_calls else None,
                },
            )
            logger.info("%s stopped after %d interactions: %s", self.context.out, self.recorder.steps_done, reached)

    def _run(self, on_progress: OnProgress | None) -> None:
        config = self.config
        if on_progress:
            on_progress(self.recorder.progress())
        if self._unfinished is not None:
            unfinished, self._unfinished = self._unfinished, None
            self._finish_cycle(unfinished, on_progress)
        step = self.recorder.steps_done
        while step < config.steps:
            self._check_limits()
            if step % config.episode_length == 0:
                self._begin_episode(step)
            budget = min(config.episode_length - step % config.episode_length, config.steps - step)
            plan = self._cycle(step, budget, on_progress)
            self._empty_cycles = 0 if plan.skills else self._empty_cycles + 1
            if self._empty_cycles >= MAX_EMPTY_CYCLES:
                raise RunError(
                    f"{cycles_text(self._empty_cycles)} in a row produced nothing to execute (last attempts: "
                    f"{[a.error for a in plan.attempts]}); the run store keeps every attempt and model call"
                )
            step = self.recorder.steps_done

    def _check_limits(self) -> None:
        """`_LimitReached` once the run's model calls (all the store holds) reach a limit of its agent."""
        if self.recorder.steps_done >= self.config.steps:
            return  # the run is complete: nothing to stop
        reached = limit_reached(self.agent, self.recorder.calls)
        if reached is not None:
            raise _LimitReached(*reached)

    def _cycle(self, step: int, budget: int, on_progress: OnProgress | None) -> CyclePlan:
        """Plan once and execute up to `budget` skills, recording each interaction as it happens; a limit
        reached by an interaction stops the cycle after it (the rest of its plan is what a resume executes)."""
        store = self.store
        cycle = store.next_cycle()
        before = dict(self.loop.timings.seconds)
        recorded = False  # whether an interaction (and so the cycle with it) is in the store
        made: list[tuple[str, str]] = []  # (module, error) of every call of the cycle
        done: list[Interaction] = []
        latest: list[CyclePlan] = []

        def on_interaction(interaction: Interaction, plan: CyclePlan) -> None:
            nonlocal recorded
            first = not recorded
            made_now = (*(plan.calls if first else ()), *interaction.calls)
            calls = [call_record(c, cycle, interaction.index) for c in made_now]
            self._record(interaction, cycle, plan.to_dict() if first else None, calls, on_progress)
            recorded = True
            made.extend((c.module, c.error) for c in calls)
            done.append(interaction)
            latest[:] = [plan]
            self._check_limits()

        try:
            plan = self.loop.cycle(budget, on_interaction, step)
        except _Diverged as diverged:
            if recorded:
                self.recorder.add_calls(diverged.calls)
            else:
                record = {**(diverged.plan or {}), "source": "replay diverged"}
                self.recorder.record_cycle(CycleRecord(cycle, step, record), diverged.calls)
            raise RunError(str(diverged)) from None
        except _LimitReached:
            plan = latest[0]
            ended = len(done) >= min(len(plan.skills), budget) or (
                not done[-1].outcome.succeeded and self.loop.config.stop_on_failure
            )
            if ended:  # nothing of the plan is left for a resume: the cycle is complete, timings and all
                seconds = {k: v - before.get(k, 0.0) for k, v in self.loop.timings.seconds.items()}
                store.update_cycle(cycle, {**plan.to_dict(), "seconds": seconds})
            raise
        seconds = {k: v - before.get(k, 0.0) for k, v in self.loop.timings.seconds.items()}
        record = {**plan.to_dict(), "seconds": seconds}
        if recorded:
            store.update_cycle(cycle, record)
        else:
            calls = [call_record(c, cycle, None) for c in plan.calls]
            self.recorder.record_cycle(CycleRecord(cycle, step, record), calls)
            made.extend((c.module, c.error) for c in calls)
            misses = [c.error for c in calls if c.error.startswith(REPLAY_MISS)]
            if misses:
                raise RunError(_diverged_message(misses[0]))
        self._check_models(made)
        return plan

    def _record(
        self,
        interaction: Interaction,
        cycle: int,
        new_cycle: dict[str, Any] | None,
        calls: Sequence[CallRecord],
        on_progress: OnProgress | None,
    ) -> None:
        """Record one interaction with its calls and the tools' generator state, unless one of its calls
        missed its replay: then `_Diverged`, and nothing of the interaction is written."""
        misses = [c.error for c in calls if c.error.startswith(REPLAY_MISS)]
        if misses:
            raise _Diverged(_diverged_message(misses[0]), calls, new_cycle)
        self.recorder.record(
            step=interaction.index,
            cycle=cycle,
            skill=str(interaction.skill),
            outcome=outcome_record(interaction.outcome),
            succeeded=interaction.outcome.succeeded,
            action=action_key(interaction.outcome, self.world.workspace),
            observation=interaction.observation,
            agent_before=interaction.before,
            agent_after=interaction.after,
            new_cycle=new_cycle,
            calls=calls,
            agent_state={"tools_rng": self.loop.tools.rng.bit_generator.state},
        )
        if on_progress:
            on_progress(self.recorder.progress())

    def _finish_cycle(self, unfinished: _Unfinished, on_progress: OnProgress | None) -> None:
        """Execute the rest of the plan of the cycle the interrupted process left part-way, as
        `ExplorationLoop.cycle` would have: skill, observe, describe, learn, record, stop at a failure."""
        loop = self.loop
        rng = np.random.default_rng()
        rng.bit_generator.state = unfinished.tools_rng
        loop.tools.rng = rng
        observation, before = loop.observe()
        timings = dict(loop.timings.seconds)
        made = [(c.module, c.error) for c in self.store.model_calls() if c.cycle == unfinished.cycle]
        for offset, skill in enumerate(unfinished.skills):
            with loop.timings.measure("execute"):
                outcome = loop.tools.execute(skill)
                observation = loop.robot.observe()
            with loop.timings.measure("describe"):
                after = loop.describe(observation, fallback=before)
            with loop.timings.measure("learn"):
                loop.learn(before, skill, after, outcome.succeeded, outcome.message)
            index = unfinished.step + offset
            interaction = Interaction(index, skill, before, after, outcome, observation, tuple(loop.take_calls()))
            calls = [call_record(c, unfinished.cycle, index) for c in interaction.calls]
            try:
                self._record(interaction, unfinished.cycle, None, calls, on_progress)
            except _Diverged as diverged:
                self.recorder.add_calls(diverged.calls)
                raise RunError(str(diverged)) from None
            made.extend((c.module, c.error) for c in calls)
            before = after
            if not outcome.succeeded and loop.config.stop_on_failure:
                break
            if offset + 1 < len(unfinished.skills):
                self._check_limits()  # the rest of the plan is then what the next resume executes
        loop.carry_scene(before, observation)
        seconds = {k: v - timings.get(k, 0.0) for k, v in loop.timings.seconds.items()}
        self.store.update_cycle(unfinished.cycle, {**unfinished.record, "seconds": seconds})
        self._empty_cycles = 0
        self._check_models(made)

    def _check_models(self, calls: Sequence[tuple[str, str]]) -> None:
        """Count a cycle in which a module produced nothing usable (`calls`: its (module, error) pairs);
        RunError naming the module, the backend and the last error after `max_failed_cycles` in a row."""
        failed = _failed_modules(calls)
        self._failed_cycles = self._failed_cycles + 1 if failed else 0
        if not failed or self._failed_cycles < self.agent.max_failed_cycles:
            return
        modules = " and ".join(f"the {m}" for m in failed)
        last = next(error for module, error in reversed(calls) if module in failed and error)
        if len(last) > 400:
            last = last[:400] + "..."
        backends = list(dict.fromkeys(self.backends.get(m, "?") for m in failed))
        named = (
            f"model {backends[0]}"
            if len(backends) == 1
            else "models " + ", ".join(f"the {m}'s {self.backends.get(m, '?')}" for m in failed)
        )
        raise RunError(
            f"{modules} produced nothing usable in {cycles_text(self._failed_cycles)} in a row ({named}); last error: "
            f"{last} (every call is in the run store; check the model server, or raise --max-failed-cycles)"
        )

    def _begin_episode(self, step: int) -> None:
        episode = step // self.config.episode_length
        seed = episode_seed(self.config.seed, episode)
        self.world.reset(seed)
        self.loop.forget_scene()
        _, graph = self.loop.observe()
        self.loop.remember_start(graph)
        self.recorder.begin_episode(episode, seed, step, graph)


def _failed_modules(calls: Sequence[tuple[str, str]]) -> list[str]:
    """The modules (in the loop's order) that made calls in a cycle and got nothing usable from any."""
    usable: dict[str, bool] = {}
    for module, error in calls:
        usable[module] = usable.get(module, False) or not error
    order = {m: i for i, m in enumerate(MODULES)}
    return sorted((m for m, ok in usable.items() if not ok), key=lambda m: order.get(m, len(order)))


def _diverged_message(error: str) -> str:
    what = error.removeprefix("model error: ")
    return f"the replay diverged from its recording ({what}); nothing of this interaction was recorded"
