"""Cost and call limits (issue 13, part 4).

``--max-calls N`` and ``--max-cost USD`` stop a run cleanly after the interaction in which its model calls
reach the limit: the store and metrics say why, the command says "stopped at the ... limit" and exits 0 (a
requested stop), and ``ive explore --resume DIR --max-cost HIGHER`` continues it, recording the new limit;
the resumed run is the uninterrupted one. Costs come from the API's usage field and a dated price table;
a backend without a price costs $0 and says that --max-cost cannot be enforced. Against a loopback
OpenAI-compatible server whose replies carry the usage each test sets.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ive.cli import app
from ive.methods import config_for, explore, resume
from ive.methods.loop import unenforced_limits
from ive.models import OpenAIChatModel, Usage
from ive.models.accounting import PRICES_AS_OF, PRICES_USD_PER_MILLION_TOKENS, estimate_cost, price_of
from ive.models.base import ChatRequest, Message
from ive.runs.config import ConfigError
from ive.runs.store import RunStore
from ive.testing import FakeOpenAIServer, Reply

runner = CliRunner()

OBJECTS = ("yellow block", "white heart", "blue ring", "red round", "green star")  # the vima5 preset
PROMPT_TOKENS, COMPLETION_TOKENS = 1000, 100
CALL_USD = PROMPT_TOKENS * 2.50e-6 + COMPLETION_TOKENS * 10.00e-6  # gpt-4o: $0.0035 a call


def plan(body: dict) -> Reply:
    """A usable Explorer reply (one skill, chosen by the request's hash), billed as gpt-4o with the test's usage."""
    digest = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).digest()
    a = OBJECTS[digest[0] % 5]
    b = [o for o in OBJECTS if o != a][digest[1] % 4]
    text = (
        "<start_scratch_pad>\nNever stacked.\n<end_scratch_pad>\n"
        f"<start_desired_scene_graph>\nNodes: {', '.join(OBJECTS)}\nRelations: <{a}, Stacked On, {b}>\n"
        f"<end_desired_scene_graph>\n<start_action_sequence>\nmove({a}, Stacked On, {b})\n<end_action_sequence>"
    )
    return Reply(text, model="gpt-4o", prompt_tokens=PROMPT_TOKENS, completion_tokens=COMPLETION_TOKENS)


def planner() -> FakeOpenAIServer:
    return FakeOpenAIServer(plan)


def explorer_run(url: str, out: Path, *extra: str):
    """`ive explore` with a model explorer at `url`, no verifier, one skill per cycle: one call per interaction."""
    model = f"openai-compat:gpt-4o@{url}"
    return runner.invoke(app, ["explore", "--explorer", model, "--no-verifier", "--max-skills", "1", "--steps", "10",
                               "--no-frames", "--out", str(out), *extra])  # fmt: skip


def one_line(output: str, start: str) -> str:
    lines = [line for line in output.splitlines() if line.startswith(start)]
    assert len(lines) == 1, output
    return lines[0]


def record_of(out: Path) -> dict:
    with RunStore.open(out / "run.sqlite") as store:
        return {
            "steps": [(s.step, s.skill, s.eval_graph) for s in store.steps()],
            "cycles": [{k: v for k, v in c.record.items() if k != "seconds"} for c in store.cycles()],
            "calls": [(c.module, c.attempt, c.response, c.step) for c in store.model_calls()],
            "stopped": store.get_meta("stopped"),
            "limit_changes": store.get_meta("limit_changes"),
        }


# --- stopping ------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_a_run_stops_at_max_calls_exactly_and_says_so(tmp_path: Path):
    out = tmp_path / "run"
    with planner() as server:
        result = explorer_run(server.url, out, "--max-calls", "3")
        asked = len(server.bodies)
    assert result.exit_code == 0, result.output  # a requested stop, not a failure
    stopped = one_line(result.output, "stopped at the call limit:")
    assert "max-calls reached: 3 of 3 model calls, after 3 of 10 interactions" in stopped
    assert f"continue with: ive explore --resume {out} --max-calls HIGHER" in result.output
    assert asked == 3
    run = record_of(out)
    assert len(run["steps"]) == 3 and len(run["calls"]) == 3
    assert run["stopped"]["limit"] == "max-calls" and run["stopped"]["step"] == 3
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["stopped"] == "max-calls reached: 3 of 3 model calls" and metrics["interactions"] == 3
    assert metrics["limits"] == {"max_calls": 3, "max_cost": None}


@pytest.mark.slow
def test_a_run_stops_at_max_cost_counted_from_the_usage_field(tmp_path: Path):
    out = tmp_path / "run"
    with planner() as server:
        result = explorer_run(server.url, out, "--max-cost", "0.01")  # $0.0035 a call: the third reaches it
    assert result.exit_code == 0, result.output
    assert "max-cost reached: $0.0105 of $0.0100, after 3 of 10 interactions" in one_line(
        result.output, "stopped at the cost limit:"
    )
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["cost_usd"] == pytest.approx(3 * CALL_USD) and metrics["model_calls"] == 3
    assert metrics["prompt_tokens"] == 3 * PROMPT_TOKENS and metrics["completion_tokens"] == 3 * COMPLETION_TOKENS
    assert "stopped: 3 interactions" in result.output and "$0.0105" in one_line(result.output, "stopped: ")
    assert "cannot be enforced" not in result.output


@pytest.mark.slow
def test_a_stopped_run_resumes_with_a_higher_limit_and_is_the_uninterrupted_run(tmp_path: Path):
    limited, whole = tmp_path / "limited", tmp_path / "whole"
    with planner() as server:
        assert explorer_run(server.url, whole).exit_code == 0
        assert explorer_run(server.url, limited, "--max-calls", "3").exit_code == 0
        again = runner.invoke(app, ["explore", "--resume", str(limited)])  # the same limit: stops at once
        assert again.exit_code == 0 and "stopped at the call limit" in again.output
        asked = len(server.bodies)
        raised = runner.invoke(app, ["explore", "--resume", str(limited), "--max-calls", "6"])
        assert raised.exit_code == 0, raised.output
        assert "max-calls reached: 6 of 6 model calls, after 6 of 10 interactions" in raised.output
        assert len(server.bodies) == asked + 3, "the resumed run made only the calls up to its new limit"
        done = runner.invoke(app, ["explore", "--resume", str(limited), "--max-calls", "1000"])
        assert done.exit_code == 0, done.output
        assert one_line(done.output, "done:").startswith("done: 10 interactions")
    run, uninterrupted = record_of(limited), record_of(whole)
    assert run["steps"] == uninterrupted["steps"] and run["cycles"] == uninterrupted["cycles"]
    assert run["calls"] == uninterrupted["calls"]
    assert run["stopped"] is None and [c["max_calls"] for c in run["limit_changes"]] == [6, 1000]
    assert [c["step"] for c in run["limit_changes"]] == [3, 6]
    assert json.loads((limited / "config.json").read_text())["agent"]["max_calls"] == 1000
    metrics = json.loads((limited / "metrics.json").read_text())
    assert metrics["stopped"] is None and metrics["interactions"] == 10


def test_the_library_stops_and_resumes_with_limits_too(tmp_path: Path):
    out = tmp_path / "run"
    with planner() as server:
        config = config_for(
            "no-verifier", steps=4, explorer=f"openai-compat:gpt-4o@{server.url}", max_skills=1, save_frames=False
        )
        first = explore(config.replace(agent=config.agent.replace(max_cost=0.005)), out)
        assert first.stopped == "max-cost reached: $0.0070 of $0.0050" and first.metrics["interactions"] == 2
        with pytest.raises(ConfigError, match="only max_calls, max_cost may change, not tau"):
            resume(out, limits={"tau": 2.0})
        with pytest.raises(ConfigError, match="max_cost must be positive"):
            resume(out, limits={"max_cost": -1.0})
        finished = resume(out, limits={"max_cost": None})  # no limit
    assert finished.stopped == "" and finished.metrics["interactions"] == 4


def test_progress_reports_calls_tokens_and_cost_so_far(tmp_path: Path):
    seen = []
    with planner() as server:
        config = config_for("no-verifier", steps=3, explorer=f"openai-compat:gpt-4o@{server.url}", max_skills=1,
                            save_frames=False)  # fmt: skip
        explore(config, tmp_path / "run", seen.append)
    last = seen[-1]
    assert (last.step, last.model_calls, last.tokens) == (3, 3, 3 * (PROMPT_TOKENS + COMPLETION_TOKENS))
    assert last.cost_usd == pytest.approx(3 * CALL_USD)
    assert seen[0].model_calls == 0 and seen[0].cost_usd is None


# --- what cannot be enforced, and bad values ----------------------------------------------------------------


@pytest.mark.slow
def test_max_cost_over_a_backend_without_a_price_warns_that_it_cannot_be_enforced(tmp_path: Path):
    out = tmp_path / "run"
    local = FakeOpenAIServer(lambda body: Reply(plan(body).text, model="qwen2.5vl"))
    with local as server:
        model = f"ollama:qwen2.5vl@{server.url}"
        result = runner.invoke(app, ["explore", "--explorer", model, "--no-verifier", "--steps", "2", "--no-frames",
                                     "--out", str(out), "--max-cost", "0.01"])  # fmt: skip
    assert result.exit_code == 0, result.output
    warning = one_line(result.output, "warning:")
    assert "--max-cost $0.0100 cannot be enforced: no backend here has a price" in warning
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["model_calls"] >= 2 and metrics["cost_usd"] is None and metrics["stopped"] is None


def test_which_limits_can_be_enforced():
    priced = config_for("ive", explorer="gpt-4o", max_cost=1.0).agent
    assert unenforced_limits(priced) == []
    mixed = config_for("ive", explorer="gpt-4o", describer="ollama:qwen2.5vl", max_cost=1.0).agent
    assert unenforced_limits(mixed) == ["--max-cost counts only the priced backends: the describer's "
                                        "ollama:qwen2.5vl cost $0 as ive counts"]  # fmt: skip
    replayed = config_for("ive", model="replay:/runs/a", max_cost=1.0).agent
    assert "cannot be enforced" in unenforced_limits(replayed)[0]
    offline = config_for("ive", max_calls=5).agent
    assert "nothing to limit" in unenforced_limits(offline)[0]
    assert unenforced_limits(config_for("ive", model="replay:/runs/a", max_calls=5).agent) == []


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--max-cost", "-1"], "max_cost must be positive, got -1.0"),
        (["--max-cost", "0"], "max_cost must be positive, got 0.0"),
        (["--max-cost", "nan"], "max_cost must be a finite number, got nan"),
        (["--max-cost", "inf"], "max_cost must be a finite number, got inf"),
        (["--max-calls", "0"], "max_calls must be between 1 and 1,000,000,000, got 0"),
        (["--max-calls", "-3"], "max_calls must be between 1 and 1,000,000,000, got -3"),
        (["--max-calls", "2.5"], "--max-calls must be a whole number, got '2.5'"),
        (["--max-calls", "ten"], "--max-calls must be a whole number, got 'ten'"),
        (["--agent", "sac-rnd", "--max-cost", "1"], "--max-cost does not apply to the method 'sac-rnd'"),
    ],
)
def test_bad_limits_are_one_line_errors_that_create_nothing(tmp_path: Path, args, message):
    out = tmp_path / "run"
    result = runner.invoke(app, ["explore", "--steps", "2", "--out", str(out), *args])
    assert result.exit_code == 2, result.output
    assert message in one_line(result.output, "error:") and not out.exists()


def test_a_bad_limit_on_resume_changes_nothing(tmp_path: Path):
    out = tmp_path / "run"
    explore(config_for("ive", steps=1, save_frames=False), out)
    before = (out / "config.json").read_text()
    for value in ("nan", "-2"):
        result = runner.invoke(app, ["explore", "--resume", str(out), "--max-cost", value])
        assert result.exit_code == 2 and "max_cost must be" in one_line(result.output, "error:")
    assert (out / "config.json").read_text() == before


# --- prices --------------------------------------------------------------------------------------------------


def test_the_price_table_is_dated_and_prices_the_openai_models_ive_supports():
    assert len(PRICES_AS_OF) == 7 and PRICES_AS_OF[4] == "-" and int(PRICES_AS_OF[:4]) >= 2025
    for model in ("gpt-4o", "gpt-4o-mini", "gpt-4.1", "gpt-4.1-mini", "gpt-4.1-nano", "o3", "o4-mini", "gpt-5"):
        price = price_of(model)
        assert price is PRICES_USD_PER_MILLION_TOKENS[model] and price.output > price.input > 0
        assert price.cached_input is None or price.cached_input < price.input
    assert price_of("gpt-4o").input == 2.50 and price_of("gpt-4o").output == 10.00
    assert price_of("gpt-4o-2024-08-06") is price_of("gpt-4o")  # a dated snapshot is its family
    assert price_of("gpt-4o-2024-05-13").input == 5.00  # unless it is listed itself
    assert price_of("gpt-4.1-mini-2025-04-14") is price_of("gpt-4.1-mini")
    assert price_of("openai/gpt-4o-mini") is price_of("gpt-4o-mini")
    for unknown in ("qwen2.5vl", "gpt-4o-realtime-preview", "llama-3.2-11b-vision", ""):
        assert price_of(unknown) is None and estimate_cost(unknown, Usage(10, 10)) is None


def test_cached_prompt_tokens_cost_the_cached_input_price():
    full = estimate_cost("gpt-4o", Usage(1_000_000, 0))
    half_cached = estimate_cost("gpt-4o", Usage(1_000_000, 0, cached_prompt_tokens=500_000))
    assert full == pytest.approx(2.50) and half_cached == pytest.approx(0.5 * 2.50 + 0.5 * 1.25)
    assert estimate_cost("gpt-4o-2024-05-13", Usage(1_000_000, 0, 1_000_000)) == pytest.approx(5.00)  # no discount
    assert math.isclose(estimate_cost("gpt-4.1-mini", Usage(0, 1_000_000)), 1.60)


def test_tokens_and_cached_tokens_come_from_the_apis_usage_field(fake_server: FakeOpenAIServer):
    body = {
        "id": "chatcmpl-1", "object": "chat.completion", "created": 1, "model": "gpt-4o-2024-08-06",
        "choices": [{"index": 0, "message": {"role": "assistant", "content": "ok"}, "finish_reason": "stop"}],
        "usage": {"prompt_tokens": 2000, "completion_tokens": 100, "total_tokens": 2100,
                  "prompt_tokens_details": {"cached_tokens": 1024}},
    }  # fmt: skip
    fake_server.script(Reply(body=body))
    model = OpenAIChatModel("gpt-4o", base_url=fake_server.url, max_retries=0)
    completion = model.complete(ChatRequest((Message("user", "hello"),), module="explorer"))
    assert completion.usage == Usage(2000, 100, cached_prompt_tokens=1024)
    assert completion.cost_usd == pytest.approx((976 * 2.50 + 1024 * 1.25 + 100 * 10.00) / 1e6)


# --- ive compare ---------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_compare_stops_each_run_at_its_limit_and_finishes_it_when_rerun_with_a_higher_one(tmp_path: Path):
    from ive.compare import RESUMED, STOPPED, compare

    out = tmp_path / "cmp"
    with planner() as server:
        method = f"no-verifier@explorer=openai-compat:gpt-4o@{server.url}"
        args = dict(workers=0, oracles=False)
        first = compare([method, "random"], 1, 4, "vima5", out, **args, options={"max_skills": 1, "max_calls": 2})
        job = next(j for j in first.jobs if j.method == method)
        assert job.status == STOPPED and job.error == "max-calls reached: 2 of 2 model calls"
        assert next(j for j in first.jobs if j.method == "random").status == "ran"  # offline: no limit applies
        table = first.table_md.read_text()
        assert "## Stopped at a limit" in table and f"- {method} seed 0: max-calls reached" in table
        assert next(s for s in first.summaries if s.method == method).runs == 0, "a stopped run is not aggregated"
        again = compare([method, "random"], 1, 4, "vima5", out, **args, options={"max_skills": 1})
    job = next(j for j in again.jobs if j.method == method)
    assert job.status == RESUMED and not job.error
    assert next(s for s in again.summaries if s.method == method).runs == 1
    assert "Stopped at a limit" not in again.table_md.read_text()
