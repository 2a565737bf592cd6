"""`ive.testing`: the robot checker accepts the simulator and names what is wrong with broken robots; the fake
OpenAI server's failure modes reach `OpenAIChatModel` as a real server's would; the fakes stay light and apart.

No test here reaches beyond 127.0.0.1."""

from __future__ import annotations

import ast
import dataclasses
import json
import math
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

import ive
from ive.agent import ExplorerContext, ModuleFailed, VLMExplorer
from ive.models import CallLog, ChatModel, ChatRequest, Completion, Message, ModelError, OpenAIChatModel, Usage
from ive.scene import SceneGraph
from ive.sim import TabletopEnv
from ive.testing import (
    PAINTED_OBJECTS,
    FakeOpenAIServer,
    Reply,
    RobotCheckError,
    ScriptedChatModel,
    StillRobot,
    check_robot,
    free_port,
    painted_observation,
    refuses_connections,
)
from ive.world import CameraView, GroundTruth, Observation, PickPlaceResult, Robot

# --- robots, whole and broken ---------------------------------------------------------------------


class Tampered:
    """A robot that passes everything through to `robot` except what a test replaces (a broken implementation)."""

    def __init__(self, robot, **replaced) -> None:
        self._robot = robot
        self._replaced = replaced

    def __getattr__(self, name):
        if name in self._replaced:
            return self._replaced[name]
        return getattr(self._robot, name)


def with_view(observation: Observation, **fields) -> Observation:
    """`observation` with its ``top`` view's fields replaced."""
    views = dict(observation.views)
    views["top"] = dataclasses.replace(views["top"], **fields)
    return Observation(views, observation.objects)


def test_the_simulator_passes_the_robot_check_and_is_left_at_the_seeded_layout(vima5):
    assert isinstance(vima5, GroundTruth)
    vima5.reset(3)
    layout = vima5.object_poses()
    vima5.reset(0)
    check_robot(vima5, seed=3)  # acts: an empty pick, then an object picked and placed
    after = vima5.object_poses()
    assert all(math.dist(after[n].position, layout[n].position) < 1e-6 for n in layout)


def test_the_simulator_passes_without_acting_and_is_not_moved(vima5, monkeypatch):
    def no_motion(*args, **kwargs):
        raise AssertionError("act=False must not call pick_place")

    monkeypatch.setattr(vima5, "pick_place", no_motion)
    check_robot(vima5, act=False)


def test_a_random_scene_passes_too():
    with TabletopEnv(n_objects=7, seed=11) as env:
        check_robot(env, seed=4)


def test_the_still_robot_passes_without_acting_and_is_caught_picking_nothing(still_robot):
    assert isinstance(still_robot, Robot) and not isinstance(still_robot, GroundTruth)
    check_robot(still_robot, act=False)
    assert still_robot.picks == []
    with pytest.raises(
        RobotCheckError, match=r"on the visible top of 'red block' .* picked None; expected 'red block'"
    ):
        check_robot(still_robot)
    (empty, _, _), (top, place, _) = still_robot.picks
    assert place == empty  # the object would have gone to the empty table point
    assert abs(top[0] - 0.5) < 0.04 and abs(top[1] + 0.25) < 0.04  # on the first block of the painted row


def test_a_still_robot_of_any_observation_passes_without_acting():
    flat = CameraView(
        "top",
        np.zeros((8, 12, 3), np.uint8),
        np.ones((8, 12), np.float32),
        np.full((8, 12), -1, np.int32),
        np.eye(3),
        np.eye(4),
    )
    check_robot(StillRobot(Observation({"top": flat}, {"a": 0, "b": 1})), act=False)


def test_ground_truth_can_be_required_and_skipped(still_robot, vima5, monkeypatch):
    with pytest.raises(RobotCheckError, match=r"StillRobot is not an ive.world.GroundTruth: it lacks workspace, reset"):
        check_robot(still_robot, ground_truth=True, act=False)
    monkeypatch.setattr(vima5, "reset", lambda seed=None: pytest.fail("ground_truth=False must not reset"))
    check_robot(vima5, ground_truth=False, act=False)


