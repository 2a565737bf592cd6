"""What the agent's three core modules take and return, and the protocols they implement.

The IVE loop is written against these types only: a VLM-backed module, the symbolic reasoner and a
random baseline are interchangeable behind them. Nothing here knows about prompts, model backends,
simulators or how a module reaches its answer.

The whole API a module implementer must know:

- `Describer.describe(observation) -> SceneGraph`: the Scene Describer (paper, Sec. Scene Describer).
- `Explorer.propose(ExplorerContext) -> Proposal`: imagine a novel scene graph and at most N skills
  that reach it (paper, Sec. Explorer); `Explorer.reseed(seed)`: draw what it draws at random from
  `seed` from now on (what makes a resumed run repeat the uninterrupted one).
- `Verifier.verify(VerifierContext) -> Verdict`: judge a proposal from the recent transition history
  (paper, Sec. Verifier).
- A module that cannot produce an answer raises `ModuleFailed` (never anything else for bad model
  output or an unreachable model), so the loop records a failed step instead of crashing.
- A module that calls a model exposes `last_calls` (`RecordsCalls`): one `ModelCall` per request
  made by its latest invocation, for accounting.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from ive.models.base import ChatRequest, Completion
from ive.scene.graph import SceneGraph
from ive.scene.memory import Retrieved, TransitionRecord
from ive.tools.skills import Skill
from ive.world import Observation

# --- what the modules return -----------------------------------------------------------------


@dataclass(frozen=True)
class Proposal:
    """The Explorer's plan: an imagined scene graph and the skills meant to reach it.

    Attributes:
        desired: the imagined next scene graph G^_{t+1}, on the current graph's object set; None
            when the reply gave none that could be read (the skills may still be usable).
        skills: the skill sequence mu_t^{1:N}, in execution order, at most the explorer's N.
        reasoning: the scratch-pad text (why the scene is novel, why the skills make sense).
        problems: what the parser could not use (unknown objects, malformed skills, truncation),
            one human-readable line each; empty when the reply was clean.
    """

    desired: SceneGraph | None
    skills: tuple[Skill, ...]
    reasoning: str = ""
    problems: tuple[str, ...] = ()


@dataclass(frozen=True)
class Verdict:
    """The Verifier's feedback signal f_t.

    Attributes:
        approved: the binary decision, True for the paper's "Yes" (execute the plan).
        reason: why the plan was rejected (or what is risky about it); empty when approved cleanly.
        suggestion: a targeted fix for a risky plan ("move obj_b before continuing"), else empty.
        declutter: the verifier recommends a temporary shift to decluttering mode.
    """

    approved: bool
    reason: str = ""
    suggestion: str = ""
    declutter: bool = False


# --- what the modules are given ---------------------------------------------------------------


@dataclass(frozen=True)
class Transition:
    """One executed step (G_t, mu_t^{1:N}, G_{t+1}) and what happened when the skills ran.

    `outcome` is a short text the verifier can read ("ok", "move(a, B3) failed: nothing picked").
    """

    before: SceneGraph
    skills: tuple[Skill, ...]
    after: SceneGraph
    outcome: str = ""


@dataclass(frozen=True)
class Feedback:
    """A plan the Verifier rejected during the current step, with its verdict (for replanning)."""

    proposal: Proposal
    verdict: Verdict


@dataclass(frozen=True, eq=False)
class ExplorerContext:
    """Everything the Explorer sees at step t.

    Attributes:
        current: the current scene graph G_t from the describer.
        observation: the current camera views.
        retrieved: past scene graphs from memory with dist(G_t, G_j) < tau, most similar first, as
            (graph, distance) pairs or as `Memory.retrieve` returns them (`ive.scene.memory.Retrieved`).
        action_history: the skill sequences executed at previous steps, oldest first.
        feedback: plans rejected by the verifier earlier in this step, oldest first; empty on
            the first proposal of a step.
        grid_image: (H, W, 3) uint8 view with the region grid drawn over it, for tool sets that
            place objects in grid cells; None when there is none.
    """

    current: SceneGraph
    observation: Observation
    retrieved: Sequence[tuple[SceneGraph, float] | Retrieved] = ()
    action_history: Sequence[tuple[Skill, ...]] = ()
    feedback: Sequence[Feedback] = ()
    grid_image: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class VerifierContext:
    """Everything the Verifier sees when judging one proposal.

    Attributes:
        current: the current scene graph G_t.
        observation: the current camera views.
        proposal: the Explorer's plan under review.
        transitions: the last h executed transitions, oldest first: the agent's `Transition`, or the
            memory's (`ive.scene.memory.TransitionRecord`, skills as canonical text), as `Memory.transitions`
            returns them.
    """

    current: SceneGraph
    observation: Observation
    proposal: Proposal
    transitions: Sequence[Transition | TransitionRecord] = ()


# --- accounting and failure -----------------------------------------------------------------------


@dataclass(frozen=True)
class ModelCall:
    """One request a module sent to a model, and what came of it.

    Attributes:
        module: ``"describer"``, ``"explorer"`` or ``"verifier"``.
        attempt: 1 for the first ask, 2.. for re-asks after an unusable reply.
        request: exactly what was sent.
        completion: the model's reply with its tokens, latency and cost; None if the call raised.
        error: why the reply could not be used (the parse error, or the backend's `ModelError`);
            empty when it was used.
        problems: what the parser dropped from a used reply (see `Proposal.problems`).
    """

    module: str
    attempt: int
    request: ChatRequest
    completion: Completion | None
    error: str = ""
    problems: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return not self.error


class ModuleFailed(RuntimeError):
    """A module could not produce an answer: every attempt's reply was unusable, or the model failed.

    The loop records the step as failed; `calls` holds every attempt for accounting and debugging.
    """

    def __init__(self, module: str, message: str, calls: Sequence[ModelCall] = ()) -> None:
        super().__init__(f"{module}: {message}")
        self.module = module
        self.calls: tuple[ModelCall, ...] = tuple(calls)


@runtime_checkable
class RecordsCalls(Protocol):
    """A module that calls a model: `last_calls` are the calls made by its latest invocation."""

    @property
    def last_calls(self) -> tuple[ModelCall, ...]: ...


# --- the module protocols -------------------------------------------------------------------------


@runtime_checkable
class Describer(Protocol):
    """The Scene Describer: abstracts an observation into a scene graph G_t = (V, E).

    ``describe(observation)`` returns the scene graph of what the cameras show, over (a subset of)
    ``observation.objects``; call it once per observation. Raises `ModuleFailed` when it cannot.
    """

    def describe(self, observation: Observation) -> SceneGraph: ...


@runtime_checkable
class Explorer(Protocol):
    """The Explorer: imagines a novel next scene graph and the skills that should reach it.

    - ``propose(context)`` returns a `Proposal` whose desired graph keeps ``context.current``'s objects
      and whose skills are at most the explorer's N; call it once per plan, again with
      ``context.feedback`` extended after each rejection. Raises `ModuleFailed` when it cannot.
    - ``reseed(seed)``: draw every random choice from `seed` (an int or a sequence of ints) from now on,
      and forget anything cached from earlier draws. The loop calls it before each plan with (run seed,
      step), so a plan depends on the run's seed, its step and what the explorer learned, never on how
      many draws came before: what makes a resumed run plan as the uninterrupted one did. An explorer
      that draws nothing at random does nothing.
    """

    def propose(self, context: ExplorerContext) -> Proposal: ...

    def reseed(self, seed: Sequence[int] | int) -> None: ...


def check_is_explorer(explorer: object) -> None:
    """TypeError naming what `explorer` lacks of the `Explorer` protocol (the loop's and `ive.testing`'s check)."""
    missing = [name for name in ("propose", "reseed") if not callable(getattr(explorer, name, None))]
    if missing:
        raise TypeError(f"{type(explorer).__name__} is no ive.agent.types.Explorer: it has no {' or '.join(missing)}")


@runtime_checkable
class LearnsFromSkills(Protocol):
    """A module that learns what skills do from each one executed (the symbolic reasoner's effect model).

    ``observe(before, skill, after, succeeded)`` is called once per interaction, in order.
    """

    def observe(self, before: SceneGraph, skill: Skill, after: SceneGraph, succeeded: bool) -> None: ...


@runtime_checkable
class Verifier(Protocol):
    """The Verifier: judges whether a proposal is feasible and leads to its desired graph.

    ``verify(context)`` returns a `Verdict`; call it once per proposal, before executing any skill.
    Raises `ModuleFailed` when it cannot.
    """

    def verify(self, context: VerifierContext) -> Verdict: ...


__all__ = [
    "Describer",
    "Explorer",
    "ExplorerContext",
    "Feedback",
    "LearnsFromSkills",
    "ModelCall",
    "ModuleFailed",
    "Proposal",
    "RecordsCalls",
    "Transition",
    "Verdict",
    "Verifier",
    "VerifierContext",
]
