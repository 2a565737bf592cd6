"""One model per module, and hybrids (issue 13, part 2).

Each of the describer, explorer and verifier is an offline implementation (``perception``, ``symbolic``,
``rule``) or a model backend spec of its own; ``--model`` sets all three. Every combination runs against a
loopback OpenAI-compatible server (`ive.testing.FakeOpenAIServer`) that answers in the paper's format for the
module whose prompt it is given, so the requests say which modules called the model. The run's config, store,
metrics, report and compare's method names say which module used which backend; a hybrid run replays
exactly; a model only ever reads the paper's graphs (Stacked On, Near); old configs still load and resume.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ive.cli import app
from ive.methods import config_for, explore, method_name, parse_method, resume
from ive.models import CachedChatModel
from ive.runs.config import ConfigError, ExploreConfig
from ive.runs.store import RunStore
from ive.testing import FakeOpenAIServer, ScriptedChatModel

runner = CliRunner()

OBJECTS = ("yellow block", "white heart", "blue ring", "red round", "green star")  # the vima5 preset
MARKS = {
    "describer": "expert image analyzer",
    "verifier": "verifying action plans",
    "explorer": "expert spatial planner",
}
DETAIL = ("(touching)", "(close)", "(apart)")
"""What the agent's detailed relations add to a graph's text; a model must never read them."""


def prompt_of(body: dict) -> str:
    first = body["messages"][0]["content"]
    return first if isinstance(first, str) else " ".join(p.get("text", "") for p in first if p["type"] == "text")


def module_of(body: dict) -> str:
    """Which module sent a request, by the paper's prompt it carries."""
    prompt = prompt_of(body)
    found = [module for module, mark in MARKS.items() if mark in prompt]
    assert len(found) == 1, prompt[:200]
    return found[0]


def request_text(body: dict) -> str:
    """Every text part of a request (the prompt and the plan under review)."""
    parts = []
    for message in body["messages"]:
        content = message["content"]
        parts += [content] if isinstance(content, str) else [p.get("text", "") for p in content if p["type"] == "text"]
    return "\n".join(parts)


def paper_reply(body: dict) -> str:
    """A usable reply in the paper's format for the module whose prompt this is, chosen by the request's hash."""
    digest = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).digest()
    module = module_of(body)
    if module == "describer":
        a, b = OBJECTS[digest[0] % 5], OBJECTS[digest[1] % 5]
        relations = f"<{a}, Near, {b}>" if a != b else ""
        return f"<start_graph>\nNodes: {', '.join(OBJECTS)}\nRelations: {relations}\n<end_graph>"
    if module == "verifier":
        return "<start_decision>\nYES\n<end_decision>\n<start_reason>\nIt is feasible.\n<end_reason>"
    a = OBJECTS[digest[0] % 5]
    b = [o for o in OBJECTS if o != a][digest[1] % 4]
    return (
        "<start_scratch_pad>\nThe two have never been stacked.\n<end_scratch_pad>\n"
        f"<start_desired_scene_graph>\nNodes: {', '.join(OBJECTS)}\nRelations: <{a}, Stacked On, {b}>\n"
        "<end_desired_scene_graph>\n<start_action_sequence>\n"
        f"move({a}, Stacked On, {b})\n<end_action_sequence>"
    )


def server(**options) -> FakeOpenAIServer:
    return FakeOpenAIServer(paper_reply, usage=(1000, 50), **options)


def store_of(out: Path) -> dict:
    with RunStore.open(out / "run.sqlite") as store:
        return {
            "calls": list(store.model_calls()),
            "cycles": [{k: v for k, v in c.record.items() if k != "seconds"} for c in store.cycles()],
            "steps": list(store.steps()),
            "meta": {key: store.get_meta(key) for key in ("method", "modules")},
        }


def spec_of(fake: FakeOpenAIServer, name: str = "fake-vlm") -> str:
    return f"openai-compat:{name}@{fake.url}"


# --- each combination, against the loopback server ----------------------------------------------------------


