"""Runs fail loudly, refuse bad input in one line, and never trace back (issue #14).

Against a hostile OpenAI-compatible server on loopback (`ive.testing.FakeOpenAIServer`: HTTP 500,
429 with Retry-After, a hang, a body that is not JSON or has no choices, empty, null, huge and
ghost-object replies, and a port nobody listens on) a run stops after `--max-failed-cycles` cycles in
which a module produced nothing usable, naming the module, the backend and the last error, with exit
code 1; every call is in the store, with its real latency and a reply cut to the cap. Bad arguments
(the run directory, counts, numbers, the model backend) are one-line errors with exit code 2 that
create nothing; a damaged store is reported as damaged; two processes never share a run directory.
"""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ive.cli import app
from ive.methods import config_for, explore
from ive.models import CACHE_FILENAME, CachedChatModel, ChatRequest, Completion, Message
from ive.runs.lock import LOCK_FILE, RunLock
from ive.runs.store import RunStore
from ive.testing import FakeOpenAIServer, Reply, free_port

runner = CliRunner()

OBJECTS = ("yellow block", "white heart", "blue ring", "red round", "green star")  # the vima5 preset


def invoke(*args: str):
    return runner.invoke(app, list(args))


def fast_model_run(url: str, out: Path, *extra: str):
    """`ive explore` of 5 interactions with a model at `url`, no retries, short timeouts, no frames."""
    model = f"openai-compat:fake@{url}"
    return invoke("explore", "--model", model, "--steps", "5", "--out", str(out), "--no-frames", "--retries", "0",
                  "--timeout", "0.5", *extra)  # fmt: skip


def store_of(out: Path) -> dict:
    with RunStore.open(out / "run.sqlite") as store:
        return {
            "steps": list(store.steps()),
            "cycles": [c.record for c in store.cycles()],
            "calls": list(store.model_calls()),
        }


def one_line(output: str, start: str) -> str:
    """The one output line that starts with `start` (the error is never wrapped over several)."""
    lines = [line for line in output.splitlines() if line.startswith(start)]
    assert len(lines) == 1, output
    return lines[0]


def graph_reply(body: dict) -> str:
    """A describer's usable reply (an empty graph over the scene's objects)."""
    return f"<start_graph>\nNodes: {', '.join(OBJECTS)}\nRelations: \n<end_graph>"


def prompt_of(body: dict) -> str:
    first = body["messages"][0]["content"]
    return first if isinstance(first, str) else " ".join(p.get("text", "") for p in first if p["type"] == "text")


# --- 1. a model that never answers usably stops the run ---------------------------------------------------------

FAILING_SERVERS = [
    pytest.param(Reply.error(500), "HTTP 500", ("describer", "explorer"), id="http-500"),
    pytest.param(Reply.rate_limited(0), "HTTP 429", ("describer", "explorer"), id="http-429"),
    pytest.param(Reply.hanging(), "timed out", ("describer", "explorer"), id="hang"),
    pytest.param(Reply.not_json(), "not chat-completion JSON", ("describer", "explorer"), id="not-json"),
    pytest.param(Reply.no_choices(), "returned no choices", ("describer", "explorer"), id="no-choices"),
    pytest.param(Reply.empty(), "expected the final scene graph", ("describer", "explorer"), id="empty"),
    pytest.param(Reply.null(), "expected the final scene graph", ("describer", "explorer"), id="null"),
    pytest.param(Reply.huge(), "expected the final scene graph", ("describer", "explorer"), id="huge"),
]