def test_a_robot_with_some_ground_truth_members_is_warned_about(still_robot):
    half = Tampered(still_robot, reset=lambda seed=None: None)
    with pytest.warns(UserWarning, match=r"has reset but lacks workspace, object_poses.*ground_truth=True"):
        check_robot(half, act=False)


def test_a_wrong_dtype_is_named_with_what_came(vima5):
    def float_images():
        observation = vima5.observe()
        return with_view(observation, rgb=observation.top.rgb.astype(np.float32) / 255)

    with pytest.raises(
        RobotCheckError, match=r"view 'top': rgb must be an \(H, W, 3\) uint8 array, got float32 array of shape \(128, "
    ):
        check_robot(Tampered(vima5, observe=float_images))
    painted = painted_observation()
    wide_depth = with_view(painted, depth=painted.top.depth.astype(np.float64))
    with pytest.raises(
        RobotCheckError,
        match=r"view 'top': depth must be an \(96, 128\) float32 array \(the rgb's height and width\), "
        r"got float64 array of shape \(96, 128\)",
    ):
        check_robot(StillRobot(wide_depth), act=False)


def test_an_object_missing_from_objects_is_named():
    with pytest.raises(
        RobotCheckError,
        match=r"Observation.objects names \['green cup'\], which robot.objects \['red block', 'blue bowl'\] does not",
    ):
        check_robot(StillRobot(painted_observation(), objects=PAINTED_OBJECTS[:2]), act=False)
    with pytest.raises(RobotCheckError, match=r"Observation.objects lacks \['white cube'\], which robot.objects lists"):
        check_robot(StillRobot(painted_observation(), objects=(*PAINTED_OBJECTS, "white cube")), act=False)


def test_objects_must_be_a_tuple_of_unique_names(still_robot):
    with pytest.raises(RobotCheckError, match=r"objects must be a tuple of str, got list"):
        check_robot(Tampered(still_robot, objects=list(PAINTED_OBJECTS)), act=False)
    with pytest.raises(RobotCheckError, match=r"objects must be unique, got \['red block'\] more than once"):
        check_robot(Tampered(still_robot, objects=("red block", "red block", "blue bowl")), act=False)


def test_a_segmentation_id_nobody_owns_is_named():
    painted = painted_observation()
    segmentation = painted.top.segmentation.copy()
    segmentation[segmentation == 2] = 7
    with pytest.raises(
        RobotCheckError,
        match=r"view 'top': segmentation has ids \[7\] that no object owns; expected only the ids of Observation"
        r".objects \{'red block': 0, 'blue bowl': 1, 'green cup': 2\} and BACKGROUND_ID \(-1\)",
    ):
        check_robot(StillRobot(with_view(painted, segmentation=segmentation)), act=False)


@dataclasses.dataclass(frozen=True, eq=False)
class SkewedView(CameraView):
    """A camera model whose projection disagrees with its back-projection by three rows."""

    def world_to_pixels(self, points):
        rows, cols = super().world_to_pixels(points)
        return rows + 3.0, cols


def test_a_camera_whose_round_trip_is_off_is_caught(vima5):
    def skewed():
        observation = vima5.observe()
        fields = {f.name: getattr(observation.top, f.name) for f in dataclasses.fields(CameraView)}
        views = {**observation.views, "top": SkewedView(**fields)}
        return Observation(views, observation.objects)

    with pytest.raises(
        RobotCheckError,
        match=r"view 'top': pixel \(row \d+, col \d+\), which sees an object, goes by pixels_to_world to \(.*\) and by "
        r"world_to_pixels back to \(row [\d.]+, col [\d.]+\): 3.00 px off; expected the same pixel within 1 px",
    ):
        check_robot(Tampered(vima5, observe=skewed), act=False)


def test_a_camera_pose_that_is_not_rigid_is_caught():
    painted = painted_observation()
    scaled = painted.top.world_from_camera.copy()
    scaled[:3, :3] *= 1.1
    with pytest.raises(RobotCheckError, match=r"view 'top': world_from_camera must be a rigid transform"):
        check_robot(StillRobot(with_view(painted, world_from_camera=scaled)), act=False)