@pytest.mark.slow
def test_a_model_explorer_with_perception_and_the_symbolic_verifier_makes_one_call_per_proposal(tmp_path: Path):
    out = tmp_path / "run"
    with server() as fake:
        explore(config_for("ive", steps=4, explorer=spec_of(fake), save_frames=False), out)
        bodies = list(fake.bodies)
    assert bodies and {module_of(b) for b in bodies} == {"explorer"}
    run = store_of(out)
    assert {c.module for c in run["calls"]} == {"explorer"}
    proposals = sum(1 for cycle in run["cycles"] for attempt in cycle["attempts"])
    assert len(run["calls"]) == len(bodies) == proposals, "one model call per proposal, none to describe or verify"
    assert any(len(cycle["attempts"]) == 1 for cycle in run["cycles"]), "a cycle of a single model call"
    for body in bodies:  # the explorer reads the paper's graphs: the perception describer is plain for it
        text = request_text(body)
        assert "Stacked On" in text and not any(mark in text for mark in DETAIL)
    assert not any(mark in step.agent_graph for step in run["steps"] for mark in DETAIL)


@pytest.mark.slow
def test_a_model_verifier_judges_the_symbolic_explorer_in_the_papers_graphs(tmp_path: Path):
    out = tmp_path / "run"
    with server() as fake:
        explore(config_for("ive", steps=4, verifier=spec_of(fake), save_frames=False), out)
        bodies = list(fake.bodies)
    assert bodies and {module_of(b) for b in bodies} == {"verifier"}
    run = store_of(out)
    assert {c.module for c in run["calls"]} == {"verifier"}
    verdicts = [a["verdict"] for cycle in run["cycles"] for a in cycle["attempts"] if a["skills"]]
    assert verdicts and all(v is not None and v["approved"] for v in verdicts)
    # the symbolic explorer keeps the agent's detailed relations; the verifier is shown them in the paper's
    agent_graphs = [step.agent_graph for step in run["steps"]]
    assert any(mark in graph for graph in agent_graphs for mark in DETAIL)
    for body in bodies:
        text = request_text(body)
        assert "Nodes:" in text and not any(mark in text for mark in DETAIL)


@pytest.mark.slow
def test_a_model_describer_feeds_the_symbolic_explorer_and_verifier(tmp_path: Path):
    out = tmp_path / "run"
    with server() as fake:
        explore(config_for("ive", steps=3, describer=spec_of(fake), save_frames=False), out)
        bodies = list(fake.bodies)
    assert bodies and {module_of(b) for b in bodies} == {"describer"}
    run = store_of(out)
    assert {c.module for c in run["calls"]} == {"describer"}
    assert len(run["calls"]) == len(run["steps"]) + 1, "one description per view: the first and after each skill"
    assert all(
        "Near" in step.agent_graph or "Stacked On" in step.agent_graph or step.agent_graph for step in run["steps"]
    )


@pytest.mark.slow
def test_all_three_modules_on_one_spec_share_one_backend_and_one_recording(tmp_path: Path):
    out = tmp_path / "run"
    with server() as fake:
        spec = spec_of(fake)
        explore(config_for("ive", steps=2, model=spec, save_frames=False), out)
        bodies = list(fake.bodies)
    run = store_of(out)
    assert {module_of(b) for b in bodies} == {c.module for c in run["calls"]} == {"describer", "explorer", "verifier"}
    with CachedChatModel(None, out, mode="replay") as recording:
        assert len(recording) == len(run["calls"]) and recording.recorded_models() == ["fake-vlm"]
    assert run["meta"]["method"] == f"ive@{spec}"


