"""Model backends: cache keys, record/replay, bounded retries over a real loopback HTTP server, specs,
accounting and grammars. No test here reaches beyond 127.0.0.1."""

from __future__ import annotations

import base64
import hashlib
import io
import json
import re
import sys
from dataclasses import dataclass, replace

import pytest
from PIL import Image

from ive.agent.conversation import Conversation
from ive.agent.grammar import (
    PAPER_SKILL_FORMS,
    SkillForm,
    describer_grammar,
    explorer_grammar,
    skill_forms_of,
    skill_grammar,
    verifier_grammar,
)
from ive.agent.parsing import ReplyParseError
from ive.agent.types import ModuleFailed
from ive.models import (
    BackendSpec,
    CachedChatModel,
    CallLog,
    CallTotals,
    ChatModel,
    ChatRequest,
    Completion,
    ImagePart,
    LlamaCppChatModel,
    Message,
    ModelCallRecord,
    ModelError,
    ModelSpecError,
    OpenAIChatModel,
    ReplayMissError,
    Usage,
    accepts_grammar,
    default_spec,
    estimate_cost,
    from_spec,
    parse_spec,
    request_key,
    specs,
)
from ive.models.cache import CACHE_FILENAME
from ive.models.specs import Backend, backends, build_openai_compatible, register_backend, spec_help
from ive.testing import Reply, ScriptedChatModel, free_port
from ive.tools import DEFAULT_TOOLS, parse_skills

# --- requests to the shared loopback server (`fake_server`, an ive.testing.FakeOpenAIServer) ------


def local_model(url: str, **options) -> OpenAIChatModel:
    options.setdefault("backoff_s", 0.0)
    options.setdefault("timeout", 5.0)
    return OpenAIChatModel("test-model", base_url=url, **options)


def png(color: tuple[int, int, int]) -> bytes:
    buffer = io.BytesIO()
    Image.new("RGB", (4, 4), color).save(buffer, format="PNG")
    return buffer.getvalue()


def request(text: str = "Propose a novel scene.", module: str = "explorer", **fields) -> ChatRequest:
    messages = (
        Message("system", "You are an expert spatial planner."),
        Message("user", text, (ImagePart(png((255, 0, 0)), "top view"), ImagePart(png((0, 0, 255)), "front view"))),
    )
    return ChatRequest(messages=messages, module=module, **fields)


ERROR_500 = Reply.error(500, "server overloaded", "server_error")
ERROR_429 = Reply.rate_limited(retry_after=None, message="rate limited")


# --- cache keys -----------------------------------------------------------------------------------


def test_cache_key_is_stable_across_runs():
    # Pinned: a change here invalidates every recording; bump cache.KEY_VERSION when it is meant.
    plain = ChatRequest(messages=(Message("user", "hello"),), temperature=0.0, max_tokens=16)
    assert request_key(plain, "gpt-4o") == request_key(replace(plain), "gpt-4o")
    canonical = (
        '{"grammar":null,"max_tokens":16,"messages":[{"images":[],"role":"user","text":"hello"}],'
        '"model":"gpt-4o","temperature":0.0,"v":1}'
    )
    assert request_key(plain, "gpt-4o") == hashlib.sha256(canonical.encode()).hexdigest()


def test_cache_key_changes_with_every_field_but_the_module():
    base = request(temperature=0.2, max_tokens=256, grammar='root ::= "x"')
    user = base.messages[1]
    variants = {
        "model": (base, "gpt-4o-mini"),
        "text": (replace(base, messages=(base.messages[0], replace(user, text=user.text + "!"))), "gpt-4o"),
        "role": (replace(base, messages=(replace(base.messages[0], role="user"), user)), "gpt-4o"),
        "image bytes": (
            replace(base, messages=(base.messages[0], replace(user, images=(ImagePart(png((0, 255, 0)), "top view"),
                                                                             user.images[1])))),
            "gpt-4o",
        ),
        "image label": (
            replace(base, messages=(base.messages[0], replace(user, images=(replace(user.images[0], label="top"),
                                                                             user.images[1])))),
            "gpt-4o",
        ),
        "image order": (replace(base, messages=(base.messages[0], replace(user, images=user.images[::-1]))), "gpt-4o"),
        "extra turn": (replace(base, messages=(*base.messages, Message("assistant", ""))), "gpt-4o"),
        "temperature": (replace(base, temperature=0.3), "gpt-4o"),
        "max_tokens": (replace(base, max_tokens=257), "gpt-4o"),
        "grammar": (replace(base, grammar=None), "gpt-4o"),
    }  # fmt: skip
    reference = request_key(base, "gpt-4o")
    keys = {what: request_key(variant, model) for what, (variant, model) in variants.items()}
    assert all(key != reference for key in keys.values()), keys
    assert len(set(keys.values())) == len(keys)
    assert request_key(replace(base, module="verifier"), "gpt-4o") == reference
    assert request_key(replace(base, temperature=0), "gpt-4o") == request_key(replace(base, temperature=0.0), "gpt-4o")


# --- record / replay ------------------------------------------------------------------------------


def test_recorded_calls_replay_to_the_same_completions_with_no_network(fake_server, tmp_path):
    fake_server.script(*(Reply(f"reply {i}", prompt_tokens=10 + i) for i in range(3)))
    requests = [request(f"step {i}: propose a novel scene") for i in range(3)]
    recorder = CachedChatModel(local_model(fake_server.url), tmp_path, mode="record")
    recorded = [recorder.complete(r) for r in requests]
    recorder.close()
    assert [c.text for c in recorded] == ["reply 0", "reply 1", "reply 2"]
    assert not any(c.cached for c in recorded)
    assert (tmp_path / CACHE_FILENAME).is_file()

    replayer = CachedChatModel(None, tmp_path, mode="replay")  # no backend at all: nothing to reach
    assert replayer.name == "test-model"
    replayed = [replayer.complete(r) for r in requests]
    assert [c.text for c in replayed] == [c.text for c in recorded]
    assert [c.usage for c in replayed] == [c.usage for c in recorded]
    assert [c.model for c in replayed] == ["test-model"] * 3
    assert all(c.cached for c in replayed)
    assert len(fake_server.bodies) == 3  # replay sent nothing


