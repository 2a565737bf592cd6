"""A run store read as the page's timeline: the scene at each episode's start and after each interaction.

`RunReader` opens a run's store on a connection of its own that never writes (``PRAGMA query_only``),
so it reads a run another thread or process is still writing (SQLite's WAL lets readers see every
committed interaction) and `refresh()` picks up what was stored since. Each `Position` is one scene
the page can show (the step slider's stops): an episode's start, or the scene after interaction k,
with both graphs, the outcome, and the unique-graph counts so far (evaluation graphs as the
metrics count them, episode starts included; and the agent's own). It knows nothing of HTTP.
"""

from __future__ import annotations

import sqlite3
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ive.runs.config import ExploreConfig
from ive.runs.recorder import CONFIG_FILE, FRAMES_DIR, STORE_FILE
from ive.runs.store import (
    EpisodeRecord,
    PoseRecord,
    RunStore,
    RunStoreError,
    StepRecord,
    check_schema,
    closed_if_foreign,
)
from ive.runs.summary import read_metrics
from ive.scene.graph import SceneGraphError, parse_recorded


@dataclass(frozen=True)
class Position:
    """One scene of a run as the page shows it.

    Attributes:
        index: its place in the run's timeline (0 is the first episode's start).
        kind: ``start`` (an episode's first layout) or ``step`` (the scene after an interaction).
        episode, step: the episode, and the interaction (for a start, the first interaction of the episode).
        frame: the frames' file stem in the run's ``frames/`` (``step00012``, ``episode001_start``).
        agent_graph, eval_graph: the perceived and the evaluation scene graph (the paper's text format).
        skill, succeeded, failure, message, cycle: the interaction's, for a step.
        new: the evaluation graph is visited for the first time here.
        unique_eval, unique_agent: distinct evaluation / perceived graphs up to here.
        poses: ground-truth poses (to render the scene when no frame was saved).
    """

    index: int
    kind: str
    episode: int
    step: int
    frame: str
    agent_graph: str
    eval_graph: str
    new: bool
    unique_eval: int
    unique_agent: int
    poses: dict[str, PoseRecord]
    skill: str = ""
    succeeded: bool | None = None
    failure: str | None = None
    message: str = ""
    cycle: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """The position as the page reads it: graphs as nodes and edges as well as text."""
        return {
            "index": self.index,
            "kind": self.kind,
            "episode": self.episode,
            "step": self.step,
            "frame": self.frame,
            "agent_graph": graph_record(self.agent_graph),
            "eval_graph": graph_record(self.eval_graph),
            "new": self.new,
            "unique_eval": self.unique_eval,
            "unique_agent": self.unique_agent,
            "skill": self.skill,
            "succeeded": self.succeeded,
            "failure": self.failure,
            "message": self.message,
            "cycle": self.cycle,
        }


def graph_record(text: str) -> dict[str, Any]:
    """A scene graph in the paper's text format as ``{"text", "nodes", "edges": [[subject, relation, object]]}``,
    read with whatever relation names it uses (``To The Left Of (close)``, an oracle's or an agent's own)."""
    if not text:
        return {"text": "", "nodes": [], "edges": []}
    try:
        graph = parse_recorded(text)
    except SceneGraphError:
        return {"text": text, "nodes": [], "edges": []}
    return {"text": graph.to_text(), "nodes": list(graph.nodes), "edges": [list(edge) for edge in graph.edges]}