def test_a_pick_on_empty_table_that_picks_something_is_caught(vima5):
    def sloppy_pick_place(pick_xy, place_xy, rotation=0.0):
        """A suction that drifts onto the nearest object, wherever it was sent."""
        poses = vima5.object_poses()
        nearest = min(poses, key=lambda name: math.dist(poses[name].position[:2], pick_xy))
        return dataclasses.replace(vima5.hand_place(nearest, place_xy, rotation), pick_xy=tuple(pick_xy))

    with pytest.raises(
        RobotCheckError,
        match=r"pick_place\(\([\d.-]+, [\d.-]+\), \.\.\.\) at an empty table point \([\d.]+ m from every object seen\) "
        r"picked '[a-z ]+'; expected nothing \(PickPlaceResult.picked is None\)",
    ):
        check_robot(Tampered(vima5, pick_place=sloppy_pick_place))


def test_a_pick_that_reports_other_points_is_caught(still_robot):
    def elsewhere(pick_xy, place_xy, rotation=0.0):
        return PickPlaceResult(None, (0.0, 0.0), tuple(place_xy))

    with pytest.raises(RobotCheckError, match=r"PickPlaceResult.pick_xy must be the commanded point"):
        check_robot(Tampered(still_robot, pick_place=elsewhere))


def test_a_reset_that_ignores_its_seed_is_caught(vima5):
    seeds = iter([1, 2])
    reset = vima5.reset
    with pytest.raises(
        RobotCheckError, match=r"reset\(0\) twice gave different layouts: '[a-z ]+' is at .* expected the same scene"
    ):
        check_robot(Tampered(vima5, reset=lambda seed=None: reset(next(seeds))), act=False)


def test_swapped_segmentation_ids_are_caught_against_ground_truth(vima5):
    def swapped():
        observation = vima5.observe()
        return Observation(observation.views, {**observation.objects, "yellow block": 1, "white heart": 0})

    with pytest.raises(
        RobotCheckError,
        match=r"view 'top': the pixels segmented as 'yellow block' \(id 1\) back-project around .* outside its "
        r"ground-truth box",
    ):
        check_robot(Tampered(vima5, observe=swapped), act=False)


def test_an_evaluation_graph_without_every_object_is_caught(vima5):
    partial = SceneGraph(vima5.objects[:3], [])
    with pytest.raises(RobotCheckError, match=r"evaluation_graph\(\) must have the objects as nodes"):
        check_robot(Tampered(vima5, evaluation_graph=lambda: partial), act=False)


def test_a_restore_that_does_nothing_is_caught(vima5):
    with pytest.raises(RobotCheckError, match=r"restore_poses\(\{'yellow block': 0.05 m higher\}\) did not hold"):
        check_robot(Tampered(vima5, restore_poses=lambda poses: None), act=False)


# --- the scripted chat model ----------------------------------------------------------------------


def request(text: str = "Describe the scene.", module: str = "describer") -> ChatRequest:
    return ChatRequest((Message("user", text),), module=module)


def test_the_scripted_model_answers_in_order_and_records_requests():
    model = ScriptedChatModel(["one", ModelError("down"), Completion("as is", "other-model")])
    assert isinstance(model, ChatModel) and model.name == "scripted"
    first = model.complete(request("a"))
    assert (first.text, first.model, first.usage, first.latency_s, first.cost_usd) == (
        "one",
        "scripted",
        Usage(100, 20),
        0.5,
        None,
    )
    with pytest.raises(ModelError, match="down"):
        model.complete(request("b"))
    assert model.complete(request("c")).model == "other-model"
    assert [r.messages[0].text for r in model.requests] == ["a", "b", "c"] and model.replies == []
    with pytest.raises(AssertionError, match=r"no reply left for request 4 \(module 'verifier', last message 'd'\)"):
        model.complete(request("d", module="verifier"))


def test_the_scripted_model_can_answer_by_function_and_be_priced():
    model = ScriptedChatModel(lambda r: r.messages[-1].text.upper(), name="gpt-4o")
    completion = model.complete(request("echo"))
    assert completion.text == "ECHO" and completion.cost_usd == pytest.approx(100 * 2.5e-6 + 20 * 10e-6)


