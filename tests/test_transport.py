"""The model transport holds against hostile servers (issue 22, "Model transport").

`--timeout` bounds a request from connect to last byte, so a server trickling one byte at a time (in
its body, or in its status line and headers) is cut off at the deadline; a body is capped as it is
read and inflated, so a reply of many megabytes or a gzip bomb fails the call holding at most the cap;
and a chat completion of the wrong shape (``message`` a list or a number, ``content`` an object, token
counts that are negative, fractional, strings or ``1e300``) is a failed call quoting what came, never
a traceback, while unusual but well-formed ones (extra fields, no usage) keep working. Against
`ive.testing.FakeOpenAIServer` on 127.0.0.1, with short timeouts and small caps.
"""

from __future__ import annotations

import gzip
import json
import time
import tracemalloc
import zlib
from dataclasses import replace
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ive.cli import app
from ive.models import ChatRequest, Message, ModelError, OpenAIChatModel, Usage
from ive.models.accounting import MAX_TOKEN_COUNT, usage_of
from ive.models.openai_compat import MAX_REPLY_BYTES
from ive.runs.store import RunStore
from ive.testing import FakeOpenAIServer, Reply
from ive.testing.server import ODD_BUT_USABLE, WRONG_SHAPES

runner = CliRunner()


def model_at(url: str, **options) -> OpenAIChatModel:
    options.setdefault("backoff_s", 0.0)
    options.setdefault("timeout", 5.0)
    options.setdefault("max_retries", 0)
    return OpenAIChatModel("test-model", base_url=url, **options)


def ask() -> ChatRequest:
    return ChatRequest((Message("user", "Describe the scene."),), module="describer")


def failure_of(model: OpenAIChatModel) -> ModelError:
    with pytest.raises(ModelError) as caught:
        model.complete(ask())
    return caught.value


def peak_bytes_of(call) -> int:
    """The most memory Python held at once while `call()` ran (the server's thread included)."""
    tracemalloc.start()
    try:
        call()
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return peak


def run_against(server: FakeOpenAIServer, out: Path, *extra: str):
    """`ive explore` of 5 interactions at `server`, no retries, stopping after one failed cycle."""
    return runner.invoke(app, ["explore", "--model", f"openai-compat:fake@{server.url}", "--steps", "5",
                               "--out", str(out), "--no-frames", "--retries", "0", "--max-failed-cycles", "1",
                               *extra])  # fmt: skip


def stopped_line(output: str) -> str:
    lines = [line for line in output.splitlines() if line.startswith("run stopped:")]
    assert len(lines) == 1, output
    return lines[0]


def calls_of(out: Path) -> list:
    with RunStore.open(out / "run.sqlite") as store:
        return list(store.model_calls())


# --- a deadline for the whole request ---------------------------------------------------------------------------


@pytest.mark.parametrize("headers", [False, True], ids=["body", "status-line-and-headers"])
def test_a_server_that_trickles_its_reply_is_cut_off_at_the_timeout(fake_server, headers):
    fake_server.script("warm-up", Reply.drip(every_s=0.1, headers=headers, for_s=5.0))  # 5 s: a per-read timeout waits
    model = model_at(fake_server.url, timeout=1.0)
    model.complete(ask())  # the SDK's first call imports what it needs: not the server's time
    error = failure_of(model)
    assert "timed out" in str(error) and "no complete reply within 1 s" in str(error)
    assert 0.95 <= error.latency_s < 3.0  # type: ignore[attr-defined]  # well short of the drip's 5 s, even under load


def test_each_attempt_gets_the_whole_timeout_and_a_trickle_is_retried_like_a_hang(fake_server):
    fake_server.script("warm-up", Reply.drip(every_s=0.1, for_s=5.0), "in time")
    model = model_at(fake_server.url, timeout=1.0, max_retries=1)
    model.complete(ask())
    started = time.monotonic()
    completion = model.complete(ask())
    assert completion.text == "in time" and len(fake_server.bodies) == 3
    assert time.monotonic() - started < 3.5  # the first attempt cut at 1 s, not after the drip's 5 s


@pytest.mark.slow
def test_a_kept_alive_connection_is_reused_and_never_cut_once_its_call_is_done():
    with FakeOpenAIServer(default="ok", keep_alive=True) as server:
        model = model_at(server.url, timeout=1.0)
        for _ in range(3):
            assert model.complete(ask()).text == "ok"
            time.sleep(1.05)  # past each call's deadline: nothing may shut the pooled connection then
        assert len(server.peers) == 3 and len(set(server.peers)) == 1, server.peers