@pytest.mark.parametrize(("reply", "error", "modules"), FAILING_SERVERS)
@pytest.mark.slow
def test_a_model_that_never_answers_usably_stops_the_run_naming_module_backend_and_error(
    tmp_path: Path, reply, error, modules
):
    out = tmp_path / "run"
    with FakeOpenAIServer(default=reply) as server:
        url = server.url
        result = fast_model_run(url, out)
        bodies = list(server.bodies)
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    stopped = one_line(result.output, "run stopped:")
    named = " and ".join(f"the {m}" for m in modules)
    assert f"{named} produced nothing usable in 3 cycles in a row" in stopped
    assert f"model openai-compat:fake@{url}" in stopped and error in stopped
    recorded = one_line(result.output, "recorded:")
    run = store_of(out)
    calls = run["calls"]
    assert f"3 interactions, 0 failed skills; model: {len(calls)} calls, {len(calls)} failed, 3 fallback cycles" in (
        recorded
    )
    assert len(run["steps"]) == 3  # the fallback's interactions, one per failed cycle, then the stop
    assert [c["source"] for c in run["cycles"]] == ["failed:arrange"] * 3
    assert calls and all(c.error for c in calls) and {c.module for c in calls} == set(modules)
    assert all(c.latency_s > 0 for c in calls), "failed calls keep the seconds they took"
    assert not (out / "metrics.json").exists(), "a stopped run is not a finished one"
    if reply.hang:
        assert all(c.latency_s >= 0.45 for c in calls)  # --timeout 0.5, --retries 0
    if reply.text and len(reply.text) > 100_000:  # the huge reply: cut before it is stored or re-sent
        assert all(len(c.response) <= 32_768 for c in calls)
        assert max(len(json.dumps(b)) for b in bodies) < 3 * 32_768 + 80_000  # 2 re-asks quote it, plus images
        with CachedChatModel(None, out, mode="replay") as cache:
            assert len(cache) == len(calls)


def test_an_unreachable_server_stops_the_run_with_exit_code_1(tmp_path: Path):
    out = tmp_path / "run"
    url = f"http://127.0.0.1:{free_port()}/v1"
    result = fast_model_run(url, out, "--max-failed-cycles", "2")
    assert result.exit_code == 1, result.output
    stopped = one_line(result.output, "run stopped:")
    assert "produced nothing usable in 2 cycles in a row" in stopped and "is unreachable" in stopped
    assert len(store_of(out)["steps"]) == 2


def test_a_reply_naming_ghost_objects_stops_the_run_naming_the_explorer(tmp_path: Path):
    ghost = Reply.ghost_objects()

    def answer(body: dict):
        return graph_reply(body) if "expert image analyzer" in prompt_of(body) else ghost

    out = tmp_path / "run"
    with FakeOpenAIServer(answer) as server:
        result = fast_model_run(server.url, out)
    assert result.exit_code == 1, result.output
    stopped = one_line(result.output, "run stopped:")
    assert "the explorer produced nothing usable in 3 cycles in a row" in stopped and "describer" not in stopped
    run = store_of(out)
    explorer = [c for c in run["calls"] if c.module == "explorer"]
    assert explorer and all("purple dragon" in c.response and c.error for c in explorer)
    assert all(not c.error for c in run["calls"] if c.module == "describer")


@pytest.mark.slow
def test_retries_and_retry_after_are_honoured_and_the_run_goes_on(tmp_path: Path):
    """429 with Retry-After once per request, then an answer: --retries 1 absorbs it and the run finishes."""
    answered: dict[str, int] = {}

    def answer(body: dict):
        key = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()
        answered[key] = answered.get(key, 0) + 1
        if answered[key] == 1:
            return Reply.rate_limited(0.05)
        return graph_reply(body) if "expert image analyzer" in prompt_of(body) else "no plan"

    out = tmp_path / "run"
    with FakeOpenAIServer(answer) as server:
        result = invoke("explore", "--model", f"openai-compat:fake@{server.url}", "--steps", "2", "--out", str(out),
                        "--no-frames", "--retries", "1", "--max-failed-cycles", "5")  # fmt: skip
    assert result.exit_code == 0, result.output
    done = one_line(result.output, "done:")
    assert "2 interactions" in done and "model: " in done and "fallback cycles" in done
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["model_calls"] > 0 and metrics["model_fallback_cycles"] == 2  # the explorer never planned
    assert metrics["failed_model_calls"] == sum(1 for c in store_of(out)["calls"] if c.error)
    describer = [c for c in store_of(out)["calls"] if c.module == "describer"]
    assert describer and all(not c.error and c.latency_s >= 0.05 for c in describer)  # the wait is in its latency


