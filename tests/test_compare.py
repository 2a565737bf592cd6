"""`ive compare`: every (method, seed) its own run, resumable, failures contained, the paper's table and figures."""

from __future__ import annotations

import csv
import html
import importlib.util
import json
import os
import signal
import statistics
import subprocess
import sys
import textwrap
import time
import xml.etree.ElementTree as ElementTree
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import ive.compare.jobs as compare_jobs
from ive.compare import (
    COSTS,
    FAILED,
    METRICS,
    RAN,
    RESUMED,
    RUNNING,
    SKIPPED,
    CompareError,
    Job,
    JobUpdate,
    Stat,
    compare,
    cost_cell,
    method_agent,
    method_dirname,
    metric_cell,
    parse_methods,
    parse_seeds,
    plan_jobs,
    ratio_cell,
    receive_archive,
    run_job,
)
from ive.methods import config_for, explore, method_name
from ive.report import comparison_page
from ive.rl.settings import RLSettings
from ive.runs.store import RunStore

METHODS = ["ive", "random"]
STEPS = 4
TAB_BLUE, TAB_ORANGE = (31, 119, 180), (255, 127, 14)


def metrics_of(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


def statuses(updates: list[JobUpdate]) -> dict[tuple[str, int], str]:
    """The last status each job reported."""
    return {(u.method, u.seed): u.status for u in updates}


def colour_pixels(path: Path, colour: tuple[int, int, int], tolerance: int = 40) -> int:
    pixels = np.asarray(Image.open(path).convert("RGB"), dtype=float)
    return int((((pixels - np.array(colour)) ** 2).sum(axis=-1) < tolerance**2).sum())


@pytest.fixture(scope="module")
def comparison(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare") / "cmp"
    updates: list[JobUpdate] = []
    start = time.perf_counter()
    result = compare(METHODS, 2, STEPS, "vima5", out, workers=2, on_progress=updates.append, empowerment_states=2)
    return out, result, updates, time.perf_counter() - start


@pytest.mark.slow
def test_every_method_and_seed_runs_into_its_own_directory(comparison):
    out, result, updates, _ = comparison
    assert [(j.method, j.seed, j.status) for j in result.jobs] == [
        ("ive", 0, RAN), ("ive", 1, RAN), ("random", 0, RAN), ("random", 1, RAN)
    ]  # fmt: skip
    for method in METHODS:
        for seed in (0, 1):
            run_dir = out / method / f"seed{seed}"
            metrics = metrics_of(run_dir)
            assert metrics["interactions"] == STEPS and metrics["method"] == method and metrics["seed"] == seed
            assert not (run_dir / "frames").exists()  # save_frames is off by default in a comparison
    record = json.loads((out / "comparison.json").read_text())
    assert record["methods"] == METHODS and record["seeds"] == [0, 1] and record["steps"] == STEPS
    assert {(j["method"], j["seed"], j["status"], j["dir"]) for j in record["jobs"]} == {
        (m, s, RAN, f"{m}/seed{s}") for m in METHODS for s in (0, 1)
    }
    running = [u for u in updates if u.status == RUNNING]
    assert {(u.method, u.seed) for u in running} == {(m, s) for m in METHODS for s in (0, 1)}
    assert max(u.step for u in running) == STEPS  # per-interaction progress crosses the process boundary


@pytest.mark.slow
def test_the_table_gives_mean_and_sd_over_seeds_and_ratios_to_the_random_selector(comparison):
    out, result, _, _ = comparison
    rows = {row["method"]: row for row in csv.DictReader((out / "table.csv").open())}
    assert set(rows) == set(METHODS)
    for key in ("unique_scene_graphs", "state_entropy", "information_gain", "empowerment"):
        for method in METHODS:
            values = [metrics_of(out / method / f"seed{s}")[key] for s in (0, 1)]
            assert float(rows[method][f"{key}_mean"]) == pytest.approx(statistics.mean(values))
            assert float(rows[method][f"{key}_sd"]) == pytest.approx(statistics.stdev(values))
        random_mean = float(rows["random"][f"{key}_mean"])
        if random_mean:
            expected = float(rows["ive"][f"{key}_mean"]) / random_mean
            assert float(rows["ive"][f"{key}_vs_random"]) == pytest.approx(expected)
    for key in ("model_calls", "prompt_tokens", "completion_tokens", "seconds_per_interaction"):
        assert f"{key}_mean" in rows["ive"]
    assert float(rows["ive"]["model_calls_mean"]) == 0  # the offline symbolic reasoner calls no model
    markdown = (out / "table.md").read_text()
    header = "| method | n | unique scene graphs | entropy | information gain | empowerment (count-based) |"
    for text in (header + " empowerment (sampled) |",
                 "unique scene graphs ÷ random", "## Cost per run", "s / interaction", " ± "):  # fmt: skip
        assert text in markdown
    assert result.table_md == out / "table.md" and not result.failed


@pytest.mark.slow
def test_every_run_is_evaluated_under_every_oracle_and_the_table_says_so(comparison):
    out, result, _, _ = comparison
    from ive.sim import TabletopEnv
    from ive.sim.oracle import ORACLES, oracles_for

    rows = {row["method"]: row for row in csv.DictReader((out / "table.csv").open())}
    markdown = (out / "table.md").read_text()
    assert "## Under every evaluation oracle" in markdown and "headroom taken" in markdown
    with TabletopEnv(preset="vima5") as env:
        applying = oracles_for(env.objects)
    assert set(applying) == set(ORACLES) - {"tangram", "tangram-contact"}  # the tangram's apply to tangram scenes
    assert "### tangram" not in markdown
    for oracle in applying:
        assert f"### {oracle}" in markdown
        assert (out / f"growth-{oracle}.png").is_file() and (out / f"growth-{oracle}.svg").is_file()
        for method in METHODS:
            values = [metrics_of(out / method / f"seed{s}")["oracles"][oracle]["unique_scene_graphs"] for s in (0, 1)]
            assert float(rows[method][f"{oracle}_unique_scene_graphs_mean"]) == pytest.approx(statistics.mean(values))
    sampled = metrics_of(out / "ive" / "seed0")["empowerment_sampled"]
    assert sampled["states"] == 2 and set(sampled["by_oracle"]) == set(applying)


@pytest.mark.slow
def test_the_table_cells_are_the_same_in_markdown_and_html(comparison):
    out, result, _, _ = comparison
    summary = {s.method: s for s in result.summaries}["ive"]
    stat = Stat(2.0, 0.5, 2)
    summary = replace(summary, metrics={**summary.metrics, "unique_scene_graphs": stat, "state_entropy": stat})
    summary = replace(summary, ratios={"random": {"state_entropy": 0.5}}, costs={**summary.costs, "cost_usd": stat})
    assert metric_cell(summary, "unique_scene_graphs") == "2.0 ± 0.5"
    assert metric_cell(summary, "state_entropy") == "2.000 ± 0.500"
    assert ratio_cell(summary, "random", "state_entropy") == "0.50×"
    assert ratio_cell(summary, "random", "empowerment") == ratio_cell(summary, "sac-rnd", "state_entropy") == "–"
    assert cost_cell(summary, "cost_usd") == "2.0000"
    page = comparison_page(out)
    markdown = (out / "table.md").read_text()
    for s in result.summaries:
        cells = [metric_cell(s, k) for k in METRICS] + [ratio_cell(s, "random", k) for k in METRICS]
        cells += [cost_cell(s, k) for k in COSTS]
        for cell in cells:
            assert f" {cell} |" in markdown and f">{html.escape(cell)}</td>" in page


@pytest.mark.slow
def test_figures_are_written_as_png_and_svg_with_one_colour_per_method(comparison):
    out, result, _, _ = comparison
    for stem in ("growth", "entropy", "bars"):
        png, svg = out / f"{stem}.png", out / f"{stem}.svg"
        assert png in result.figures and svg in result.figures
        assert Image.open(png).size[0] > 400
        assert ElementTree.parse(svg).getroot().tag.endswith("svg")
    for stem in ("growth", "bars"):  # IVE is drawn in the first colour, the random selector in the second
        assert colour_pixels(out / f"{stem}.png", TAB_BLUE) > 300
        assert colour_pixels(out / f"{stem}.png", TAB_ORANGE) > 300


DRAW_IN_A_NOTEBOOK = textwrap.dedent(
    """
    import sys
    from pathlib import Path

    import matplotlib

    matplotlib.use("pdf")  # the backend a notebook chose before importing ive
    import ive.compare
    import ive.runs.summary

    assert "matplotlib.pyplot" not in sys.modules, "importing ive imported pyplot"
    out = Path(sys.argv[1])
    ive.runs.summary.plot_growth({"method": "ive", "seed": 0, "growth_curve": [1, 2, 2, 3]}, out / "run-growth.png")
    stats = {key: ive.compare.Stat(1.0, 0.5, 2) for key in ive.compare.METRICS}
    costs = {key: ive.compare.Stat(None, None, 0) for key in ive.compare.COSTS}
    curves = ((1.0, 2.0, 3.0), (1.0, 2.0, 2.0))
    summary = ive.compare.MethodSummary("ive", (0, 1), stats, costs, {}, curves, curves)
    assert len(ive.compare.plot_comparison([summary], out)) == 6
    assert "matplotlib.pyplot" not in sys.modules, "drawing imported pyplot"
    print(matplotlib.get_backend())
    """
)


@pytest.mark.slow
def test_importing_ive_and_drawing_leave_a_notebooks_matplotlib_backend_alone(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "MPLBACKEND"}
    done = subprocess.run(
        [sys.executable, "-c", DRAW_IN_A_NOTEBOOK, str(tmp_path)], capture_output=True, text=True, env=env, timeout=300
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "pdf"
    figures = {f"{stem}.{suffix}" for stem in ("growth", "entropy", "bars") for suffix in ("png", "svg")}
    assert {path.name for path in tmp_path.iterdir()} == {"run-growth.png", *figures}


@pytest.mark.slow
def test_a_rerun_skips_the_finished_jobs(comparison):
    out, first, _, first_seconds = comparison
    stores = {p: p.stat().st_mtime_ns for p in out.glob("*/seed*/run.sqlite")}
    updates: list[JobUpdate] = []
    start = time.perf_counter()
    again = compare(METHODS, 2, STEPS, "vima5", out, workers=2, on_progress=updates.append, empowerment_states=2)
    seconds = time.perf_counter() - start
    assert {job.status for job in again.jobs} == {SKIPPED}
    assert set(statuses(updates).values()) == {SKIPPED}
    assert not [u for u in updates if u.status == RUNNING]
    assert {p: p.stat().st_mtime_ns for p in out.glob("*/seed*/run.sqlite")} == stores
    assert seconds < first_seconds / 2
    assert again.summaries == first.summaries


@pytest.mark.slow
def test_a_rerun_looks_at_each_run_directory_once(comparison, monkeypatch):
    out, *_ = comparison
    looked: list[Path] = []
    real_run_state = compare_jobs.run_state

    def counting(run_dir, config):
        looked.append(Path(run_dir))
        return real_run_state(run_dir, config)

    monkeypatch.setattr(compare_jobs, "run_state", counting)
    again = compare(METHODS, 2, STEPS, "vima5", out, workers=0, empowerment_states=2)
    assert {job.status for job in again.jobs} == {SKIPPED}
    assert sorted(looked) == sorted(out / method / f"seed{seed}" for method in METHODS for seed in (0, 1))


@pytest.mark.slow
def test_a_run_of_another_configuration_is_never_overwritten(comparison):
    out, *_ = comparison
    with pytest.raises(CompareError, match="steps=4"):
        compare(METHODS, 2, STEPS + 1, "vima5", out, workers=0, empowerment_states=2)


@pytest.mark.slow
def test_an_interrupted_run_is_resumed_and_the_rest_skipped(tmp_path):
    out = tmp_path / "cmp"
    compare(["random"], [0], 3, "vima5", out, workers=0, empowerment_states=2)
    config = config_for("random", seed=1, steps=3, save_frames=False)

    def interrupt(progress):
        if progress.step == 2:
            raise KeyboardInterrupt  # as Ctrl-C would, after two interactions

    with pytest.raises(KeyboardInterrupt):
        explore(config, out / "random" / "seed1", interrupt)
    assert [job.state for job in plan_jobs(["random"], [0, 1, 2], 3, "vima5", out)] == ["complete", "partial", "new"]
    updates: list[JobUpdate] = []
    result = compare(["random"], [0, 1], 3, "vima5", out, workers=0, on_progress=updates.append, empowerment_states=2)
    assert [(j.seed, j.status) for j in result.jobs] == [(0, SKIPPED), (1, RESUMED)]
    assert metrics_of(out / "random" / "seed1")["interactions"] == 3
    with RunStore.open(out / "random" / "seed1" / "run.sqlite") as store:
        assert [s.step for s in store.steps()] == [0, 1, 2]


@pytest.mark.slow
def test_a_failed_job_is_recorded_and_the_others_still_finish(tmp_path):
    out = tmp_path / "cmp"
    missing = tmp_path / "no-such-recording"
    methods = ["random", f"ive@replay:{missing}"]
    result = compare(methods, 1, 2, "vima5", out, workers=0, empowerment_states=2)
    by_method = {job.method: job for job in result.jobs}
    assert by_method["random"].status == RAN
    failed = by_method[methods[1]]
    assert failed.status == FAILED and "no recorded model calls" in failed.error
    record = json.loads((out / "comparison.json").read_text())
    assert [j["status"] for j in record["jobs"]] == [RAN, FAILED]
    assert "no recorded model calls" in record["jobs"][1]["error"]
    assert "## Failed jobs" in (out / "table.md").read_text()
    assert metrics_of(out / "random" / "seed0")["interactions"] == 2
    assert [s.runs for s in result.summaries] == [1, 0]


def _children_running_pool_workers() -> list[int]:
    """Pids of this process's pool workers (spawned children running `multiprocessing.spawn`)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            command = (entry / "cmdline").read_bytes().decode(errors="replace")
        except (OSError, IndexError, ValueError):
            continue
        if ppid == os.getpid() and "spawn_main" in command:
            pids.append(int(entry.name))
    return pids


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds the pool's workers through /proc (Linux)")
def test_a_worker_that_dies_fails_only_its_own_jobs(tmp_path):
    out = tmp_path / "cmp"
    killed: list[int] = []

    def kill_the_workers_once(update: JobUpdate) -> None:
        if update.status == RUNNING and update.step >= 1 and not killed:
            killed.extend(_children_running_pool_workers())
            for pid in killed:
                os.kill(pid, signal.SIGKILL)  # as the OOM killer or a segfault in native code would

    result = compare(
        ["random"], 3, 10, "vima5", out, workers=2, on_progress=kill_the_workers_once, empowerment_states=2
    )
    assert killed
    outcome = {job.seed: job.status for job in result.jobs}
    failed = {seed for seed, status in outcome.items() if status == FAILED}
    # The jobs the driver saw running fail; the others run again in a fresh pool. A job whose worker was
    # killed before its first progress update reached the driver counts as not started: it resumes.
    assert failed and failed != set(outcome), outcome
    assert set(outcome.values()) <= {FAILED, RAN, RESUMED}, outcome
    for job in result.jobs:
        if job.status == FAILED:
            assert "worker process died" in job.error
    again = compare(["random"], 3, 10, "vima5", out, workers=0, empowerment_states=2)
    assert {job.seed: job.status for job in again.jobs} == {s: RESUMED if s in failed else SKIPPED for s in outcome}


def test_bad_methods_fail_before_anything_runs(tmp_path):
    out = tmp_path / "cmp"
    for methods, message in (
        (["ivee"], "unknown method"),
        (["random@gpt-4o"], "uses no model"),
        (["ive@"], "names no model"),
        (["ive", "ive"], "named twice"),
        (["ive@ollama:a/b", "ive@ollama:a_b"], "share the directory"),
        (["random+no-memory"], "combines with no other method"),
        (["ive@nosuchkind:model"], "unknown model backend"),
    ):
        with pytest.raises(CompareError, match=message):
            compare(methods, 1, 2, "vima5", out, workers=0, empowerment_states=2)
    assert not out.exists()


def test_method_names_are_the_configs_method_names():
    for method in ("ive", "random", "no-memory", "no-verifier", "rule", "no-memory+no-verifier", "ive@gpt-4o",
                   "ive@ollama:qwen2.5vl", "rule@ollama:qwen2.5vl", "no-memory@replay:/runs/a"):  # fmt: skip
        assert method_name(method_agent(method)) == method
    assert method_agent("sac-rnd") == RLSettings(algorithm="rnd")
    assert method_dirname("ive@ollama:qwen2.5vl") == "ive--ollama_qwen2.5vl"
    for name in (method_dirname("ive@replay:/home/me/runs/x"), method_dirname("ive@" + "m" * 200)):
        assert not set(name) & set("@:/ ") and len(name) <= 80


def test_the_command_line_forms_of_methods_and_seeds():
    assert parse_methods("ive, random,ive@llamacpp:/m/q.gguf,mmproj=/m/p.gguf") == [
        "ive", "random", "ive@llamacpp:/m/q.gguf,mmproj=/m/p.gguf"
    ]  # fmt: skip
    assert method_agent(parse_methods("ive@llamacpp:/m/q.gguf,mmproj=/m/p.gguf")[0]).model.endswith("p.gguf")
    assert parse_seeds("3") == 3 and parse_seeds("0,4,7") == [0, 4, 7] and parse_seeds("5-7") == [5, 6, 7]
    for bad in ("", "three", "0", "9-5"):
        with pytest.raises(CompareError):
            parse_seeds(bad)
    with pytest.raises(CompareError):
        parse_methods(" , ")


def test_a_job_on_a_machine_without_the_shared_filesystem_ships_its_run_back(tmp_path):
    root = tmp_path / "driver"
    root.mkdir()
    (root / ".compare-token").write_text("the driver's token\n")
    run_dir = root / "random" / "seed0"
    config = config_for("random", steps=2, save_frames=False)
    job = Job("random", 0, str(run_dir), config.to_dict(), root=str(root), token="another driver's token")
    result = run_job(job)
    assert result.status == RAN and result.archive is not None
    assert not run_dir.exists()  # the worker wrote into its own scratch directory, not the driver's path
    receive_archive(result)
    assert metrics_of(run_dir)["interactions"] == 2
    with RunStore.open(run_dir / "run.sqlite") as store:
        assert store.count_steps() == 2
    shared = run_job(Job("random", 0, str(run_dir), config.to_dict(), root=str(root), token="the driver's token"))
    assert shared.status == SKIPPED and shared.archive is None


@pytest.mark.skipif(importlib.util.find_spec("torch") is not None, reason="the extra 'rl' is installed")
def test_rl_baselines_without_the_rl_extra_fail_before_anything_runs(tmp_path):
    with pytest.raises(CompareError, match=r"sac-rnd, sac-re3 need the extra 'rl'"):
        compare(["ive", "sac-rnd", "sac-re3"], 1, 2, "vima5", tmp_path / "cmp", workers=0, empowerment_states=2)
    assert not (tmp_path / "cmp").exists()


@pytest.mark.slow
def test_ray_runs_the_same_jobs_on_a_local_ray_instance(tmp_path):
    pytest.importorskip("ray", reason="the extra 'ray' is not installed")
    out = tmp_path / "cmp"
    updates: list[JobUpdate] = []
    result = compare(
        ["random"], 2, 2, "vima5", out, workers=2, use_ray=True, on_progress=updates.append, empowerment_states=2
    )
    assert [(j.seed, j.status) for j in result.jobs] == [(0, RAN), (1, RAN)], [j.error for j in result.jobs]
    assert json.loads((out / "comparison.json").read_text())["backend"] == "ray"
    assert {(u.seed, u.step) for u in updates if u.status == RUNNING} >= {(0, 2), (1, 2)}
    assert metrics_of(out / "random" / "seed1")["interactions"] == 2
    assert (out / "table.md").is_file() and (out / "growth.png").is_file()