@pytest.mark.slow
def test_modules_on_two_backends_each_call_their_own_and_record_into_one_file(tmp_path: Path):
    out = tmp_path / "run"
    with server() as planner, server() as judge:
        config = config_for(
            "ive", steps=3, explorer=spec_of(planner, "planner"), verifier=spec_of(judge, "judge"), save_frames=False
        )
        explore(config, out)
        assert {module_of(b) for b in planner.bodies} == {"explorer"}
        assert {module_of(b) for b in judge.bodies} == {"verifier"}
        asked = len(planner.bodies) + len(judge.bodies)
        explorer, verifier = spec_of(planner, "planner"), spec_of(judge, "judge")
    with CachedChatModel(None, out, mode="replay") as recording:
        assert len(recording) == asked and set(recording.recorded_models()) == {"planner", "judge"}
    run = store_of(out)
    assert {c.model for c in run["calls"] if c.module == "explorer"} == {"planner"}
    assert run["meta"]["modules"] == {"describer": "perception", "explorer": explorer, "verifier": verifier}
    assert run["meta"]["method"] == f"ive@explorer={explorer},verifier={verifier}"


@pytest.mark.slow
def test_a_hybrid_run_replays_exactly_module_for_module(tmp_path: Path):
    recorded, replayed = tmp_path / "recorded", tmp_path / "replayed"
    with server() as fake:
        spec = spec_of(fake)
        explore(config_for("ive", steps=4, describer=spec, explorer=spec, save_frames=False), recorded)
    result = runner.invoke(app, ["explore", "--describer", f"replay:{recorded}", "--explorer", f"replay:{recorded}",
                                 "--steps", "4", "--no-frames", "--out", str(replayed)])  # fmt: skip
    assert result.exit_code == 0, result.output
    live, again = store_of(recorded), store_of(replayed)
    assert again["cycles"] == live["cycles"]
    assert [s.skill for s in again["steps"]] == [s.skill for s in live["steps"]]
    assert [(c.module, c.response) for c in again["calls"]] == [(c.module, c.response) for c in live["calls"]]
    assert all(c.cached for c in again["calls"]) and not any(c.cached for c in live["calls"])
    assert {c.module for c in live["calls"]} == {"describer", "explorer"}
    assert f"ive@describer=replay:{recorded},explorer=replay:{recorded}" in result.output  # the banner's name


# --- what the run records and shows -------------------------------------------------------------------------