def test_a_trickle_on_a_kept_alive_connection_is_cut_off_too():
    with FakeOpenAIServer(["warm-up", Reply.drip(every_s=0.1, for_s=5.0)], keep_alive=True) as server:
        model = model_at(server.url, timeout=1.0)
        model.complete(ask())
        error = failure_of(model)
        assert server.peers[0] == server.peers[1], "the second request went out on the first one's connection"
    assert "timed out" in str(error) and error.latency_s < 3.0  # type: ignore[attr-defined]


@pytest.mark.slow
def test_a_trickling_server_stops_the_run_with_exit_code_1(tmp_path: Path):
    out = tmp_path / "run"
    with FakeOpenAIServer(default=Reply.drip(every_s=0.25, for_s=4.0)) as server:
        result = run_against(server, out, "--timeout", "1")
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    stopped = stopped_line(result.output)
    assert "produced nothing usable in 1 cycle" in stopped and "timed out" in stopped
    calls = calls_of(out)
    assert calls and all("timed out" in c.error for c in calls)
    assert all(0.9 <= c.latency_s < 2.5 for c in calls), [c.latency_s for c in calls]  # not the drip's 4 s


# --- a cap on the body, while it is read ------------------------------------------------------------------------


def test_a_reply_of_many_megabytes_fails_the_call_holding_no_more_than_the_cap(fake_server):
    fake_server.script(Reply.flood(20_000_000, declared=False))  # no length to refuse it by: it is counted
    model = model_at(fake_server.url, max_retries=3)
    errors: list[ModelError] = []
    peak = peak_bytes_of(lambda: errors.append(failure_of(model)))
    assert f"sent a reply of more than {MAX_REPLY_BYTES:,} bytes (HTTP 200)" in str(errors[0])
    assert peak < 8 * MAX_REPLY_BYTES, f"{peak:,} bytes held at once"
    assert len(fake_server.bodies) == 1, "an oversized reply is not a transient failure"


def test_a_reply_announced_larger_than_the_cap_is_refused_before_it_is_read(fake_server):
    fake_server.script(Reply.flood(200_000))
    error = failure_of(model_at(fake_server.url, max_reply_bytes=100_000))
    assert "announced a reply of 200," in str(error) and "over the 100,000-byte cap" in str(error)


def test_a_gzip_bomb_fails_the_call_as_it_inflates(fake_server):
    bomb = Reply.gzip_bomb(20_000_000)  # about 20 KB on the wire
    fake_server.script(bomb, replace(bomb, status=500))  # an error body is capped too
    model = model_at(fake_server.url)
    errors: list[ModelError] = []
    peak = peak_bytes_of(lambda: errors.append(failure_of(model)))
    errors.append(failure_of(model))
    for error, status in zip(errors, ("HTTP 200", "HTTP 500"), strict=True):
        assert f"more than {MAX_REPLY_BYTES:,} bytes ({status}, gzip-encoded)" in str(error)
    assert peak < 8 * MAX_REPLY_BYTES, f"{peak:,} bytes held at once"


def test_a_body_in_an_encoding_never_asked_for_is_refused(fake_server):
    completion = {"choices": [{"message": {"content": "a reply"}, "finish_reason": "stop"}]}
    fake_server.script(Reply(body=json.dumps(completion).encode(), headers={"content-encoding": "br"}))
    error = failure_of(model_at(fake_server.url))
    assert (
        "sent a body in Content-Encoding 'br' (HTTP 200) for model 'test-model': ive asks for gzip or deflate only"
        in str(error)
    )
    assert fake_server.headers[0]["accept-encoding"] == "gzip, deflate"


@pytest.mark.parametrize(
    "squeeze",
    [gzip.compress, zlib.compress, lambda data: zlib.compress(data)[2:-4]],
    ids=["gzip", "deflate", "raw-deflate"],
)
def test_compressed_replies_under_the_cap_are_read(fake_server, squeeze):
    encoding = "gzip" if squeeze is gzip.compress else "deflate"
    completion = {"choices": [{"message": {"content": "a reply " * 1000}, "finish_reason": "stop"}]}
    fake_server.script(Reply(body=squeeze(json.dumps(completion).encode()), headers={"content-encoding": encoding}))
    assert model_at(fake_server.url).complete(ask()).text == "a reply " * 1000


def test_a_gzip_bomb_stops_the_run_with_exit_code_1(tmp_path: Path):
    out = tmp_path / "run"
    with FakeOpenAIServer(default=Reply.gzip_bomb(20_000_000)) as server:
        result = run_against(server, out)
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    assert f"more than {MAX_REPLY_BYTES:,} bytes (HTTP 200, gzip-encoded)" in stopped_line(result.output)
    calls = calls_of(out)
    assert calls and all("gzip-encoded" in c.error and c.response == "" and c.latency_s > 0 for c in calls)