def test_repeated_request_replays_its_recordings_in_order(fake_server, tmp_path):
    fake_server.script("first", "second")
    same = request("the very same prompt", temperature=0.7)
    recorder = CachedChatModel(local_model(fake_server.url), tmp_path / "calls.sqlite", mode="record")
    assert [recorder.complete(same).text for _ in range(2)] == ["first", "second"]
    replayer = from_spec(f"replay:{tmp_path / 'calls.sqlite'}")
    assert [replayer.complete(same).text for _ in range(3)] == ["first", "second", "second"]


def test_a_resumed_recording_appends_to_what_was_recorded(fake_server, tmp_path):
    same = request("the very same prompt", temperature=0.7)
    for text in ("before the interruption", "after resuming"):  # two sessions on one file, as `--resume` does
        fake_server.script(text)
        with CachedChatModel(local_model(fake_server.url), tmp_path, mode="record") as recorder:
            assert recorder.complete(same).text == text
    with CachedChatModel(None, tmp_path, mode="replay") as replayer:
        assert len(replayer) == 2
        assert [replayer.complete(same).text for _ in range(2)] == ["before the interruption", "after resuming"]


def test_replay_miss_names_the_request(fake_server, tmp_path):
    fake_server.script("ok")
    CachedChatModel(local_model(fake_server.url), tmp_path, mode="record").complete(request("recorded prompt"))
    replayer = CachedChatModel(None, tmp_path, mode="replay")
    unseen = request("Where should the green cup go next, given the history?", module="verifier")
    with pytest.raises(ReplayMissError) as caught:
        replayer.complete(unseen)
    message = str(caught.value)
    assert "module verifier" in message
    assert request_key(unseen, "test-model")[:12] in message
    assert "Where should the green cup go next" in message
    assert caught.value.key == request_key(unseen, "test-model")
    assert isinstance(caught.value, ModelError)


def test_replay_of_a_missing_recording_is_a_model_error(tmp_path):
    with pytest.raises(ModelError, match="no recorded model calls"):
        from_spec(f"replay:{tmp_path / 'nothing.sqlite'}")


def test_cache_off_calls_through_and_stores_nothing(fake_server, tmp_path):
    fake_server.script("live")
    model = CachedChatModel(local_model(fake_server.url), tmp_path / "c.sqlite", mode="off")
    assert model.complete(request()).text == "live"
    assert not (tmp_path / "c.sqlite").exists()


def test_a_run_directory_gets_its_cache_file_and_a_sqlite_path_is_the_file(fake_server, tmp_path):
    fake_server.script("ok")
    run_dir = tmp_path / "runs" / "r1"  # does not exist yet: still a directory, never a file named r1
    with CachedChatModel(local_model(fake_server.url), run_dir, mode="record") as recorder:
        recorder.complete(request())
        assert recorder.path == run_dir / CACHE_FILENAME and len(recorder) == 1
    assert (run_dir / CACHE_FILENAME).is_file()
    with CachedChatModel(local_model(fake_server.url), tmp_path / "calls.sqlite", mode="record") as recorder:
        assert recorder.path == tmp_path / "calls.sqlite"
    assert from_spec(f"replay:{run_dir}").complete(request()).text == "ok"


def test_replay_reads_the_recording_and_never_writes_it(fake_server, tmp_path):
    fake_server.script("ok")
    with CachedChatModel(local_model(fake_server.url), tmp_path, mode="record") as recorder:
        recorder.complete(request())
    recording = (tmp_path / CACHE_FILENAME).read_bytes()
    with CachedChatModel(None, tmp_path, mode="replay") as replayer:
        replayer.complete(request())
        with pytest.raises(ReplayMissError):
            replayer.complete(request("never asked"))
    assert (tmp_path / CACHE_FILENAME).read_bytes() == recording


def test_replay_of_something_that_is_not_a_recording_says_so(tmp_path):
    (tmp_path / "notes.sqlite").write_text("not a database at all")
    with pytest.raises(ModelError, match="is not a model-call recording"):
        CachedChatModel(None, tmp_path / "notes.sqlite", mode="replay")
    with pytest.raises(ValueError, match="needs a model to call"):
        CachedChatModel(None, tmp_path, mode="record")
    with pytest.raises(ValueError, match="cache mode must be"):
        CachedChatModel(None, tmp_path, mode="replay-or-record")  # type: ignore[arg-type]


def test_a_failed_call_is_not_recorded(fake_server, tmp_path):
    fake_server.script(Reply.error(400, "bad request", "invalid_request_error"))
    with CachedChatModel(local_model(fake_server.url), tmp_path, mode="record") as recorder:
        with pytest.raises(ModelError, match="bad request"):
            recorder.complete(request())
        assert len(recorder) == 0


# --- the OpenAI-compatible transport --------------------------------------------------------------


def test_transient_server_errors_are_retried_then_answered(fake_server):
    fake_server.script(ERROR_500, ERROR_500, "third time lucky")
    waits: list[float] = []
    model = local_model(fake_server.url, max_retries=3, backoff_s=0.5, sleep=waits.append)
    completion = model.complete(request())
    assert completion.text == "third time lucky"
    assert completion.usage == Usage(11, 3)
    assert completion.model == "test-model"
    assert completion.latency_s > 0
    assert completion.finish_reason == "stop"
    assert len(fake_server.bodies) == 3  # exactly the three requests: the SDK's own retries are off
    assert waits == [0.5, 1.0]