@pytest.mark.slow
def test_the_config_store_metrics_report_and_compare_name_each_modules_backend(tmp_path: Path):
    from ive.compare import compare

    out = tmp_path / "run"
    with server() as fake:
        spec = spec_of(fake)
        result = runner.invoke(app, ["explore", "--explorer", spec, "--steps", "2", "--no-frames", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "explorer [cyan]" not in result.output and f"explorer {spec}" in result.output  # the banner
    assert "describer perception (offline)" in result.output and "verifier symbolic (offline)" in result.output
    agent = json.loads((out / "config.json").read_text())["agent"]
    assert (agent["describer"], agent["explorer"], agent["verifier"]) == ("perception", spec, "symbolic")
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["modules"] == {"describer": "perception", "explorer": spec, "verifier": "symbolic"}
    assert metrics["method"] == f"ive@explorer={spec}" == store_of(out)["meta"]["method"]
    assert runner.invoke(app, ["report", str(out)]).exit_code == 0
    page = (out / "report.html").read_text()
    assert f"explorer: <b>{spec}</b>" in page and "describer: <b>perception</b> (offline)" in page

    method = f"ive@explorer=replay:{out},verifier=symbolic"  # replays the run above, beside the offline ive
    comparison = compare(["ive", method], 1, 2, "vima5", tmp_path / "cmp", workers=0, oracles=False)
    assert [job.status for job in comparison.jobs] == ["ran", "ran"]
    names = [s.method for s in comparison.summaries]
    assert names == ["ive", method] and f"| {method} |" in comparison.table_md.read_text()
    replayed = comparison.jobs[1].out
    assert json.loads((Path(replayed) / "metrics.json").read_text())["method"] == f"ive@explorer=replay:{out}"


def test_method_names_with_per_module_backends_round_trip():
    names = [
        "ive@explorer=gpt-4o",
        "ive@describer=ollama:qwen2.5vl,explorer=gpt-4o",
        "ive@verifier=vllm:Qwen/Qwen2.5-VL-7B-Instruct@http://10.0.0.2:8000/v1",
        "no-memory@explorer=gpt-4o",
        "rule+no-memory@describer=gpt-4o",
        "rule@gpt-4o",
        "no-verifier@gpt-4o",
        "ive@explorer=llamacpp:/m/q.gguf,mmproj=/m/p.gguf",
    ]
    for name in names:
        assert method_name(parse_method(name)) == name
    same = parse_method("ive@explorer=gpt-4o,verifier=symbolic")  # the defaults need not be named
    assert same == parse_method("ive@explorer=gpt-4o") and same.modules["verifier"] == "symbolic"
    everything_but = parse_method("ive@gpt-4o,verifier=symbolic")  # a spec for all, then the exceptions
    assert everything_but.modules == {"describer": "gpt-4o", "explorer": "gpt-4o", "verifier": "symbolic"}
    assert method_name(everything_but) == "ive@describer=gpt-4o,explorer=gpt-4o"
    assert parse_method("rule@gpt-4o").modules == {"describer": "gpt-4o", "explorer": "rule", "verifier": "gpt-4o"}
    assert config_for("ive", explorer="gpt-4o", verifier="symbolic").agent == parse_method("ive@explorer=gpt-4o")
    assert config_for("ive", model="gpt-4o", explorer="symbolic").agent.modules["explorer"] == "symbolic"
    assert config_for("ive", verifier="none").agent == parse_method("no-verifier")


def test_compare_reads_per_module_method_names_from_the_command_line():
    from ive.compare import method_dirname, parse_methods

    text = "ive,ive@explorer=gpt-4o,verifier=symbolic,random,ive@describer=llamacpp:/m/q.gguf,mmproj=/m/p.gguf"
    assert parse_methods(text) == [
        "ive", "ive@explorer=gpt-4o,verifier=symbolic", "random", "ive@describer=llamacpp:/m/q.gguf,mmproj=/m/p.gguf"
    ]  # fmt: skip
    name = method_dirname("ive@describer=ollama:qwen2.5vl,explorer=gpt-4o")
    assert not set(name) & set("@:/=, ")


@pytest.mark.parametrize(
    ("method", "message"),
    [
        ("rule@explorer=gpt-4o", "'rule' sets the explorer already"),
        ("ive@planner=gpt-4o", "'planner' is no module"),
        ("ive@explorer=", "names no model for the explorer"),
        ("ive@explorer=gpt-4o,explorer=gpt-4.1", "sets the explorer twice"),
        ("random@explorer=gpt-4o", "'random' sets the explorer already"),
        ("random@gpt-4o", "uses no model"),
        ("ive@explorer=perception", "'perception' is the describer's offline implementation"),
        ("sac-rnd@explorer=gpt-4o", "uses no model"),
    ],
)
def test_bad_per_module_method_names_are_clear_errors(method, message):
    with pytest.raises(ConfigError, match=message):
        parse_method(method)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--explorer", "perception"], "'perception' is the describer's offline implementation: the explorer is"),
        (["--describer", "symbolic"], "'symbolic' is the explorer's and the verifier's offline implementation"),
        (["--verifier", "rule"], "'rule' is the explorer's offline implementation: the verifier is"),
        (["--describer", "random"], "the describer is 'perception' (offline) or a model backend spec"),
        (["--explorer", "nosuchkind:model"], "unknown model backend 'nosuchkind'"),
        (["--verifier", "openai-compat:model"], "needs a server URL"),
        (["--agent", "random", "--describer", "gpt-4o"], "the random tool selector uses no model"),
        (["--agent", "sac-rnd", "--explorer", "gpt-4o"], "--explorer does not apply to the method 'sac-rnd'"),
        (["--explorer", "vlm"], "needs a model"),
    ],
)
def test_bad_module_choices_are_one_line_errors_that_create_nothing(tmp_path: Path, args, message):
    out = tmp_path / "run"
    result = runner.invoke(app, ["explore", "--steps", "2", "--out", str(out), *args])
    assert result.exit_code == 2, result.output
    assert message in result.output and "Traceback" not in result.output
    assert not out.exists()