def test_the_body_cap_must_be_positive():
    with pytest.raises(ValueError, match="max_reply_bytes must be at least 1, got 0"):
        OpenAIChatModel("m", base_url="http://127.0.0.1:9/v1", max_reply_bytes=0)


# --- replies of the wrong shape ---------------------------------------------------------------------------------

COMPLAINTS = {
    "message-list": 'choices[0].message is a list, ["assistant", "a reply"], expected an object',
    "message-number": "choices[0].message is a number, 42, expected an object",
    "message-missing": "choices[0].message is missing, expected an object",
    "content-object": 'choices[0].message.content is an object, {"text": "a reply"}, expected a string',
    "content-number": "choices[0].message.content is a number, 7, expected a string",
    "choices-object": "choices is an object, ",
    "choice-string": 'choices[0] is a string, "a reply", expected an object',
    "finish-reason-number": "choices[0].finish_reason is a number, 1, expected a string",
    "model-object": 'model is an object, {"id": "m"}, expected a string',
    "usage-list": "usage is [11, 3], expected an object of token counts",
    "usage-negative": f"usage.prompt_tokens is -5, expected a whole number of tokens from 0 to {MAX_TOKEN_COUNT:,}",
    "usage-float": "usage.completion_tokens is 2.5, expected a whole number",
    "usage-string": 'usage.prompt_tokens is "11", expected a whole number',
    "usage-1e300": "usage.prompt_tokens is 1e+300, expected a whole number",
    "usage-huge-int": "usage.completion_tokens is 1000000000000000000000000000000, expected a whole number",
    "usage-boolean": "usage.prompt_tokens is true, expected a whole number",
    "cached-tokens-negative": "usage.prompt_tokens_details.cached_tokens is -1, expected a whole number",
}


def test_every_wrong_shape_has_its_complaint():
    assert set(COMPLAINTS) == set(WRONG_SHAPES)


@pytest.mark.parametrize("shape", sorted(WRONG_SHAPES))
def test_a_reply_of_the_wrong_shape_is_a_model_error_quoting_it(fake_server, shape):
    fake_server.script(WRONG_SHAPES[shape])
    error = failure_of(model_at(fake_server.url, max_retries=3))
    assert "sent a chat completion of the wrong shape for model 'test-model': " in str(error)
    assert COMPLAINTS[shape] in str(error)
    assert error.latency_s > 0  # type: ignore[attr-defined]
    assert len(fake_server.bodies) == 1, "a malformed reply is not a transient failure"


@pytest.mark.parametrize("shape", sorted(ODD_BUT_USABLE))
def test_unusual_but_well_formed_replies_keep_working(fake_server, shape):
    fake_server.script(ODD_BUT_USABLE[shape])
    completion = model_at(fake_server.url).complete(ask())
    assert completion.text == ("" if shape == "content-missing" else "a reply")
    assert completion.model == "test-model"
    assert completion.finish_reason == ("" if shape == "finish-reason-missing" else "stop")
    assert completion.usage == (Usage() if shape.startswith("usage-") else Usage(11, 3))


@pytest.mark.parametrize("shape", ["usage-1e300", "message-list"])
def test_a_reply_of_the_wrong_shape_stops_the_run_in_one_line_never_a_traceback(tmp_path: Path, shape):
    out = tmp_path / "run"
    with FakeOpenAIServer(default=WRONG_SHAPES[shape]) as server:
        result = run_against(server, out)
    assert result.exit_code == 1, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    assert "Traceback" not in result.output
    assert COMPLAINTS[shape] in stopped_line(result.output)
    calls = calls_of(out)
    assert calls and all(COMPLAINTS[shape] in c.error for c in calls)
    assert all(c.prompt_tokens == 0 and c.completion_tokens == 0 for c in calls)


def test_usage_counts_that_are_no_token_counts_are_refused_naming_the_field():
    assert usage_of(None) == Usage()
    assert usage_of({"prompt_tokens": 5, "prompt_tokens_details": {"cached_tokens": 2}, "extra": 1}) == Usage(5, 0, 2)
    assert usage_of({"prompt_tokens": MAX_TOKEN_COUNT}).prompt_tokens == MAX_TOKEN_COUNT
    for usage, field in [
        ({"prompt_tokens": MAX_TOKEN_COUNT + 1}, "usage.prompt_tokens"),
        ({"completion_tokens": float("nan")}, "usage.completion_tokens"),
        ({"prompt_tokens_details": "none"}, "usage.prompt_tokens_details"),
        ("11 tokens", "usage"),
    ]:
        with pytest.raises(ValueError, match=rf"^{field.replace('.', '[.]')} is "):
            usage_of(usage)