def test_rate_limit_that_never_clears_ends_in_model_error_after_bounded_tries(fake_server):
    fake_server.script(ERROR_429)
    model = local_model(fake_server.url, max_retries=2)
    with pytest.raises(ModelError, match=r"after 3 attempts.*HTTP 429"):
        model.complete(request())
    assert len(fake_server.bodies) == 3


def test_bad_request_is_not_retried(fake_server):
    fake_server.script(Reply.error(400, "grammar is invalid", "invalid_request_error"))
    with pytest.raises(ModelError, match="grammar is invalid"):
        local_model(fake_server.url, max_retries=3).complete(request())
    assert len(fake_server.bodies) == 1


def test_refused_key_says_what_to_set(fake_server):
    fake_server.script(Reply.error(401, "Incorrect API key", "invalid_request_error"))
    with pytest.raises(ModelError, match="refused the API key"):
        local_model(fake_server.url).complete(request())


def test_unreachable_server_is_a_clear_bounded_error():
    port = free_port()  # a port nobody listens on
    waits: list[float] = []
    model = local_model(f"http://127.0.0.1:{port}/v1", max_retries=2, sleep=waits.append)
    with pytest.raises(ModelError, match=rf"127\.0\.0\.1:{port}/v1 is unreachable after 3 attempts.*start the server"):
        model.complete(request())
    assert len(waits) == 2


def test_a_timeout_is_retried_within_the_bound(fake_server):
    fake_server.script(Reply("too late", delay_s=1.0), "in time")
    waits: list[float] = []
    model = local_model(fake_server.url, timeout=0.3, max_retries=1, backoff_s=0.25, sleep=waits.append)
    assert model.complete(request()).text == "in time"
    assert waits == [0.25] and len(fake_server.bodies) == 2


def test_a_timeout_that_persists_is_a_clear_error(fake_server):
    fake_server.script(Reply("too late", delay_s=1.0))
    with pytest.raises(ModelError, match=r"timed out after 2 attempts"):
        local_model(fake_server.url, timeout=0.3, max_retries=1).complete(request())


def test_retry_after_is_honoured_up_to_the_cap(fake_server):
    fake_server.script(
        Reply.rate_limited(retry_after="0.75", message="rate limited"),
        Reply.rate_limited(retry_after="600", message="rate limited"),
        "ok",
    )
    waits: list[float] = []
    local_model(fake_server.url, max_retries=2, backoff_s=0.1, max_backoff_s=2.0, sleep=waits.append).complete(
        request()
    )
    assert waits == [0.75, 2.0]


def test_a_given_client_has_its_own_retries_switched_off(fake_server):
    import openai

    fake_server.script(ERROR_500)
    client = openai.OpenAI(api_key="sk-local", base_url=fake_server.url, max_retries=5)
    model = OpenAIChatModel("test-model", client=client, max_retries=1, backoff_s=0.0)
    with pytest.raises(ModelError, match="after 2 attempts"):
        model.complete(request())
    assert len(fake_server.bodies) == 2  # not 2 x 6


def test_openai_base_url_from_the_environment_is_used(monkeypatch, fake_server):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    monkeypatch.setenv("OPENAI_BASE_URL", fake_server.url)
    fake_server.script("from the env server")
    model = OpenAIChatModel("test-model", backoff_s=0.0)
    assert model.base_url == fake_server.url
    assert model.complete(request()).text == "from the env server"


@pytest.mark.parametrize(
    ("body", "complaint"),
    [
        (b'{"choices": [', "not chat-completion JSON"),
        (b'{"object": "list", "data": []}', "returned no choices"),
    ],
)
def test_a_reply_that_is_no_chat_completion_is_a_model_error(fake_server, body, complaint):
    fake_server.script(Reply(body=body))
    with pytest.raises(ModelError, match=complaint):
        local_model(fake_server.url, max_retries=3).complete(request())
    assert len(fake_server.bodies) == 1  # a broken reply is not a transient failure


def test_requests_are_checked_when_made():
    with pytest.raises(ValueError, match="at least one message"):
        ChatRequest(())
    with pytest.raises(ValueError, match="temperature"):
        ChatRequest((Message("user", "x"),), temperature=-0.1)
    with pytest.raises(ValueError, match="max_tokens"):
        ChatRequest((Message("user", "x"),), max_tokens=0)


def test_backends_say_whether_they_apply_grammars(fake_server, scripted_model, tmp_path):
    assert accepts_grammar(local_model(fake_server.url, grammar="gbnf"))
    assert not accepts_grammar(local_model(fake_server.url))
    assert not accepts_grammar(EchoModel("echo"))  # says nothing: taken to ignore grammars
    assert not accepts_grammar(scripted_model) and accepts_grammar(ScriptedChatModel(accepts_grammar=True))
    fake_server.script("x")
    with CachedChatModel(local_model(fake_server.url, grammar="gbnf"), tmp_path / "g.sqlite", mode="record") as cache:
        assert accepts_grammar(cache)
        cache.complete(request(grammar='root ::= "x"'))
    with CachedChatModel(local_model(fake_server.url), tmp_path / "plain.sqlite", mode="record") as cache:
        cache.complete(request())
    assert accepts_grammar(CachedChatModel(None, tmp_path / "g.sqlite", mode="replay"))  # as recorded
    assert not accepts_grammar(CachedChatModel(None, tmp_path / "plain.sqlite", mode="replay"))