def test_the_report_shows_model_failures(tmp_path: Path):
    out = tmp_path / "run"
    with FakeOpenAIServer(default=Reply.error(500)) as server:
        assert fast_model_run(server.url, out).exit_code == 1
    result = invoke("report", str(out))
    assert result.exit_code == 0, result.output
    page = (out / "report.html").read_text()
    assert "failed model calls" in page and "fallback cycles (no usable plan)" in page


def test_a_replay_miss_stops_before_the_fallback_is_recorded(tmp_path: Path):
    recorded = tmp_path / "recorded"
    with FakeOpenAIServer(graph_reply) as server:  # describes, never plans: the fallback runs
        config = config_for("ive", steps=2, model=f"openai-compat:fake@{server.url}", save_frames=False,
                            max_failed_cycles=10)  # fmt: skip
        explore(config, recorded)
    out = tmp_path / "replayed"
    result = invoke("explore", "--model", f"replay:{recorded}", "--seed", "1", "--steps", "2", "--out", str(out),
                    "--no-frames")  # fmt: skip
    assert result.exit_code == 1, result.output
    assert "the replay diverged from its recording (replay miss" in one_line(result.output, "run stopped:")
    run = store_of(out)
    assert run["steps"] == [], "the fallback's interaction must not be written"
    assert [c.get("source") for c in run["cycles"]] == ["replay diverged"]
    assert run["calls"] and all(c.error.startswith("model error: replay miss") for c in run["calls"])
    assert all(c.step is None for c in run["calls"]), "no interaction holds them"


# --- 3, 4. bad input: one line, exit code 2, nothing created --------------------------------------------------


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--steps", "1e20"], "steps must be between 1 and 1,000,000, got 1e20"),
        (["--steps", "1000000000"], "steps must be between 1 and 1,000,000, got 1,000,000,000"),
        (["--steps", "ten"], "--steps must be a whole number, got 'ten'"),
        (["--episode-length", "2.5"], "--episode-length must be a whole number, got '2.5'"),
        (["--tau", "nan"], "tau must be a finite number, got nan"),
        (["--tau", "inf"], "tau must be a finite number, got inf"),
        (["--timeout", "nan"], "model_timeout must be a finite number, got nan"),
        (["--retries", "-1"], "model_retries must be between 0 and 20, got -1"),
        (["--max-failed-cycles", "0"], "max_failed_cycles must be between 1 and 1,000, got 0"),
        (["--agent", "sac-rnd", "--timeout", "5"], "--timeout does not apply to the method 'sac-rnd'"),
    ],
)
def test_bad_numbers_are_one_line_errors_that_create_nothing(tmp_path: Path, args, message):
    out = tmp_path / "run"
    result = invoke("explore", "--out", str(out), *args)
    assert result.exit_code == 2, result.output
    assert message in one_line(result.output, "error:")
    assert "Traceback" not in result.output and not out.exists()


def test_a_run_directory_that_cannot_be_one_is_a_one_line_error(tmp_path: Path):
    a_file = tmp_path / "notes.txt"
    a_file.write_text("not a run")
    cases = [
        (str(a_file), "is a file, not a directory"),
        (str(a_file / "run"), f"lies under {a_file}, which is a file"),
        ("/proc/ive-run", "is under /proc, a kernel filesystem"),
        ("/sys/ive-run", "is under /sys, a kernel filesystem"),
        ("", "--out must name a directory, got ''"),
        ("   ", "--out must name a directory"),
    ]
    for out, message in cases:
        result = invoke("explore", "--steps", "1", "--no-frames", "--out", out)
        assert result.exit_code == 2, (out, result.output)
        assert message in one_line(result.output, "error:"), out
        assert "Traceback" not in result.output
    assert not (Path.cwd() / "run.sqlite").exists(), "--out '' must not write into the current directory"
    assert a_file.read_text() == "not a run"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