def test_the_scripted_model_fixture_starts_empty(scripted_model):
    scripted_model.replies.append("x")
    assert scripted_model.complete(request()).text == "x"


# --- the fake OpenAI server through the real client -----------------------------------------------


def client(server: FakeOpenAIServer, **options) -> OpenAIChatModel:
    options.setdefault("backoff_s", 0.0)
    options.setdefault("timeout", 5.0)
    options.setdefault("max_retries", 0)
    return OpenAIChatModel("test-model", base_url=server.url, **options)


def test_scripted_texts_come_in_order_then_the_default_with_usage(fake_server):
    fake_server.script("first", Reply("second", prompt_tokens=40, completion_tokens=2), default="again")
    model = client(fake_server)
    answers = [model.complete(request(f"q{i}")) for i in range(4)]
    assert [a.text for a in answers] == ["first", "second", "again", "again"]
    assert answers[0].usage == Usage(11, 3) and answers[1].usage == Usage(40, 2)
    assert answers[0].model == "test-model" and answers[0].finish_reason == "stop"
    assert [b["messages"][0]["content"] for b in fake_server.bodies] == ["q0", "q1", "q2", "q3"]
    assert fake_server.pending == 0


def test_without_a_default_the_last_answer_repeats_and_before_any_the_request_fails(fake_server):
    model = client(fake_server)
    with pytest.raises(ModelError, match="nothing scripted for request 1"):
        model.complete(request())
    fake_server.script("only")
    assert [model.complete(request()).text for _ in range(2)] == ["only", "only"]


def test_a_callable_answers_from_the_request_body_and_its_errors_are_kept():
    def by_module(body: dict) -> str:
        text = body["messages"][0]["content"]
        if "boom" in text:
            raise ValueError("no answer for boom")
        return f"you asked {len(text)} characters"

    with FakeOpenAIServer(by_module, model="served-model", usage=(1000, 50)) as server:
        model = client(server)
        completion = model.complete(request("hello"))
        assert completion.text == "you asked 5 characters"
        assert (completion.model, completion.usage) == ("served-model", Usage(1000, 50))
        with pytest.raises(ModelError, match="the reply callable raised ValueError"):
            model.complete(request("boom"))
        assert [str(e) for e in server.errors] == ["no answer for boom"]


def test_server_errors_are_retried_within_the_bound(fake_server):
    fake_server.script(Reply.error(500), Reply.error(503), default="third time lucky")
    assert client(fake_server, max_retries=2).complete(request()).text == "third time lucky"
    assert len(fake_server.bodies) == 3
    fake_server.script(default=Reply.error(500, "server overloaded"))
    with pytest.raises(ModelError, match=r"after 2 attempts: HTTP 500: .*server overloaded"):
        client(fake_server, max_retries=1).complete(request())
    assert len(fake_server.bodies) == 5


def test_rate_limits_are_retried_after_the_servers_retry_after(fake_server):
    fake_server.script(Reply.rate_limited(retry_after=0.75), Reply.rate_limited(retry_after=30), default="ok")
    waits: list[float] = []
    model = client(fake_server, max_retries=2, backoff_s=0.1, max_backoff_s=5.0, sleep=waits.append)
    assert model.complete(request()).text == "ok"
    assert waits == [0.75, 5.0]
    assert [h.get("content-type") for h in fake_server.headers] == ["application/json"] * 3


def test_a_hanging_server_is_cut_by_the_clients_timeout(fake_server):
    fake_server.script(default=Reply.hanging())
    started = time.monotonic()
    with pytest.raises(ModelError, match=r"timed out after 2 attempts"):
        client(fake_server, timeout=0.3, max_retries=1).complete(request())
    assert time.monotonic() - started < 3.0 and len(fake_server.bodies) == 2
    fake_server.script(Reply.hanging(), default="in time")
    assert client(fake_server, timeout=0.3, max_retries=1).complete(request()).text == "in time"


def test_closing_ends_hanging_requests_and_frees_the_port():
    server = FakeOpenAIServer(default=Reply.hanging()).start()
    port = server.port
    with pytest.raises(ModelError):
        client(server, timeout=0.2).complete(request())
    started = time.monotonic()
    server.close()
    assert time.monotonic() - started < 2.0 and refuses_connections(port)
    with pytest.raises(RuntimeError, match="not started"):
        server.url  # noqa: B018 (the access is the test)


