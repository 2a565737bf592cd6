"""Success rates of the Action Tools in the simulator: 50 seeded random skills per skill type.

For each type, each trial resets `TabletopEnv` to a new seed, draws a random skill of that type
(random object, random target or cell), executes it with `ActionTools` and records (a) the tool's own
verdict (`SkillOutcome.succeeded`, from re-observation) and (b) whether ground truth agrees: the
oracle's fine level for relations (`Stacked On` is the same at both levels), the object's true
centre in the cell for grid moves, no ground-truth contact but the table and nothing else moved
for arrange. Columns: ``run`` = share of skills for which a place point was found and the robot
acted (the rest failed at planning: no room beside a target near the edge, a taken cell);
``tool ok`` / ``oracle ok`` = share succeeded by each judge; ``agree`` = share where they agree;
``ok|run`` = the oracle's success among skills that were run; failure reasons by the tool. The last
row runs as many random skills of random types one after another on a single scene.
Run: ``python benchmarks/bench_tools.py [--trials 50] [--preset vima5]`` (about a minute on 2 cores).
"""

from __future__ import annotations

import argparse
import time
from collections import Counter

import numpy as np

from ive.sim.env import TabletopEnv
from ive.sim.oracle import TABLE
from ive.tools import RELATIONS, ActionTools, Skill, SkillOutcome
from ive.world import Workspace

SKILL_TYPES = (*RELATIONS, "grid", "arrange")
FINE = "direction8"
INVERSE = {
    "In Front Of": "Behind",
    "Behind": "In Front Of",
    "To The Left Of": "To The Right Of",
    "To The Right Of": "To The Left Of",
    "Stacked On": None,
}


def random_skill(kind: str, objects: tuple[str, ...], rng: np.random.Generator) -> Skill:
    obj, target = (str(v) for v in rng.choice(objects, size=2, replace=False))
    if kind == "grid":
        return Skill("grid", obj, (str(rng.choice(Workspace.cells())),))
    if kind == "arrange":
        return Skill("arrange", obj)
    return Skill("relation", obj, (kind, target))


def ground_truth_agrees(env: TabletopEnv, skill: Skill, outcome: SkillOutcome) -> bool:
    poses = env.object_poses()
    if skill.tool == "grid":
        x, y, _ = poses[skill.obj].position
        return env.workspace.cell_at(x, y) == skill.args[0]
    if skill.tool == "arrange":
        touching = {c.b if c.a == skill.obj else c.a for c in env.contacts() if skill.obj in (c.a, c.b)}
        return touching <= {TABLE} and (outcome.result is None or not outcome.disturbed)
    relation = skill.args[0]
    edge = env.evaluation_graph(FINE).relation_between(skill.obj, skill.target or "")
    wanted = {(skill.obj, relation, skill.target), (skill.target, INVERSE[relation], skill.obj)}
    return edge is not None and tuple(edge) in wanted


def run(kind: str, trials: int, preset: str) -> list[tuple[SkillOutcome, bool, float]]:
    rows = []
    env = TabletopEnv(preset=preset, seed=0)
    for trial in range(trials):
        seed = 1000 * (SKILL_TYPES.index(kind) + 1) + trial
        env.reset(seed=seed)
        skill = random_skill(kind, env.objects, np.random.default_rng(seed))
        tools = ActionTools(env, seed=seed)
        start = time.perf_counter()
        outcome = tools.execute(skill)
        rows.append((outcome, ground_truth_agrees(env, skill, outcome), time.perf_counter() - start))
    env.close()
    return rows


def run_sequence(trials: int, preset: str, seed: int = 99) -> list[tuple[SkillOutcome, bool, float]]:
    """`trials` consecutive random skills of random types on one scene: stacks, crowding and leftovers
    of earlier skills, as an exploration run meets them."""
    rows = []
    env = TabletopEnv(preset=preset, seed=seed)
    rng = np.random.default_rng(seed)
    tools = ActionTools(env, seed=seed)
    for _ in range(trials):
        skill = random_skill(str(rng.choice(SKILL_TYPES)), env.objects, rng)
        start = time.perf_counter()
        outcome = tools.execute(skill)
        rows.append((outcome, ground_truth_agrees(env, skill, outcome), time.perf_counter() - start))
    env.close()
    return rows


def row(name: str, rows: list[tuple[SkillOutcome, bool, float]]) -> str:
    ran = [o.result is not None for o, _, _ in rows]
    ok = np.mean([o.succeeded for o, _, _ in rows])
    truth = np.mean([t for _, t, _ in rows])
    agree = np.mean([o.succeeded == t for o, t, _ in rows])
    ok_run = np.mean([t for (_, t, _), r in zip(rows, ran, strict=True) if r]) if any(ran) else float("nan")
    seconds = np.mean([s for _, _, s in rows])
    reasons = Counter(str(o.failure) for o, _, _ in rows if not o.succeeded)
    text = ", ".join(f"{r}: {n}" for r, n in reasons.most_common()) or "-"
    rates = f"{np.mean(ran):>5.0%} {ok:>8.0%} {truth:>10.0%} {agree:>6.0%} {ok_run:>7.0%}"
    return f"{name:<16} {rates} {seconds:>8.2f}  {text}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=50)
    parser.add_argument("--preset", default="vima5")
    args = parser.parse_args()
    started = time.perf_counter()
    print(f"{args.trials} seeded random skills per type on {args.preset}")
    header = f"{'skill type':<16} {'run':>5} {'tool ok':>8} {'oracle ok':>10} {'agree':>6} {'ok|run':>7} {'s/skill':>8}"
    print(f"{header}  failure reasons (tool)")
    for kind in SKILL_TYPES:
        print(row(kind, run(kind, args.trials, args.preset)))
    print(row("mixed sequence", run_sequence(args.trials, args.preset)))
    print(f"total {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