def test_an_openai_model_for_one_module_needs_the_key_and_names_that_module(tmp_path: Path, monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    monkeypatch.delenv("OPENAI_BASE_URL", raising=False)
    out = tmp_path / "run"
    result = runner.invoke(app, ["explore", "--verifier", "gpt-4o", "--steps", "2", "--out", str(out)])
    assert result.exit_code == 2 and "no API key" in result.output and not out.exists()


# --- chat model objects passed in -----------------------------------------------------------------------------


def test_chat_models_passed_to_explore_serve_their_modules_and_are_recorded_as_given(tmp_path: Path):
    out = tmp_path / "run"

    def answer(request):
        return paper_reply({"messages": [{"role": "user", "content": request.messages[0].text}]})

    planner = ScriptedChatModel(answer, name="my-planner")
    result = explore(config_for("ive", steps=2, save_frames=False), out, models={"explorer": planner})
    assert planner.requests and {r.module for r in planner.requests} == {"explorer"}
    agent = json.loads((out / "config.json").read_text())["agent"]
    assert (agent["describer"], agent["explorer"], agent["verifier"]) == ("perception", "given:my-planner", "symbolic")
    assert result.metrics["method"] == "ive@explorer=given:my-planner"
    config = json.loads((out / "config.json").read_text())
    config["steps"] = 3
    _rewrite_config(out, config)  # one more interaction to go
    with pytest.raises(ConfigError, match="the explorer was a chat model passed to explore\\(\\) \\(my-planner\\)"):
        resume(out)
    assert resume(out, models={"explorer": planner}).metrics["interactions"] == 3


def _rewrite_config(out: Path, config: dict) -> None:
    """Write `config` as the run's, in both its copies (config.json and the store's record), as a run that had
    been started with it would hold them: a resume refuses a config.json that differs from the store's."""
    (out / "config.json").write_text(json.dumps(config))
    with RunStore.open(out / "run.sqlite") as store:
        store.set_meta("config", config)


# --- older runs ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("agent", "modules"),
    [
        ({"explorer": "auto", "model": None}, ("perception", "symbolic", "symbolic")),
        ({"explorer": "auto", "model": "gpt-4o"}, ("gpt-4o", "gpt-4o", "gpt-4o")),
        ({"explorer": "vlm", "model": "ollama:q"}, ("ollama:q", "ollama:q", "ollama:q")),
        ({"explorer": "symbolic", "model": "gpt-4o"}, ("gpt-4o", "symbolic", "gpt-4o")),
        ({"explorer": "rule", "model": "gpt-4o"}, ("gpt-4o", "rule", "gpt-4o")),
        ({"explorer": "random", "model": None}, ("perception", "random", "symbolic")),
    ],
)
def test_old_loop_configs_read_as_the_modules_they_ran(agent, modules):
    record = {"agent": {"type": "loop", **agent, "tau": 3.0}, "world": {"preset": "vima5"}, "steps": 5}
    loaded = ExploreConfig.from_dict(record).agent
    assert (loaded.describer, loaded.explorer, loaded.verifier) == modules
    flat = {"agent": "random" if agent["explorer"] == "random" else "ive", **agent, "steps": 5}  # the oldest form
    assert ExploreConfig.from_dict(flat).agent == loaded


@pytest.mark.slow
def test_a_run_with_an_old_config_resumes_reports_and_summarises(tmp_path: Path):
    out = tmp_path / "old"
    explore(config_for("ive", steps=2, save_frames=False), out)
    config = json.loads((out / "config.json").read_text())
    agent = {k: v for k, v in config["agent"].items() if k not in ("describer", "explorer", "verifier")}
    agent = {k: v for k, v in agent.items() if k not in ("max_calls", "max_cost")}
    config["agent"] = {**agent, "explorer": "auto", "model": None}  # as runs before per-module models wrote it
    config["steps"] = 3
    _rewrite_config(out, config)
    (out / "metrics.json").unlink()
    result = runner.invoke(app, ["explore", "--resume", str(out)])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interactions"] == 3 and metrics["modules"]["explorer"] == "symbolic"
    assert runner.invoke(app, ["report", str(out)]).exit_code == 0
