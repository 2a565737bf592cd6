"""A real local model in the loop: Gemma 3 270M (text only) through llama.cpp with the GBNF grammars, against
the random tool selector, on vima5.

Run: ``python benchmarks/bench_local_model.py [--steps 100] [--seed 0] [--out DIR] [--runs gemma,hybrid,random]``.
Each run is an ordinary run directory under ``--out`` (default ``bench-local-model/``): a finished one is read
as it is, an unfinished one resumed (``ive explore --resume``), so an interrupted benchmark goes on where it
stopped. The runs (`RUNS`):

- ``gemma``: ``ive explore --model llamacpp:gemma3-270m --scene-as-text``: the whole loop on the model, the
  describer reading the views' measured geometry as text, explorer and verifier the scene as text.
- ``hybrid``: the perception describer, the model exploring and verifying (two model calls a cycle instead of
  one per interaction more).
- ``random``: ``ive explore --agent random``, the random tool selector.

Printed per run: unique evaluation scene graphs under every oracle (``ive runs evaluate DIR``; and, for runs
shorter than ``--steps``, random's at the same count from its growth curve), model calls, calls whose reply
could not be used (parse failures) and re-asks, model errors, fallback cycles (no usable plan), seconds and
tokens per interaction, and completion tokens per second. The figures depend on the machine's load (llama.cpp
decodes on the CPU): the benchmark prints the load average at the start and at the end.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

from ive.methods.evaluate import evaluate
from ive.runs.recorder import STORE_FILE
from ive.runs.store import RunStore
from ive.runs.summary import read_metrics

MODEL = "llamacpp:gemma3-270m"
RUNS = {
    "gemma": ["--model", MODEL, "--scene-as-text"],
    "hybrid": ["--describer", "perception", "--explorer", MODEL, "--verifier", MODEL, "--scene-as-text"],
    "random": ["--agent", "random"],
}


def run(name: str, out: Path, steps: int, seed: int, stop_after_s: float | None) -> Path:
    """The run `name` in ``out/name``: started, resumed, or left as it is when finished; None time limit waits."""
    target = out / name
    metrics = read_metrics(target) if (target / "metrics.json").is_file() else None
    if metrics is not None and metrics.get("interactions", 0) >= steps:
        return target
    if (target / STORE_FILE).is_file():
        command = ["ive", "explore", "--resume", str(target)]
    else:
        command = ["ive", "explore", *RUNS[name], "--steps", str(steps), "--seed", str(seed), "--no-frames"]
        command += ["--out", str(target)]
    print(f"$ {' '.join(command)}", flush=True)
    try:
        subprocess.run(command, check=False, timeout=stop_after_s)
    except subprocess.TimeoutExpired:
        print(f"{name}: stopped after {stop_after_s:.0f} s; rerun to resume it", flush=True)
    return target


def model_figures(target: Path) -> dict[str, float]:
    """What the run's model calls cost and how usable they were, from its store."""
    with RunStore.open(target / STORE_FILE) as store:
        steps = list(store.steps())
        calls = list(store.model_calls())
        cycles = list(store.cycles())
    n = max(1, len(steps))
    answered = [c for c in calls if not c.error.startswith("model error")]
    completion = sum(c.completion_tokens for c in calls)
    latency = sum(c.latency_s for c in calls)
    return {
        "interactions": len(steps),
        "cycles": len(cycles),
        "calls": len(calls),
        "calls by module": ", ".join(
            f"{m} {sum(1 for c in calls if c.module == m)}" for m in ("describer", "explorer", "verifier")
        ),
        "parse failures": sum(1 for c in answered if c.error),
        "re-asks": sum(1 for c in calls if c.attempt > 1),
        "model errors": len(calls) - len(answered),
        "fallback cycles": sum(1 for c in cycles if str(c.record.get("source", "")).startswith(("failed", "fallback"))),
        "prompt tokens / interaction": sum(c.prompt_tokens for c in calls) / n,
        "completion tokens / interaction": completion / n,
        "model s / interaction": latency / n,
        "completion tokens / s": completion / latency if latency else 0.0,
        "s / call": latency / len(calls) if calls else 0.0,
    }


def growth_at(curve: list[int], steps: int) -> int | None:
    return curve[steps - 1] if 0 < steps <= len(curve) else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("bench-local-model"))
    parser.add_argument("--runs", default=",".join(RUNS), help=f"which of {', '.join(RUNS)}")
    parser.add_argument("--stop-after", type=float, help="seconds a model run may take in this call (then resumable)")
    args = parser.parse_args()
    names = [name for name in args.runs.split(",") if name]
    unknown = [name for name in names if name not in RUNS]
    if unknown:
        parser.error(f"unknown runs {unknown}; choose from {list(RUNS)}")
    print(f"load average at start: {os.getloadavg()}; {os.cpu_count()} cores; python {sys.version.split()[0]}")
    started = time.perf_counter()
    targets = {name: run(name, args.out, args.steps, args.seed, args.stop_after) for name in names}
    if "random" not in targets:
        targets["random"] = run("random", args.out, args.steps, args.seed, None)
    results = {}
    for name, target in targets.items():
        if not (target / STORE_FILE).is_file():
            continue
        oracles = evaluate(target, empowerment_states=0)["oracles"]
        metrics = read_metrics(target) or {}
        results[name] = (oracles, model_figures(target), metrics)
    random_oracles = results["random"][0]
    names_evaluated = list(random_oracles)  # every oracle that applies to vima5
    print(f"\nvima5, seed {args.seed}, {args.steps} interactions asked; unique evaluation scene graphs per oracle:")
    print(f"{'run':<8} {'done':>5} " + " ".join(f"{o:>10}" for o in names_evaluated) + "   (random at the same count)")
    for name, (oracles, figures, _) in results.items():
        done = figures["interactions"]
        cells = []
        for oracle in names_evaluated:
            mine = oracles[oracle]["unique_scene_graphs"]
            theirs = growth_at(random_oracles[oracle]["growth_curve"], done)
            cells.append(f"{mine:>5} ({theirs if theirs is not None else '-':>3})")
        print(f"{name:<8} {done:>5} " + " ".join(f"{c:>10}" for c in cells))
    for name, (_, figures, metrics) in results.items():
        if name == "random":
            continue
        print(
            f"\n{name}: wall {metrics.get('wall_s', 0.0):.0f} s, {metrics.get('seconds_per_interaction', 0.0):.1f} s "
            "per interaction (run's own accounting)"
        )
        for key, value in figures.items():
            shown = f"{value:.1f}" if isinstance(value, float) else str(value)
            print(f"  {key:<34} {shown}")
    print(f"\nload average at end: {os.getloadavg()}; this call took {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
