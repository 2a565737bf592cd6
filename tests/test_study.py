"""A human study as the paper runs it: sessions in ``STUDY/<mode>/<participant>/``, grouped by mode, compared with
IVE as mean ± sd over participants at an equal budget (the shortest common one, and the first 50 interactions
where runs have them), whole runs beside with their lengths; demo sessions marked, unfinished ones listed, and
"headroom taken" never a bare negative number.
"""

from __future__ import annotations

import csv
import json
import re
import shutil
import signal
import statistics
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest

from ive.compare import GIVEN, CompareError, compare, given_run, summarize_runs
from ive.compare.aggregate import COMPARISON_FILE, at_budget, load_run_metrics
from ive.compare.jobs import given_runs, study_sessions
from ive.compare.tables import markdown_table
from ive.methods import config_for, explore
from ive.play import PlaySession
from ive.play.study import is_study, study_of, write_study_index
from ive.runs.store import RunStore
from ive.runs.summary import metrics_at

pytestmark = pytest.mark.slow  # every test plays whole study sessions and compares them

STACK = "move(green star, Stacked On, yellow block)"

PARTICIPANTS = {
    "novice": {
        "p-n1": [STACK, "move(red round, B3)", "arrange(white heart)", "move(blue ring, D8)"],
        "p-n2": [
            "move(red round, C5)",
            "move(bad",
            "arrange(blue ring)",
            "move(white heart, A1)",
            "arrange(red round)",
            "move(yellow block, E9)",
        ],
        "p-n3": ["arrange(green star)", "move(green star, B2)", "move(red round, To The Left Of, blue ring)"],
    },
    "expert": {
        "p-e1": [STACK, "move(red round, Stacked On, yellow block)", "move(white heart, C5)", "arrange(blue ring)"],
        "p-e2": [
            "move(white heart, Near, red round)",
            "move(purple cat, B3)",
            "move(blue ring, E1)",
            STACK,
            "arrange(red round)",
        ],
        "p-e3": ["move(red round, D4)", "move(green star, A10)", "move(yellow block, B6)"],
    },
    "hand": {
        "p-h1": ["hand(green star, C7, 90)", "hand(red round, 12.5, 41, 0)", "hand(white heart, B2, 0)"],
        "p-h2": [
            "hand(blue ring, D9, 45)",
            "hand(green star, 55, 10, 0)",
            "hand(red round, Q9, 0)",
            "hand(yellow block, A3, 0)",
            "hand(white heart, 90, 45, 180)",
        ],
        "p-h3": [
            "hand(yellow block, E5, 0)",
            "hand(green star, 30, 20, 30)",
            "hand(blue ring, B8, 0)",
            "hand(red round, C1, 0)",
        ],
    },
}


def play_session(out: Path, mode: str, participant: str, skills: list[str], finish: bool = True, **options) -> Path:
    """A fake participant: a session in `out`, its skills issued (bad ones too), then finished (or left paused).
    Nobody looks at its views, so they are the simulator's own size (no second, larger render per move)."""
    options = {"image_size": (128, 256), "save_frames": False, **options}
    config = config_for(f"human-{mode}", steps=400, participant=participant, **options)
    session = PlaySession.start(config, out)
    session.wait_ready()
    session.channel.start()
    for think, skill in enumerate(skills, start=1):
        session.channel.submit(skill, think_s=float(think))
    if finish:
        assert session.channel.finish().accepted
        assert session.done.wait(30) and session.error is None
    else:
        session.close()
    return out


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("study") / "study"
    for mode, people in PARTICIPANTS.items():
        for participant, skills in people.items():
            play_session(root / mode / participant, mode, participant, skills)
    play_session(root / "novice" / "p-paused", "novice", "p-paused", [STACK], finish=False)  # never ended
    return root


@pytest.fixture(scope="module")
def compared(study: Path, tmp_path_factory) -> tuple[Path, object]:
    """`ive compare --methods ive,random --runs STUDY`: the study directory stands for its finished sessions."""
    out = tmp_path_factory.mktemp("cmp") / "cmp"
    result = compare(["ive", "random"], 1, 12, "vima5", out, workers=0, runs=[study], empowerment_states=0)
    return out, result


def lengths(study: Path, mode: str) -> list[int]:
    found = []
    for participant in PARTICIPANTS[mode]:
        with RunStore.open(study / mode / participant / "run.sqlite") as store:
            found.append(store.count_steps())
    return found


