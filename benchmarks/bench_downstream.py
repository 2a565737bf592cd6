"""The paper's downstream protocol (Tables 1 and 2) on this machine: explorer runs, then a world model and a
goal-conditioned Diffusion Policy per run, with equal data budgets, and the table per method (mean +- sd).

1. Runs: `ive compare` of --methods x --seeds for --steps interactions (no frames: the downstream code
   renders them from the logged poses), into OUT/runs (finished runs are reused, so rerunning resumes),
   or the runs of an existing comparison (--comparison DIR).
2. Downstream: `ive.downstream.compare_downstream` into OUT/downstream/{wm,bc} (resumable): the shared
   frozen encoder is pre-trained once; every run trains its own predictor, decoder and policies.
3. Prints the per-method table (WM SSIM, copy baseline, decoder ceiling, changed-pixel SSIM, skill; BC
   success k/N, achieved tasks, entropy), every run's row, training steps, and wall and CPU seconds.

    python benchmarks/bench_downstream.py --out bench-downstream                    # 3 seeds x 400, defaults
    python benchmarks/bench_downstream.py --steps 80 --seeds 1 --tiny --out /tmp/ds  # a quick look
    python benchmarks/bench_downstream.py --comparison cmp/ --tasks wm --out /tmp/ds

Needs the extras `learn` (torch, diffusers, pytorch-msssim, pyarrow) and `rl` (the SAC baselines).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from ive.downstream import BCConfig, StageProgress, WMConfig
from ive.downstream.comparison import compare_downstream
from ive.downstream.report import bc_row, bc_table, markdown, wm_row, wm_table


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--methods", default="ive,random,sac-rnd")
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--workers", type=int, default=1, help="explorer runs in parallel")
    parser.add_argument("--comparison", type=Path, help="use this comparison's runs instead of making them")
    parser.add_argument("--tasks", default="wm,bc")
    parser.add_argument("--tiny", action="store_true", help="the CI sizes of both models")
    parser.add_argument("--budget", type=int, help="executed transitions per explorer (default: the fewest)")
    parser.add_argument("--wm-predictor-steps", type=int)
    parser.add_argument("--wm-decoder-steps", type=int)
    parser.add_argument("--wm-encoder-steps", type=int)
    parser.add_argument("--bc-steps", type=int)
    parser.add_argument("--json", type=Path, help="also write every row here")
    return parser.parse_args()


def configs(args: argparse.Namespace) -> tuple[WMConfig, BCConfig]:
    wm = WMConfig.tiny() if args.tiny else WMConfig()
    bc = BCConfig.tiny() if args.tiny else BCConfig()
    wm_changes = {"budget": args.budget, "predictor_steps": args.wm_predictor_steps}
    wm_changes["decoder_steps"] = args.wm_decoder_steps
    wm = replace(wm, **{k: v for k, v in wm_changes.items() if v is not None})
    if args.wm_encoder_steps:
        wm = replace(wm, encoder=replace(wm.encoder, steps=args.wm_encoder_steps))
    bc_changes = {"budget": args.budget, "train_steps": args.bc_steps}
    bc = replace(bc, **{k: v for k, v in bc_changes.items() if v is not None})
    return wm, bc


class Reporter:
    """Prints each stage's start, every tenth of it, and its end, with the time since the benchmark began."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.last: dict[str, int] = {}

    def __call__(self, p: StageProgress) -> None:
        tenth = max(1, p.total // 10)
        mark = p.done // tenth
        if self.last.get(p.stage) == mark and p.done != p.total:
            return
        if p.done == p.total and self.last.get(p.stage) == -1:
            return
        self.last[p.stage] = -1 if p.done == p.total else mark
        loss = f" loss {p.loss:.4f}" if p.loss is not None else ""
        elapsed = time.perf_counter() - self.start
        print(f"[{elapsed:7.0f} s] {p.stage}: {p.done}/{p.total} {p.unit}{loss}", file=sys.stderr, flush=True)


def make_runs(args: argparse.Namespace) -> Path:
    if args.comparison:
        return args.comparison
    from ive.compare import compare

    methods = args.methods.split(",")
    out = args.out / "runs"
    clock = time.perf_counter()
    result = compare(methods, args.seeds, args.steps, out=out, workers=args.workers, save_frames=False)
    print(f"explorer runs: {time.perf_counter() - clock:.0f} s wall", file=sys.stderr)
    for job in result.jobs:
        print(f"  {job.method} seed {job.seed}: {job.status}, {job.seconds:.0f} s", file=sys.stderr)
    if result.failed:
        raise SystemExit(f"{len(result.failed)} explorer runs failed; see {out / 'comparison.json'}")
    return out


def main() -> None:
    args = parse_args()
    wm, bc = configs(args)
    comparison = make_runs(args)
    tasks = [t for t in args.tasks.split(",") if t]
    clock = time.perf_counter()
    result = compare_downstream(comparison, args.out / "downstream", tasks, wm, bc, Reporter())
    total = time.perf_counter() - clock

    print(f"\n## Downstream, per method (mean ± sd over seeds)\n\n{result.table.read_text()}")
    if result.wm_rows:
        shared = json.loads((result.out / "wm" / "wm_results.json").read_text())["shared"]
        print(wm_table(result.wm_rows, shared, result.out / "wm" / "wm_table.md").read_text())
        print(_wm_times(result.wm_rows, shared))
    if result.bc_rows:
        shared = json.loads((result.out / "bc" / "bc_results.json").read_text())["shared"]
        print(bc_table(result.bc_rows, shared, result.out / "bc" / "bc_table.md").read_text())
        print(_bc_times(result.bc_rows))
    print(f"downstream total: {total:.0f} s wall; figures and tables under {result.out}")
    if args.json:
        rows = {"wm": [wm_row(r) for r in result.wm_rows], "bc": [bc_row(r) for r in result.bc_rows]}
        args.json.write_text(json.dumps({"wm": list(result.wm_rows), "bc": list(result.bc_rows), "cells": rows}))


def _wm_times(rows, shared) -> str:
    encoder = shared.get("encoder", {})
    lines = [
        f"shared: encoder pre-training {encoder.get('seconds', 0):.0f} s on {encoder.get('frames', '?')} neutral "
        f"frames; neutral sets and encoder {shared.get('shared_seconds', 0):.0f} s wall\n"
    ]
    body = [
        [
            r["label"], str(r["predictor_steps"]), _seconds(r, "predictor"), str(r["decoder_steps"]),
            _seconds(r, "decoder"), f"{r['prepare_seconds'] + r['eval_seconds']:.0f}", f"{r['wall_seconds']:.0f}",
        ]
        for r in rows
    ]  # fmt: skip
    header = ["explorer", "predictor steps", "s wall (cpu)", "decoder steps", "s wall (cpu)", "data+test s", "total s"]
    return "\n".join(lines) + markdown(header, body)


def _seconds(row, stage: str) -> str:
    return f"{row[stage + '_seconds']:.0f} ({row.get(stage + '_cpu_seconds', 0):.0f})"


def _seconds(row, stage: str) -> str:
    return f"{row[stage + '_seconds']:.0f} ({row.get(stage + '_cpu_seconds', 0):.0f})"


def _bc_times(rows) -> str:
    body = []
    for r in rows:
        cells = [r["label"]]
        for variant in ("goal", "free"):
            v = r.get(variant) or {}
            cells += [
                str(v.get("train_steps", "-")),
                f"{v.get('train_seconds', 0):.0f} ({v.get('train_cpu_seconds', 0):.0f})",
                f"{v.get('eval_seconds', 0):.0f}",
            ]
        cells.append(f"{r['wall_seconds']:.0f}")
        body.append(cells)
    header = [
        "explorer", "goal steps", "s wall (cpu)", "goal test s", "free steps", "s wall (cpu)", "free test s", "total s"
    ]  # fmt: skip
    return markdown(header, body)


if __name__ == "__main__":
    main()