def test_missing_openai_key_says_what_to_set(monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    with pytest.raises(ModelError, match="set OPENAI_API_KEY"):
        OpenAIChatModel("gpt-4o")
    with pytest.raises(ModelError, match="OPENAI_API_KEY"):
        from_spec("gpt-4o")


def test_local_server_needs_no_key(monkeypatch, fake_server):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    fake_server.script("fine")
    assert local_model(fake_server.url).complete(request()).text == "fine"


def test_images_go_out_as_base64_png_data_urls_after_the_text(fake_server):
    fake_server.script("seen")
    local_model(fake_server.url).complete(request("Describe the scene.", temperature=0.25, max_tokens=99))
    body = fake_server.bodies[0]
    assert body["model"] == "test-model"
    assert body["temperature"] == 0.25
    assert body["max_tokens"] == 99
    system, user = body["messages"]
    assert system == {"role": "system", "content": "You are an expert spatial planner."}
    kinds = [part["type"] for part in user["content"]]
    assert kinds == ["text", "text", "image_url", "text", "image_url"]
    assert user["content"][0]["text"] == "Describe the scene."
    url = user["content"][2]["image_url"]["url"]
    assert url.startswith("data:image/png;base64,")
    assert base64.b64decode(url.split(",", 1)[1]) == png((255, 0, 0))


@pytest.mark.parametrize(
    ("mode", "expected"),
    [
        ("gbnf", {"grammar": 'root ::= "x"'}),
        ("vllm", {"structured_outputs": {"grammar": 'root ::= "x"'}}),
        ("vllm-guided", {"guided_grammar": 'root ::= "x"'}),
        (None, {}),
    ],
)
def test_grammar_is_sent_the_way_the_server_takes_it(fake_server, mode, expected):
    fake_server.script("x")
    local_model(fake_server.url, grammar=mode).complete(request(grammar='root ::= "x"'))
    sent = {k: v for k, v in fake_server.bodies[0].items() if k in ("grammar", "structured_outputs", "guided_grammar")}
    assert sent == expected


def test_known_model_prices_give_a_cost_estimate(fake_server):
    assert estimate_cost("gpt-4o", Usage(1_000_000, 1_000_000)) == pytest.approx(12.50)
    assert estimate_cost("gpt-4o-mini-2024-07-18", Usage(1_000_000, 0)) == pytest.approx(0.15)
    assert estimate_cost("gpt-4o-2024-08-06", Usage(0, 1000)) == pytest.approx(0.01)
    assert estimate_cost("qwen2.5vl", Usage(10, 10)) is None
    fake_server.script(Reply("x", model="gpt-4o-2024-08-06", prompt_tokens=1000, completion_tokens=100))
    assert local_model(fake_server.url).complete(request()).cost_usd == pytest.approx(0.0035)


# --- specs ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("spec", "parsed"),
    [
        ("gpt-4o", BackendSpec("openai", "gpt-4o")),
        ("openai:gpt-4o-mini", BackendSpec("openai", "gpt-4o-mini")),
        ("ollama:qwen2.5vl", BackendSpec("ollama", "qwen2.5vl", "http://127.0.0.1:11434/v1")),
        ("ollama:qwen2.5vl:7b@http://10.0.0.2:11434/v1/", BackendSpec("ollama", "qwen2.5vl:7b", "http://10.0.0.2:11434/v1")),
        ("vllm:Qwen/Qwen2.5-VL-7B-Instruct", BackendSpec("vllm", "Qwen/Qwen2.5-VL-7B-Instruct", "http://127.0.0.1:8000/v1")),
        ("vllm:m@http://gpu:9000/v1", BackendSpec("vllm", "m", "http://gpu:9000/v1")),
        ("openai-compat:my-model@https://api.example.com/v1", BackendSpec("openai-compat", "my-model", "https://api.example.com/v1")),
        ("llama-server:gemma", BackendSpec("llama-server", "gemma", "http://127.0.0.1:8080/v1")),
        ("llamacpp:/models/gemma.gguf", BackendSpec("llamacpp", "/models/gemma.gguf")),
        ("/models/gemma.gguf", BackendSpec("llamacpp", "/models/gemma.gguf")),
        ("replay:runs/2024-01-01", BackendSpec("replay", "runs/2024-01-01")),
    ],
)  # fmt: skip
def test_backend_specs_parse(spec, parsed):
    assert parse_spec(spec) == parsed
    assert parse_spec(str(parsed)) == parsed


@pytest.mark.parametrize(
    ("spec", "complaint"),
    [
        ("", "empty model spec"),
        ("claude:opus", "unknown model backend 'claude'"),
        ("openai-compat:my-model", "needs a server URL"),
        ("vllm:m@ftp://host", "must start with http"),
        ("llamacpp:", "needs a path"),
        ("http://127.0.0.1:8000/v1", "cannot read model spec"),
    ],
)
def test_bad_specs_say_what_is_accepted(spec, complaint):
    with pytest.raises(ModelSpecError, match=complaint) as caught:
        parse_spec(spec)
    assert "ollama:MODEL" in str(caught.value) or "needs a server URL" in str(caught.value) or "http" in complaint
    assert isinstance(caught.value, ModelError) and isinstance(caught.value, ValueError)