def test_a_read_only_parent_is_a_one_line_error(tmp_path: Path):
    parent = tmp_path / "locked"
    parent.mkdir()
    parent.chmod(0o555)
    try:
        result = invoke("explore", "--steps", "1", "--out", str(parent / "run"))
    finally:
        parent.chmod(0o755)
    assert result.exit_code == 2 and "is read-only for this user" in one_line(result.output, "error:")


def test_a_parent_this_user_cannot_write_is_a_one_line_error_for_root_too(tmp_path: Path, monkeypatch):
    parent = tmp_path / "shared"
    parent.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda path, mode: Path(path) != parent and real_access(path, mode))
    result = invoke("explore", "--steps", "1", "--out", str(parent / "run"))
    assert result.exit_code == 2 and f"{parent} is read-only for this user" in one_line(result.output, "error:")
    assert not (parent / "run").exists()


def test_a_model_that_cannot_be_set_up_is_refused_before_anything_is_created(tmp_path: Path, monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    monkeypatch.delenv("OPENAI_BASE_URL", raising=False)
    out = tmp_path / "run"
    cases = [
        ("gpt-4o", "there is no API key: set OPENAI_API_KEY"),
        ("openai:gpt-4o-mini", "there is no API key"),
        (f"replay:{tmp_path / 'nowhere'}", "no recorded model calls to replay at"),
        ("llamacpp:/nowhere/model.gguf", "llama-cpp-python" if _no_llama_cpp() else "no GGUF model file at"),
        ("bogus:model", "unknown model backend 'bogus'"),
        ("openai-compat:model", "needs a server URL"),
    ]
    for spec, message in cases:
        result = invoke("explore", "--model", spec, "--steps", "2", "--out", str(out))
        assert result.exit_code == 2, (spec, result.output)
        assert message in one_line(result.output, "error:"), spec
        assert not out.exists(), f"{spec}: a refused model must leave no stub run behind"
    assert invoke("explore", "--steps", "1", "--no-frames", "--out", str(out)).exit_code == 0  # --out is still free


def _no_llama_cpp() -> bool:
    import importlib.util

    return importlib.util.find_spec("llama_cpp") is None


def test_resume_checks_the_model_before_it_touches_the_run(tmp_path: Path, monkeypatch):
    out = tmp_path / "run"
    explore(config_for("ive", steps=1, save_frames=False), out)
    config = json.loads((out / "config.json").read_text())
    config["agent"]["model"] = "gpt-4o"
    (out / "config.json").write_text(json.dumps(config))
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    monkeypatch.delenv("OPENAI_BASE_URL", raising=False)
    result = invoke("explore", "--resume", str(out))
    assert result.exit_code == 2 and "no API key" in one_line(result.output, "error:")


# --- 7. damaged stores are reported, never restarted or traced back ----------------------------------------------


def _damaged(tmp_path: Path, kind: str) -> Path:
    out = tmp_path / kind
    explore(config_for("ive", steps=2, save_frames=False), out)
    store = out / "run.sqlite"
    for suffix in ("-wal", "-shm"):
        Path(f"{store}{suffix}").unlink(missing_ok=True)
    if kind == "empty":
        store.write_bytes(b"")
    elif kind == "garbage":
        store.write_bytes(b"this is not a database " * 200)
    elif kind == "no-steps":
        with sqlite3.connect(store) as db:
            db.execute("DROP TABLE steps")
    (out / "metrics.json").unlink()
    return out


@pytest.mark.parametrize(
    ("kind", "message"),
    [
        ("empty", "is empty (0 bytes): the run store is damaged"),
        ("garbage", "is not a readable run store: file is not a database"),
        ("no-steps", "is damaged: it lacks the run store's steps table"),
    ],
)
def test_a_damaged_store_is_reported_by_resume_report_and_runs_steps(tmp_path: Path, kind, message):
    out = _damaged(tmp_path, kind)
    size = (out / "run.sqlite").stat().st_size
    for args in (["explore", "--resume", str(out)], ["report", str(out)], ["runs", "steps", str(out)]):
        result = invoke(*args)
        assert result.exit_code == 2, (args, result.output)
        assert message in one_line(result.output, "error:"), args
        assert "Traceback" not in result.output
    assert (out / "run.sqlite").stat().st_size == size, "a damaged store is left as it was, not restarted"
    if kind != "no-steps":
        assert not (out / "report.html").exists()


# --- 5. one process per run directory ------------------------------------------------------------------------------


def test_a_second_process_on_a_run_directory_is_refused_naming_the_first(tmp_path: Path):
    out = tmp_path / "run"
    explore(config_for("ive", steps=2, save_frames=True), out)
    frames = {p.name: p.stat().st_mtime_ns for p in (out / "frames").iterdir()}
    with RunLock(out):  # another process, as far as the lock goes: flock is per open file
        resumed = invoke("explore", "--resume", str(out))
        again = invoke("explore", "--steps", "2", "--out", str(out))
    assert resumed.exit_code == 2, resumed.output
    line = one_line(resumed.output, "error:")
    assert f"is in use by another process (pid {os.getpid()}" in line and "since" in line
    assert again.exit_code == 2 and "already holds a run" in one_line(again.output, "error:")
    assert {p.name: p.stat().st_mtime_ns for p in (out / "frames").iterdir()} == frames
    assert len(store_of(out)["steps"]) == 2
    assert (out / LOCK_FILE).read_text() == ""  # released: nobody holds it now
    assert invoke("explore", "--resume", str(out)).exit_code == 0


def test_a_new_run_cannot_start_in_a_directory_another_process_holds(tmp_path: Path):
    out = tmp_path / "run"
    out.mkdir()
    with RunLock(out):
        result = invoke("explore", "--steps", "1", "--out", str(out))
    assert result.exit_code == 2 and "in use by another process" in one_line(result.output, "error:")
    assert not (out / "run.sqlite").exists() and not (out / "config.json").exists()


# --- 6. the model client --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_timeout_and_retries_reach_the_backend(tmp_path: Path):
    out = tmp_path / "run"
    with FakeOpenAIServer(default=Reply.error(503)) as server:
        result = fast_model_run(server.url, out, "--retries", "2", "--max-failed-cycles", "1")
        requests = len(server.bodies)
    assert result.exit_code == 1
    calls = store_of(out)["calls"]
    assert requests == 3 * len(calls), "each call is tried 1 + --retries times"
    assert "after 3 attempts" in calls[0].error
    config = json.loads((out / "config.json").read_text())["agent"]
    assert (config["model_timeout"], config["model_retries"], config["max_failed_cycles"]) == (0.5, 2, 1)


def test_the_cache_resumes_a_recording_without_the_calls_the_store_never_kept(tmp_path: Path):
    class Echo:
        name = "echo"

        def complete(self, request: ChatRequest) -> Completion:
            return Completion(text=request.messages[-1].text.upper(), model="echo")

    def ask(text: str) -> ChatRequest:
        return ChatRequest((Message("user", text),))

    with CachedChatModel(Echo(), tmp_path, mode="record") as cache:
        for text in ("a", "b", "a", "c"):
            cache.complete(ask(text))
        assert cache.resume_after(2) == 2 and len(cache) == 2  # "a" again and "c" were never stored
        cache.complete(ask("a"))
    with CachedChatModel(None, tmp_path / CACHE_FILENAME, mode="replay") as replay:
        assert replay.resume_after(2) == 2  # "a" and "b" replayed already by the interrupted process
        assert replay.complete(ask("a")).text == "A"  # the second recording of "a", the one the run used next
        assert len(replay) == 3