def test_people_are_grouped_by_mode_with_mean_and_sd_over_participants_at_an_equal_budget(study, compared):
    out, result = compared
    budget = min(n for mode in PARTICIPANTS for n in lengths(study, mode))
    assert budget < 12  # people stopped early; ive and random ran 12
    by_method = {s.method: s for s in result.summaries}
    assert set(by_method) == {"ive", "random", "human-novice", "human-expert", "human-hand"}
    rows = {row["method"]: row for row in csv.DictReader((out / "table.csv").open())}
    for mode, people in PARTICIPANTS.items():
        summary = by_method[f"human-{mode}"]
        assert summary.runs == 3 and summary.budget == budget and summary.participants == tuple(people)
        expected = []
        for participant in people:
            with RunStore.open(study / mode / participant / "run.sqlite") as store:
                expected.append(metrics_at(store, budget)["unique_scene_graphs"])
        stat = summary.metrics["unique_scene_graphs"]
        assert stat.mean == pytest.approx(statistics.mean(expected)) and stat.n == 3
        assert stat.sd == pytest.approx(statistics.stdev(expected))
        assert float(rows[f"human-{mode}"]["unique_scene_graphs_mean"]) == pytest.approx(statistics.mean(expected))
        assert summary.interactions.mean == pytest.approx(statistics.mean(lengths(study, mode)))
    with RunStore.open(out / "ive" / "seed0" / "run.sqlite") as store:
        ive_at_budget = metrics_at(store, budget)
    assert by_method["ive"].metrics["state_entropy"].mean == pytest.approx(ive_at_budget["state_entropy"])
    assert (
        by_method["ive"].whole["unique_scene_graphs"].mean
        == json.loads((out / "ive" / "seed0" / "metrics.json").read_text())["unique_scene_graphs"]
    )
    for mode in PARTICIPANTS:  # evaluated under every oracle like the agents
        assert by_method[f"human-{mode}"].oracles.keys() == by_method["ive"].oracles.keys() != set()
    record = json.loads((out / COMPARISON_FILE).read_text())
    assert [j["status"] for j in record["jobs"] if j["method"].startswith("human")] == [GIVEN] * 9
    assert [Path(e["dir"]).name for e in record["left_out"]] == ["p-paused"]  # paused, never ended: listed
    with pytest.raises(CompareError, match="cannot be scheduled: give finished sessions with --runs"):
        compare(["human-novice"], 1, 3, "vima5", out.parent / "cmp2", workers=0)


def test_the_table_says_the_budget_shows_the_interactions_and_the_whole_runs(study, compared):
    out, result = compared
    text = (out / "table.md").read_text()
    budget = result.summaries[0].budget
    assert f"compared at the first {budget} interactions of every run" in text.splitlines()[0]
    assert "The runs differ in length" in text and "| interactions |" in text
    for mode in PARTICIPANTS:
        row = next(line for line in text.splitlines() if line.startswith(f"| human-{mode} | 3 |"))
        assert row.count(" ± ") >= 3 and row.endswith(f"| {budget} |"), row  # mean ± sd, at the budget
    assert re.search(r"\| ive \| 1 \| .* \| " + str(budget) + r" \|", text)
    assert "## Whole runs (each at its own length)" in text and "## People" in text
    assert "| human-hand | p-h1, p-h2, p-h3 |" in text
    assert "## Sessions left out (not finished)" in text and "p-paused" in text.split("## Sessions left out")[1]


def test_headroom_is_never_a_bare_negative_number(compared):
    out, _ = compared
    text = (out / "table.md").read_text()
    for cell in re.findall(r"\| (-\d+\.\d+[^|]*)\|", text):
        assert "below random" in cell, cell
    sections = text.split("## Under every evaluation oracle")[1]
    assert "the method's runs are not as long as the random tool selector's" in sections  # people's rows: –


def test_the_first_50_interactions_are_compared_over_the_runs_that_have_them(study, tmp_path: Path):
    long = tmp_path / "random"
    explore(config_for("random", steps=55, save_frames=False), long)
    runs = [("random", 0, long), *((f"human-{m}", 0, study / m / p) for m in ("novice",) for p in PARTICIPANTS[m])]
    summaries = summarize_runs(runs, ["random", "human-novice"])
    random, people = summaries
    (fifty,) = random.budgets
    assert fifty.interactions == 50 and fifty.metrics["unique_scene_graphs"].n == 1
    with RunStore.open(long / "run.sqlite") as store:
        assert fifty.metrics["information_gain"].mean == pytest.approx(metrics_at(store, 50)["information_gain"])
    assert people.budgets[0].short == 3  # none of the novices made 50 moves: left out, and said so
    text = markdown_table(summaries, {"seeds": [0], "steps": 55, "preset": "vima5"})
    assert "## Over the first 50 interactions (the paper's comparison of people with IVE)" in text
    assert "| human-novice | 0 | – | – | – | – | 3 |" in text
    records = [(0, load_run_metrics([("random", 0, long)])[long], long)]
    assert at_budget(records, 60).short == 1  # a budget longer than the run leaves it out