def test_specs_build_the_backend_they_name(monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test-not-used")
    gpt = from_spec("gpt-4o")
    assert isinstance(gpt, OpenAIChatModel) and gpt.base_url is None and gpt.name == "gpt-4o"
    ollama = from_spec("ollama:qwen2.5vl", timeout=3.0)
    assert isinstance(ollama, OpenAIChatModel)
    assert (ollama.base_url, ollama.grammar, ollama.timeout) == ("http://127.0.0.1:11434/v1", None, 3.0)
    assert from_spec("vllm:m").grammar == "vllm"
    assert from_spec("llama-server:m").grammar == "gbnf"
    assert from_spec("llama-server:m", grammar=None).grammar is None
    assert isinstance(gpt, ChatModel)


def test_in_process_specs_take_a_projector():
    assert parse_spec("llamacpp:/m/qwen.gguf,mmproj=/m/mmproj.gguf") == BackendSpec(
        "llamacpp", "/m/qwen.gguf", projector="/m/mmproj.gguf"
    )
    assert parse_spec("/m/qwen.gguf,mmproj=/m/p.gguf").projector == "/m/p.gguf"
    assert str(parse_spec("llamacpp:/m/q.gguf,mmproj=/m/p.gguf")) == "llamacpp:/m/q.gguf,mmproj=/m/p.gguf"
    with pytest.raises(ModelSpecError, match="projector path"):
        parse_spec("llamacpp:/m/q.gguf,mmproj=")


def test_options_that_do_not_apply_to_a_backend_are_spec_errors(tmp_path):
    with pytest.raises(ModelSpecError, match=r"option timeout does not apply to replay backend.*model_name"):
        from_spec(f"replay:{tmp_path}", timeout=3.0)
    with pytest.raises(ModelSpecError, match="option n_ctx does not apply to ollama"):
        from_spec("ollama:qwen2.5vl", n_ctx=4096)
    with pytest.raises(ModelSpecError, match="base_url"):
        from_spec("vllm:m", base_url="http://elsewhere/v1")  # the spec sets it


def test_gpt_4o_is_the_default_only_with_a_key():
    assert default_spec({"OPENAI_API_KEY": "sk-x"}) == "gpt-4o"
    assert default_spec({"OPENAI_API_KEY": "  "}) is None
    assert default_spec({}) is None


# --- registering a backend kind -------------------------------------------------------------------


class EchoModel:
    """A `ChatModel` that answers every request with its last message's text, after a prefix."""

    def __init__(self, name: str, prefix: str = "") -> None:
        self.model, self.prefix = name, prefix

    @property
    def name(self) -> str:
        return self.model

    def complete(self, request: ChatRequest) -> Completion:
        return Completion(self.prefix + request.messages[-1].text, self.model)


def build_echo(spec: BackendSpec, *, prefix: str = "") -> EchoModel:
    return EchoModel(spec.model, prefix)


@pytest.fixture
def registry(monkeypatch):
    """The backend registry, restored after the test (registrations are process-wide)."""
    monkeypatch.setattr(specs, "BACKENDS", specs.BACKENDS.copy())
    return specs


def test_the_built_in_kinds_are_registered_backends():
    kinds = backends()
    assert list(kinds) == ["openai", "ollama", "vllm", "llama-server", "openai-compat", "llamacpp", "replay"]
    assert (kinds["vllm"].grammar, kinds["llama-server"].grammar, kinds["ollama"].grammar) == ("vllm", "gbnf", None)
    assert kinds["openai-compat"].needs_url and kinds["ollama"].default_url == "http://127.0.0.1:11434/v1"
    assert (kinds["llamacpp"].takes, kinds["replay"].takes, kinds["openai"].takes) == ("path", "path", "server")
    assert all(backend.describe() in spec_help() for backend in kinds.values())
    assert spec_help() == specs.SPEC_HELP


def test_a_registered_backend_kind_parses_builds_and_is_listed(registry):
    register_backend(Backend("echo", build_echo, default_url="http://127.0.0.1:9999/v1", help="echoes the prompt"))
    assert parse_spec("echo:parrot") == BackendSpec("echo", "parrot", "http://127.0.0.1:9999/v1")
    assert parse_spec("echo:parrot:2@http://elsewhere:1/v1/") == BackendSpec(
        "echo", "parrot:2", "http://elsewhere:1/v1"
    )
    assert str(parse_spec("echo:parrot")) == "echo:parrot"
    model = from_spec("echo:parrot", prefix="you said: ")
    assert isinstance(model, ChatModel) and model.name == "parrot"
    assert model.complete(ChatRequest((Message("user", "hello"),))).text == "you said: hello"
    assert "'echo:MODEL[@URL]' (echoes the prompt)" in spec_help()
    with pytest.raises(ModelSpecError, match="unknown model backend 'claude'") as caught:
        parse_spec("claude:opus")
    assert "'echo:MODEL[@URL]'" in str(caught.value)
    with pytest.raises(
        ModelSpecError, match="option timeout does not apply to echo backend 'echo:parrot'; it takes prefix"
    ):
        from_spec("echo:parrot", timeout=3.0)


def test_a_registered_path_kind_reads_a_path(registry, tmp_path):
    register_backend(Backend("echo-file", lambda spec, **options: EchoModel(spec.model, **options), takes="path"))
    assert parse_spec(f"echo-file:{tmp_path}") == BackendSpec("echo-file", str(tmp_path))
    assert from_spec(f"echo-file:{tmp_path}").name == str(tmp_path)
    assert "'echo-file:PATH'" in spec_help()
    with pytest.raises(ModelSpecError, match="needs a path after 'echo-file:'"):
        parse_spec("echo-file:")


def test_a_new_openai_compatible_server_is_one_registration(registry, monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    register_backend(
        Backend("lmstudio", build_openai_compatible, default_url="http://127.0.0.1:1234/v1", grammar="gbnf")
    )
    model = from_spec("lmstudio:qwen2.5-vl", timeout=3.0)
    assert isinstance(model, OpenAIChatModel)
    assert (model.base_url, model.grammar, model.timeout) == ("http://127.0.0.1:1234/v1", "gbnf", 3.0)


def test_registering_a_kind_twice_is_a_value_error(registry):
    register_backend(Backend("echo", build_echo))
    with pytest.raises(ValueError, match="model backend 'echo' is registered already"):
        register_backend(Backend("echo", build_echo))
    with pytest.raises(ValueError, match="model backend 'ollama' is registered already"):
        register_backend(Backend("ollama", build_echo))
    assert backends()["ollama"].build is build_openai_compatible  # the first registration stands


@pytest.mark.parametrize(
    ("backend", "complaint"),
    [
        (dict(kind="my echo"), "letters, digits"),
        (dict(kind="https"), "would read as a URL"),
        (dict(kind="echo", takes="socket"), "takes must be 'server' or 'path'"),
        (dict(kind="echo", takes="path", default_url="http://x/v1"), "takes a path, so it has no URL"),
        (dict(kind="echo", default_url="http://x/v1", needs_url=True), "cannot need one"),
        (dict(kind="echo", projector=True), "has no projector path"),
    ],
)
def test_a_backend_that_cannot_be_read_is_refused(backend, complaint):
    with pytest.raises(ValueError, match=complaint):
        Backend(build=build_echo, **backend)


# --- accounting -----------------------------------------------------------------------------------


def verdict_of(text: str) -> tuple[bool, tuple[str, ...]]:
    if "<start_decision>" not in text:
        raise ReplyParseError("no <start_decision> block")
    return "YES" in text, ()


def test_every_module_call_becomes_a_store_record_with_totals():
    log = CallLog()
    rows: list[dict] = []
    log.subscribe(lambda record: rows.append(record.to_dict()))
    images = request().messages[1].images
    conversation = Conversation(
        ScriptedChatModel(["I think so.", "<start_decision>\nYES\n<end_decision>"], name="gpt-4o"),
        "verifier",
        on_call=log,
    )
    assert conversation.ask("Is the plan feasible?", images, verdict_of) is True
    failing = Conversation(ScriptedChatModel([ModelError("server down")], name="gpt-4o"), "explorer", on_call=log)
    with pytest.raises(ModuleFailed):
        failing.ask("Propose.", (), verdict_of)

    unusable, used, failed = log.records
    assert (unusable.module, unusable.attempt, unusable.model) == ("verifier", 1, "gpt-4o")
    assert unusable.error == "no <start_decision> block" and unusable.answered and not unusable.ok
    assert unusable.response == "I think so."
    assert "[user]\nIs the plan feasible?" in unusable.prompt
    assert unusable.image_sha256 == tuple(image.sha256 for image in images)
    assert images[0].sha256 in unusable.prompt and "base64" not in unusable.prompt  # images by hash only
    assert (used.attempt, used.ok, used.error) == (2, True, "")
    assert "[assistant]\nI think so." in used.prompt and "no <start_decision> block" in used.prompt  # the re-ask
    assert (used.prompt_tokens, used.completion_tokens, used.latency_s) == (100, 20, 0.5)
    assert used.cost_usd == pytest.approx(100 * 2.5e-6 + 20 * 10e-6)
    assert (failed.module, failed.model, failed.response, failed.answered) == ("explorer", "", "", False)
    assert failed.error == "model error: server down"
    assert [row["module"] for row in rows] == ["verifier", "verifier", "explorer"]
    assert json.loads(json.dumps(rows))[0]["image_sha256"] == list(unusable.image_sha256)

    totals = log.totals()
    assert (totals.calls, totals.model_errors, totals.unusable_replies, totals.cached_calls) == (3, 1, 1, 0)
    assert (totals.prompt_tokens, totals.completion_tokens, totals.total_tokens) == (200, 40, 240)
    assert totals.latency_s == pytest.approx(1.0)
    assert totals.cost_usd == pytest.approx(2 * used.cost_usd) and totals.priced_calls == 2
    assert log.modules() == ("verifier", "explorer")
    assert log.totals("verifier").calls == 2 and log.totals("explorer").model_errors == 1
    assert CallTotals.of(conversation.last_calls) == log.totals("verifier")  # the agent's calls, read directly


def test_replayed_calls_are_accounted_as_cached_and_cost_nothing_now(fake_server, tmp_path):
    fake_server.script(Reply("x", model="gpt-4o", prompt_tokens=1000, completion_tokens=10))
    live = CallLog()
    with CachedChatModel(local_model(fake_server.url), tmp_path, mode="record") as recorder:
        Conversation(recorder, "describer", on_call=live).ask("Describe.", (), lambda text: (text, ()))
    replayed = CallLog()
    with CachedChatModel(None, tmp_path, mode="replay") as replayer:
        Conversation(replayer, "describer", on_call=replayed).ask("Describe.", (), lambda text: (text, ()))
    (record,) = replayed.records
    assert record.cached and record.prompt_tokens == 1000 and record.model == "gpt-4o"
    assert record.cost_usd == live.records[0].cost_usd == pytest.approx(0.0026)
    assert replayed.totals().cached_calls == 1 and replayed.totals().cost_usd == 0.0
    assert live.totals().cost_usd == pytest.approx(0.0026)


def test_a_subscriber_that_fails_stops_the_call():
    log = CallLog(keep=False)

    def broken_store(record: ModelCallRecord) -> None:
        raise OSError("disk full")

    log.subscribe(broken_store)
    with pytest.raises(OSError, match="disk full"):
        Conversation(ScriptedChatModel(["ok"], name="gpt-4o"), "describer", on_call=log).ask(
            "Describe.", (), lambda t: (t, ())
        )
    assert len(log) == 1 and log.records == ()


# --- llama.cpp in process -------------------------------------------------------------------------


def test_in_process_backend_without_llama_cpp_says_how_to_install(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "llama_cpp", None)  # as if not installed
    with pytest.raises(ModelError, match=r"pip install 'ive\[local\]'"):
        LlamaCppChatModel(tmp_path / "model.gguf")


def test_in_process_backend_names_a_missing_model_file(tmp_path):
    pytest.importorskip("llama_cpp", reason="llama-cpp-python (extra 'local') is not installed")
    with pytest.raises(ModelError, match="no GGUF model file at"):
        LlamaCppChatModel(tmp_path / "missing.gguf")
    with pytest.raises(ModelSpecError, match="option timeout does not apply to llamacpp"):
        from_spec(f"llamacpp:{tmp_path / 'missing.gguf'}", timeout=3.0)


# --- grammars -------------------------------------------------------------------------------------

OBJECTS = ["red block", "blue bowl", "green cup"]
_RULE = re.compile(r"^([a-z0-9-]+) ::= (.*)$")


def rules_of(grammar: str) -> dict[str, str]:
    rules = {}
    for line in grammar.strip().splitlines():
        match = _RULE.match(line)
        assert match, f"not a GBNF rule line: {line!r}"
        rules[match.group(1)] = match.group(2)
    return rules


def referenced(body: str) -> set[str]:
    without_literals = re.sub(r'"(?:[^"\\]|\\.)*"|\[(?:[^\]\\]|\\.)*\]', " ", body)
    return set(re.findall(r"[a-z][a-z0-9-]*", without_literals))


@pytest.mark.parametrize(
    "grammar",
    [
        explorer_grammar(OBJECTS),
        explorer_grammar(["lone cube"], reasoning_lines=0, max_skills=1),
        describer_grammar(OBJECTS),
        verifier_grammar(),
        skill_grammar(None, OBJECTS),
    ],
)
def test_grammars_are_closed_and_rooted(grammar):
    rules = rules_of(grammar)
    assert next(iter(rules)) == "root"
    for name, body in rules.items():
        assert referenced(body) <= set(rules), f"{name} uses undefined rules {referenced(body) - set(rules)}"


@pytest.mark.parametrize(
    "grammar",
    [
        explorer_grammar(OBJECTS, tools=DEFAULT_TOOLS),
        explorer_grammar(["lone cube"], reasoning_lines=0, max_skills=1),
        describer_grammar(OBJECTS),
        verifier_grammar(),
        skill_grammar(DEFAULT_TOOLS, OBJECTS),
    ],
    ids=["explorer", "explorer-one-object", "describer", "verifier", "skills"],
)
def test_llama_cpp_accepts_the_grammars(grammar):
    llama_cpp = pytest.importorskip("llama_cpp", reason="llama-cpp-python (extra 'local') is not installed")
    assert llama_cpp.LlamaGrammar.from_string(grammar, verbose=False) is not None


def test_explorer_grammar_lists_the_scene_and_its_skills():
    rules = rules_of(explorer_grammar(OBJECTS, max_skills=3))
    assert rules["nodes-line"] == '"Nodes: red block, blue bowl, green cup"'
    assert (
        rules["action-block"] == '"<start_action_sequence>\\n" skill "\\n" ( skill "\\n" ){0,2} "<end_action_sequence>"'
    )
    assert '( "move(" "red block" ", " skill0-arg1 ", " object-not-obj0 ")" )' in rules["skill"]
    assert '"red block"' not in rules["object-not-obj0"]
    assert rules["relation"] == '"Stacked On" | "Near"'


def test_skill_grammar_reads_registered_forms():
    @dataclass
    class Spec:
        name: str
        args: tuple

    grammar = skill_grammar([Spec("push", ("object", ["left", "right"]))], ["a", "b"], max_skills=1)
    assert '( "push(" "a" ", " skill0-arg1 ")" )' in grammar
    assert 'skill0-arg1 ::= "left" | "right"' in grammar
    assert '"arrange("' not in grammar
    assert skill_grammar([SkillForm("arrange", ("object",))], ["a"]).count("arrange(") == 1


def test_skill_grammar_reads_the_tool_registry():
    from ive.tools import DEFAULT_TOOLS, NumberParam, ObjectParam, ToolRegistry, ToolSpec

    assert skill_forms_of(DEFAULT_TOOLS) == PAPER_SKILL_FORMS  # the registry and the paper agree
    rotate = ToolSpec("rotate", "rotate", (ObjectParam("obj_a"), NumberParam("DEGREES", -180, 180)))
    grammar = skill_grammar(ToolRegistry((*DEFAULT_TOOLS, rotate)), OBJECTS)
    assert '( "rotate(" "blue bowl" ", " number ")" )' in grammar
    assert "number ::= " in grammar


def test_grammar_literals_are_escaped():
    rules = rules_of(skill_grammar(None, ['the "odd" block', "b"]))
    assert '"the \\"odd\\" block"' in rules["object"]


# A small recognizer for the GBNF subset the builders emit (literals, classes, groups, |, ?, *, +,
# {m,n}), so a reply can be checked against a grammar without llama.cpp.

_TOKEN = re.compile(
    r'\s*(?:(?P<lit>"(?:[^"\\]|\\.)*")|(?P<cls>\[(?:[^\]\\]|\\.)*\])|(?P<name>[a-z][a-z0-9-]*)'
    r"|(?P<rep>\{\d+,\d+\}|[?*+])|(?P<op>[()|]))"
)
_ESCAPES = {"n": "\n", "r": "\r", "t": "\t", "\\": "\\", '"': '"', "]": "]", "[": "[", "-": "-"}


def _unescape(body: str) -> str:
    return re.sub(r"\\(.)", lambda m: _ESCAPES[m.group(1)], body)


def _tokens(body: str) -> list[tuple[str, str]]:
    out, pos = [], 0
    while body[pos:].strip():
        match = _TOKEN.match(body, pos)
        assert match, f"cannot read GBNF at {body[pos : pos + 30]!r}"
        out.append((match.lastgroup, match.group(match.lastgroup)))
        pos = match.end()
    return out


def _parse_alternatives(tokens, i):
    alternatives, sequence = [], []
    while i < len(tokens) and tokens[i] not in (("op", ")"),):
        kind, text = tokens[i]
        if (kind, text) == ("op", "|"):
            alternatives.append(sequence)
            sequence, i = [], i + 1
            continue
        if (kind, text) == ("op", "("):
            node, i = _parse_alternatives(tokens, i + 1)
            i += 1  # the ")"
        elif kind == "lit":
            node, i = ("lit", _unescape(text[1:-1])), i + 1
        elif kind == "cls":
            negate = text.startswith("[^")
            node, i = ("cls", negate, _unescape(text[2 if negate else 1 : -1])), i + 1
        else:
            node, i = ("ref", text), i + 1
        if i < len(tokens) and tokens[i][0] == "rep":
            rep = tokens[i][1]
            low, high = {"?": (0, 1), "*": (0, 10**6), "+": (1, 10**6)}.get(rep) or map(int, rep[1:-1].split(","))
            node, i = ("rep", node, low, high), i + 1
        sequence.append(node)
    alternatives.append(sequence)
    return ("alt", alternatives), i


def gbnf_accepts(grammar: str, text: str) -> bool:
    rules = {name: _parse_alternatives(_tokens(body), 0)[0] for name, body in rules_of(grammar).items()}

    def ends(node, pos: int) -> set[int]:
        kind = node[0]
        if kind == "lit":
            return {pos + len(node[1])} if text.startswith(node[1], pos) else set()
        if kind == "cls":
            if pos >= len(text):
                return set()
            return {pos + 1} if (text[pos] in node[2]) != node[1] else set()
        if kind == "ref":
            return ends(rules[node[1]], pos)
        if kind == "alt":
            result = set()
            for sequence in node[1]:
                positions = {pos}
                for part in sequence:
                    positions = {end for p in positions for end in ends(part, p)}
                result |= positions
            return result
        _, inner, low, high = node
        result, frontier = ({pos} if low == 0 else set()), {pos}
        for count in range(1, high + 1):
            frontier = {end for p in frontier for end in ends(inner, p) if end > p}
            if not frontier:
                break
            if count >= low:
                result |= frontier
        return result

    return len(text) in ends(rules["root"], 0)


GOOD_EXPLORER_REPLY = """<start_scratch_pad>
The cup has never been on the block.
<end_scratch_pad>
Predict (Desired) Future Scene Graph:
<start_desired_scene_graph>
Nodes: red block, blue bowl, green cup
Relations: <green cup, Stacked On, red block>, <red block, Near, blue bowl>
<end_desired_scene_graph>
Next Action Sequence:
<start_action_sequence>
move(green cup, Stacked On, red block)
move(blue bowl, C7)
<end_action_sequence>"""


def test_explorer_grammar_accepts_the_paper_format_and_only_it():
    grammar = explorer_grammar(OBJECTS, tools=DEFAULT_TOOLS, max_skills=2)
    assert gbnf_accepts(grammar, GOOD_EXPLORER_REPLY)
    assert gbnf_accepts(grammar, GOOD_EXPLORER_REPLY.replace("The cup has never been on the block.\n", ""))
    bad = {
        "unknown object": GOOD_EXPLORER_REPLY.replace("move(blue bowl, C7)", "move(purple star, C7)"),
        "onto itself": GOOD_EXPLORER_REPLY.replace("Stacked On, red block)", "Stacked On, green cup)"),
        "bad cell": GOOD_EXPLORER_REPLY.replace("C7", "F7"),
        "too many skills": GOOD_EXPLORER_REPLY.replace("C7)\n", "C7)\narrange(red block)\n"),
        "no skills": GOOD_EXPLORER_REPLY.replace("move(green cup, Stacked On, red block)\nmove(blue bowl, C7)\n", ""),
        "missing node": GOOD_EXPLORER_REPLY.replace("Nodes: red block, blue bowl, green cup", "Nodes: red block"),
        "unknown relation": GOOD_EXPLORER_REPLY.replace("Near", "Beside"),
        "no end tag": GOOD_EXPLORER_REPLY.removesuffix("<end_action_sequence>"),
    }
    for what, reply in bad.items():
        assert not gbnf_accepts(grammar, reply), what
    parsed = parse_skills(GOOD_EXPLORER_REPLY.split("<start_action_sequence>")[1], OBJECTS, DEFAULT_TOOLS)
    assert [str(skill) for skill in parsed.skills] == ["move(green cup, Stacked On, red block)", "move(blue bowl, C7)"]


def test_describer_and_verifier_grammars_accept_their_blocks():
    describer = describer_grammar(OBJECTS)
    assert gbnf_accepts(describer, "Looking at the top view.\n<start_graph>\nNodes: blue bowl, red block\n"
                                   "Relations: <red block, Stacked On, blue bowl>\n<end_graph>")  # fmt: skip
    assert gbnf_accepts(describer, "<start_graph>\nNodes: green cup\nRelations:\n<end_graph>")
    assert not gbnf_accepts(describer, "<start_graph>\nNodes: \nRelations:\n<end_graph>")
    verifier = verifier_grammar()
    yes = "<start_scratch_pad>\nLooks stable.\n<end_scratch_pad>\n<start_decision>\nYES\n<end_decision>\n"
    assert gbnf_accepts(verifier, yes + "<start_reason>\n<end_reason>")
    assert gbnf_accepts(verifier, yes.replace("YES", "NO") + "<start_reason>\nThe cup would topple.\n<end_reason>")
    assert not gbnf_accepts(verifier, yes.replace("YES", "MAYBE") + "<start_reason>\n<end_reason>")