class RunReader:
    """The timeline of the run in `run_dir`, read incrementally and safely from several threads."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = Path(run_dir)
        path = self.run_dir / STORE_FILE
        if not path.is_file():
            raise RunStoreError(f"no run store at {path}: is it a run directory written by `ive explore`?")
        self.config = ExploreConfig.load(self.run_dir / CONFIG_FILE)
        db = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
        with closed_if_foreign(db, path):
            db.execute("PRAGMA query_only = ON")
            check_schema(db, path)  # a foreign or damaged file is named as such, not met mid-page
        self.store = RunStore(db, path)
        self.method = self.store.get_meta("method", "")
        self.positions: list[Position] = []
        self._lock = threading.RLock()
        self._started: dict[int, int] = {}  # episode -> index of its start position
        self._steps_read = 0
        self._seen_eval: set[str] = set()
        self._seen_agent: set[str] = set()

    @property
    def frames(self) -> Path:
        return self.run_dir / FRAMES_DIR

    def close(self) -> None:
        self.store.close()

    def refresh(self) -> int:
        """Read what was stored since the last call; returns how many positions the timeline has."""
        with self._lock:
            count = self.store.count_steps()
            episodes = {e.episode: e for e in self.store.episodes()}
            if count == self._steps_read and set(episodes) <= set(self._started):
                return len(self.positions)
            for number in range(self._steps_read, count):
                step = self.store.step(number)
                if step is None:  # cannot happen in a store written by ive (steps are numbered 0..n-1)
                    break
                if step.episode not in self._started and step.episode in episodes:
                    self._add_start(episodes[step.episode])
                self._add_step(step)
                self._steps_read = number + 1
            for episode in sorted(episodes.values(), key=lambda e: e.episode):
                if episode.episode not in self._started and episode.first_step >= self._steps_read:
                    self._add_start(episode)
            return len(self.positions)

    def after(self, known: int, limit: int = 2000) -> list[Position]:
        """The positions from index `known` on (at most `limit`), after a refresh."""
        self.refresh()
        with self._lock:
            return self.positions[known : known + limit]

    def position(self, index: int) -> Position | None:
        with self._lock:
            return self.positions[index] if 0 <= index < len(self.positions) else None

    def cycle_record(self, cycle: int) -> dict[str, Any]:
        """The record of cycle `cycle` as stored now (empty if it has none)."""
        with self._lock:
            for record in self.store.cycles():
                if record.cycle == cycle:
                    return record.record
        return {}

    def finished(self) -> bool:
        """Whether the run is over: metrics written for its whole budget, or a person's session ended."""
        metrics = read_metrics(self.run_dir)
        if metrics is None:
            return False
        ended = self.store.get_meta("ended")
        return metrics.get("interactions") == self.config.steps or isinstance(ended, dict)

    # --- building the timeline -----------------------------------------------------------------------

    def _add_start(self, episode: EpisodeRecord) -> None:
        new = episode.eval_graph not in self._seen_eval
        self._seen_eval.add(episode.eval_graph)
        if episode.agent_graph:
            self._seen_agent.add(episode.agent_graph)
        self._started[episode.episode] = len(self.positions)
        self.positions.append(
            Position(
                index=len(self.positions),
                kind="start",
                episode=episode.episode,
                step=episode.first_step,
                frame=f"episode{episode.episode:03d}_start",
                agent_graph=episode.agent_graph,
                eval_graph=episode.eval_graph,
                new=new,
                unique_eval=len(self._seen_eval),
                unique_agent=len(self._seen_agent),
                poses=dict(episode.poses),
            )
        )

    def _add_step(self, step: StepRecord) -> None:
        new = step.eval_graph not in self._seen_eval
        self._seen_eval.add(step.eval_graph)
        if step.agent_graph:
            self._seen_agent.add(step.agent_graph)
        self.positions.append(
            Position(
                index=len(self.positions),
                kind="step",
                episode=step.episode,
                step=step.step,
                frame=f"step{step.step:05d}",
                agent_graph=step.agent_graph,
                eval_graph=step.eval_graph,
                new=new,
                unique_eval=len(self._seen_eval),
                unique_agent=len(self._seen_agent),
                poses=dict(step.poses),
                skill=step.skill,
                succeeded=step.succeeded,
                failure=step.outcome.get("failure"),
                message=str(step.outcome.get("message", "")),
                cycle=step.cycle,
            )
        )