@pytest.mark.parametrize(
    ("reply", "complaint"),
    [(Reply.not_json(), "not chat-completion JSON"), (Reply.no_choices(), "returned no choices")],
    ids=["not-json", "no-choices"],
)
def test_a_broken_body_is_a_model_error_that_is_not_retried(fake_server, reply, complaint):
    fake_server.script(default=reply)
    with pytest.raises(ModelError, match=complaint):
        client(fake_server, max_retries=3).complete(request())
    assert len(fake_server.bodies) == 1


@pytest.mark.parametrize("reply", [Reply.empty(), Reply.null()], ids=["empty", "null"])
def test_empty_and_null_content_arrive_as_empty_text(fake_server, reply):
    fake_server.script(default=reply)
    completion = client(fake_server).complete(request())
    assert completion.text == "" and completion.usage == Usage(11, 3)


def test_a_huge_reply_arrives_cut_to_the_reply_cap(fake_server):
    fake_server.script(default=Reply.huge(200_000))
    completion = client(fake_server).complete(request())
    assert len(completion.text) == 32_768 and completion.finish_reason == "length"  # MAX_REPLY_CHARS
    assert completion.text.startswith("The scene holds many objects")
    whole = client(fake_server, max_reply_chars=300_000).complete(request())
    assert len(whole.text) == 200_000


def test_a_reply_naming_ghost_objects_is_reasked_then_a_recorded_failure(fake_server):
    fake_server.script(default=Reply.ghost_objects(("purple dragon", "silver key")))
    log = CallLog()
    explorer = VLMExplorer(client(fake_server), PAINTED_OBJECTS, max_reasks=1, on_call=log)
    context = ExplorerContext(SceneGraph(PAINTED_OBJECTS, []), painted_observation())
    with pytest.raises(ModuleFailed, match="explorer: no usable reply in 2 attempts"):
        explorer.propose(context)
    assert len(fake_server.bodies) == 2 and log.totals().unusable_replies == 2
    assert all("got 'purple dragon'" in record.error for record in log.records)


def test_the_server_lists_a_model_for_readiness_probes():
    with FakeOpenAIServer(model="probe-model") as server:
        with urllib.request.urlopen(f"{server.url}/models", timeout=5) as response:
            assert json.load(response)["data"][0]["id"] == "probe-model"
        assert repr(server).startswith(f"FakeOpenAIServer({server.url}")


def test_a_free_port_refuses_connections_until_served():
    port = free_port()
    assert refuses_connections(port)
    with FakeOpenAIServer() as server:
        assert not refuses_connections(server.port)


# --- the package stays light and apart ------------------------------------------------------------


def test_importing_ive_testing_loads_no_simulator_or_model_sdk():
    script = "import json, sys\nimport ive.testing\nprint(json.dumps(sorted(sys.modules)))"
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 0, result.stderr
    loaded = json.loads(result.stdout.strip().splitlines()[-1])
    heavy = ("openai", "pybullet", "matplotlib", "torch", "llama_cpp", "PIL", "ive.sim", "ive.agent")
    assert [m for m in loaded if m.split(".")[0] in heavy or m.startswith(heavy)] == []


def imported_modules(path: Path, root: Path) -> set[str]:
    """The absolute names of the modules `path` imports (relative imports resolved against its package)."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = parts[: len(parts) - node.level] if node.level else []
            module = ".".join([*base, node.module] if node.module else base)
            found |= {module} | {f"{module}.{alias.name}" for alias in node.names}
    return found


def test_nothing_in_the_package_imports_ive_testing():
    package = Path(ive.__file__).parent
    importers = sorted(
        str(path.relative_to(package))
        for path in package.rglob("*.py")
        if not path.is_relative_to(package / "testing")
        and any(m == "ive.testing" or m.startswith("ive.testing.") for m in imported_modules(path, package.parent))
    )
    assert importers == []
    assert "ive.world" in imported_modules(package / "testing" / "robots.py", package.parent)  # the scan sees imports