def test_a_study_directory_is_its_sessions_and_lists_the_unfinished(study: Path):
    runs, left_out = given_runs([study])
    assert len(runs) == 9 and {m for m, _, _ in runs} == {"human-novice", "human-expert", "human-hand"}
    assert [Path(e["dir"]).name for e in left_out] == ["p-paused"] and "was not ended" in left_out[0]["why"]
    hand, none_left = given_runs([study / "hand"])  # one mode's folder: its participants
    assert [path.name for _, _, path in hand] == ["p-h1", "p-h2", "p-h3"] and not none_left
    assert study_sessions(study)[:4] == [study / "novice" / p for p in ("p-n1", "p-n2", "p-n3", "p-paused")]
    with pytest.raises(CompareError, match="is a study directory"):
        given_run(study)


def test_the_study_has_its_own_table_and_ive_report_reads_it(study: Path, tmp_path: Path):
    from typer.testing import CliRunner

    from ive.cli import app

    study = Path(shutil.copytree(study, tmp_path / "study"))  # sessions copied in, no table yet
    assert is_study(study) and not (study / COMPARISON_FILE).exists()
    assert not is_study(study / "hand") and study_of(study / "hand" / "p-h2") == study.resolve()
    answer = CliRunner().invoke(app, ["report", str(study)])  # writes the study's table, then its report
    assert answer.exit_code == 0, answer.output
    record = json.loads((study / COMPARISON_FILE).read_text())
    assert record["study"] and len(record["jobs"]) == 9 and record["left_out"][0]["dir"].endswith("p-paused")
    text = (study / "table.md").read_text()
    assert "| human-expert | 3 |" in text and "## Sessions left out (not finished)" in text
    page = (study / "report.html").read_text()
    assert "human-novice" in page and "human-hand" in page and " ± " in page


def test_a_study_index_never_writes_over_a_comparison(compared):
    out, _ = compared
    with pytest.raises(CompareError, match="not a study"):
        write_study_index(out)


def test_a_demo_session_is_marked_and_kept_apart(study: Path, tmp_path: Path):
    demo = play_session(tmp_path / "demo", "novice", "p-d1", [STACK, "arrange(red round)"], shown="demo")
    assert json.loads((demo / "config.json").read_text())["agent"]["shown"] == "demo"
    method, _, _ = given_run(demo)
    assert method == "human-novice (demo)"
    runs = [given_run(demo), given_run(study / "novice" / "p-n1")]
    summaries = summarize_runs(runs, [m for m, _, _ in runs])
    text = markdown_table(summaries, {"seeds": [0], "steps": 400, "preset": "vima5"})
    assert "| human-novice (demo) | 1 |" in text and "| human-novice | 1 |" in text
    assert "Sessions marked (demo) were shown the evaluation oracle's feedback" in text


_PLAY_SCRIPT = """
import typer
from ive.play.cli import play
app = typer.Typer()
app.command()(play)
app.command("x")(lambda: None)
app()
"""


def test_ive_play_study_puts_the_session_in_its_place_and_rewrites_the_table(tmp_path: Path):
    root = tmp_path / "study"
    process = subprocess.Popen(
        [sys.executable, "-c", _PLAY_SCRIPT, "play", "--study", str(root), "--mode", "hand", "--participant", "p-9",
         "--port", "0", "--time-limit", "30", "--consent", "I agree."],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        url = process.stdout.readline().strip()
        assert url.startswith("http://127.0.0.1:"), process.stderr.read()
        with urllib.request.urlopen(url, timeout=30) as answer:
            token = re.search(r'name="ive-token" content="([^"]+)"', answer.read().decode()).group(1)
        for path, body in (("api/start", {"consented": True}), ("api/skill", {"text": "hand(green star, C7, 90)"}),
                           ("api/finish", {})):  # fmt: skip
            headers = {"Content-Type": "application/json", "X-IVE-Token": token}
            request = urllib.request.Request(url + path, json.dumps(body).encode(), headers, method="POST")
            with urllib.request.urlopen(request, timeout=30) as answer:
                assert json.loads(answer.read())["reply"]["accepted"], path
        _, err = process.communicate(timeout=60)  # finishing on the page ends the server by itself
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
            process.wait(30)
    assert process.returncode == 0, err
    config = json.loads((root / "hand" / "p-9" / "config.json").read_text())["agent"]
    assert config["participant"] == "p-9" and config["time_limit"] == 30 and config["consent"] == "I agree."
    assert "finished: 1 interactions" in " ".join(err.split()) and (root / "table.md").is_file()
    assert "| human-hand | 1 |" in (root / "table.md").read_text()
