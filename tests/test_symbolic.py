"""The offline symbolic reasoner: what its effect model learns, and what its explorer proposes."""

from __future__ import annotations

import pytest

from ive.agent.symbolic import Imagined, PerceptionDescriber, SkillEffectModel, SymbolicExplorer
from ive.agent.types import ExplorerContext, Feedback, Proposal, Verdict
from ive.perception import DETAILED_RELATIONS
from ive.scene import SceneGraph
from ive.scene.memory import Memory
from ive.sim import TabletopEnv
from ive.tools import DEFAULT_TOOLS, Skill

OBJECTS = ["a", "b", "c"]
STACK_A_ON_B = DEFAULT_TOOLS.skill("relation", "a", "Stacked On", "b")


def detailed(relations: str) -> SceneGraph:
    return SceneGraph.parse(f"Nodes: a, b, c\nRelations: {relations}", objects=OBJECTS, relations=DETAILED_RELATIONS)


def imagined(graph: SceneGraph) -> Imagined:
    centres = {"a": (0.4, -0.2), "b": (0.5, 0.0), "c": (0.5, 0.1)}
    return Imagined(graph, centres, {name: 0.03 for name in OBJECTS})


def test_an_outcome_seen_once_is_predicted_again_from_wherever_the_moved_object_stood() -> None:
    effects = SkillEffectModel()
    b_beside_c = "<b, To The Left Of (touching), c>"
    before = detailed(f"<a, Behind (apart), b>, {b_beside_c}")
    # the ring hides most of b: perception saw no b-c relation afterwards, which geometry cannot foresee
    after = detailed("<a, Stacked On, b>, <a, To The Left Of (close), c>")
    effects.observe(before, STACK_A_ON_B, after, succeeded=True)

    elsewhere = detailed(f"<a, In Front Of (close), c>, {b_beside_c}")
    assert effects.predict(imagined(elsewhere), STACK_A_ON_B).graph == after
    other_scene = detailed("<b, Behind (apart), c>")  # what b stands beside differs: nothing learnt applies
    assert effects.predict(imagined(other_scene), STACK_A_ON_B).graph != after


def test_success_is_learnt_per_surface_and_sharpened_per_object() -> None:
    effects = SkillEffectModel()
    graph = detailed("")
    untried = effects.success_rate(STACK_A_ON_B, graph)
    for _ in range(4):
        effects.observe(graph, STACK_A_ON_B, graph, succeeded=False)
    c_on_b = DEFAULT_TOOLS.skill("relation", "c", "Stacked On", "b")
    assert effects.success_rate(STACK_A_ON_B, graph) < effects.success_rate(c_on_b, graph) < untried
    on_c = DEFAULT_TOOLS.skill("relation", "a", "Stacked On", "c")
    assert effects.success_rate(on_c, graph) == pytest.approx(untried)


@pytest.fixture(scope="module")
def scene():
    with TabletopEnv(preset="vima5", seed=0) as env:
        observation = env.observe()
        current = PerceptionDescriber(env.objects, env.workspace, detailed=True).describe(observation)
        yield env, observation, current


def explorer_for(env: TabletopEnv, memory: Memory, effects: SkillEffectModel | None = None, **options):
    effects = effects or SkillEffectModel()
    return SymbolicExplorer(env.objects, effects, memory, workspace=env.workspace, **options)


def test_the_explorer_proposes_a_plan_its_tools_can_carry_out(scene) -> None:
    env, observation, current = scene
    memory = Memory(relations=DETAILED_RELATIONS)
    memory.add(current)
    first = explorer_for(env, memory).propose(ExplorerContext(current, observation)).skills[0]
    asked: list[Skill] = []

    def feasible(skill: Skill, _observation) -> str:
        asked.append(skill)
        return "nothing free" if skill == first else ""  # the tools cannot plan the most novel skill here

    proposal = explorer_for(env, memory, feasible=feasible).propose(ExplorerContext(current, observation))
    assert asked[0] == first and proposal.skills[0] != first and len(asked) == 2

    def nothing_feasible(skill: Skill, _observation) -> str:
        return "nothing free"

    stuck = explorer_for(env, memory, feasible=nothing_feasible, feasibility_checks=3)
    assert stuck.propose(ExplorerContext(current, observation)).skills[0] == first  # the verifier will say why


def test_a_rejected_plan_is_not_proposed_again_in_the_same_step(scene) -> None:
    env, observation, current = scene
    memory = Memory(relations=DETAILED_RELATIONS)
    memory.add(current)
    explorer = explorer_for(env, memory)
    feedback: list[Feedback] = []
    firsts = []
    for _ in range(4):
        proposal = explorer.propose(ExplorerContext(current, observation, feedback=tuple(feedback)))
        firsts.append(str(proposal.skills[0]))
        feedback.append(Feedback(proposal, Verdict(False, "no")))
    assert len(set(firsts)) == 4


def test_the_explorer_prefers_what_is_new_at_more_resolutions(scene) -> None:
    """With memory holding the scene as is, a new stack (new at every resolution) beats moving an object on
    the table (new in its directions and distances only)."""
    env, observation, current = scene
    memory = Memory(relations=DETAILED_RELATIONS)
    memory.add(current)
    proposal: Proposal = explorer_for(env, memory).propose(ExplorerContext(current, observation))
    assert proposal.skills[0].args[:1] == ("Stacked On",)
    assert proposal.desired is not None and any(e.relation == "Stacked On" for e in proposal.desired.edges)
