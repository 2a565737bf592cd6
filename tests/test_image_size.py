"""Images a model can read: `--image-size` renders the views a model is shown at a larger size, the grid
overlay scales with them, perception and the action tools keep the simulator's own 128 x 256, and bad sizes
are refused with a clear error."""

from __future__ import annotations

import base64
import io
import json
import logging

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from ive.cli import app
from ive.methods import LoopAgent, build_loop, config_for
from ive.models import ChatRequest, ImagePart, Message, request_key
from ive.perception import perceive
from ive.runs.config import ConfigError
from ive.scene.memory import Memory
from ive.sim import TabletopEnv, grid_overlay
from ive.testing import ScriptedChatModel, StillRobot
from ive.world import ModelViewRobot, RendersViews, parse_image_size, resize_view

runner = CliRunner()

EXPLORER_REPLY = """<start_scratch_pad>
Never stacked.
<end_scratch_pad>
Predict (Desired) Future Scene Graph:
<start_desired_scene_graph>
Nodes: yellow block, white heart, blue ring, red round, green star
Relations: <white heart, Stacked On, yellow block>
<end_desired_scene_graph>
Next Action Sequence:
<start_action_sequence>
move(white heart, Stacked On, yellow block)
move(green star, B3)
<end_action_sequence>"""


def decoded(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)))


def one_cycle(env: TabletopEnv, image_size: tuple[int, int] | None) -> tuple[ScriptedChatModel, list]:
    """One cycle of the loop over `env` with a scripted model explorer (perception describer, symbolic verifier):
    the model, and each interaction's (skill, outcome message, agent graph after) as the loop saw them."""
    env.reset(0)
    model = ScriptedChatModel([EXPLORER_REPLY])
    loop = build_loop(LoopAgent(image_size=image_size), env, Memory(), models={"explorer": model})
    seen = []
    loop.cycle(3, lambda interaction, plan: seen.append(interaction))
    return model, [(str(i.skill), i.outcome.message, i.after.to_text(), i.observation) for i in seen]


# --- what the model is sent -----------------------------------------------------------------------------


def test_the_models_request_carries_both_views_at_the_asked_size(vima5):
    model, _ = one_cycle(vima5, (256, 512))
    images = {part.label: decoded(part.png) for part in model.requests[0].messages[0].images}
    assert images["top"].shape == images["front"].shape == (256, 512, 3)
    assert images["grid"].shape == (512, 1024, 3)  # the overlay: the 256 x 512 top view twice, to be legible


def test_without_an_image_size_the_model_sees_the_simulators_views_and_the_enlarged_grid(vima5):
    model, _ = one_cycle(vima5, None)
    images = {part.label: decoded(part.png) for part in model.requests[0].messages[0].images}
    assert images["top"].shape == images["front"].shape == (128, 256, 3)
    assert images["grid"].shape == (512, 1024, 3)
    vima5.reset(0)  # the scene the request was made in
    assert np.array_equal(images["grid"], grid_overlay(vima5.observe().top, scale=4))  # as before --image-size


@pytest.mark.slow
def test_the_request_over_http_carries_views_of_the_asked_size(fake_server, tmp_path):
    fake_server.script(default=EXPLORER_REPLY)
    config = config_for(
        "ive", steps=1, explorer=f"openai-compat:fake@{fake_server.url}", image_size=(512, 1024), save_frames=False
    )
    from ive.methods import explore

    explore(config, tmp_path / "run")
    content = fake_server.bodies[0]["messages"][0]["content"]
    urls = [part["image_url"]["url"] for part in content if part["type"] == "image_url"]
    shapes = [decoded(base64.b64decode(url.split(",", 1)[1])).shape for url in urls]
    assert shapes == [(512, 1024, 3), (512, 1024, 3), (512, 1024, 3)]  # top, front, grid
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["agent"]["image_size"] == [512, 1024]


def test_perception_and_the_tools_keep_the_simulators_views(vima5):
    _, plain = one_cycle(vima5, None)
    model, larger = one_cycle(vima5, (512, 1024))
    assert [step[:3] for step in larger] == [step[:3] for step in plain]  # same skills, outcomes and graphs
    observation = larger[0][3]
    assert {name: view.shape for name, view in observation.views.items()} == {"top": (128, 256), "front": (128, 256)}
    assert {name: view.shape for name, view in observation.model_views.items()} == {
        "top": (512, 1024),
        "front": (512, 1024),
    }
    ours = perceive(observation, vima5.workspace).objects
    theirs = perceive(plain[0][3], vima5.workspace).objects
    assert {n: g.mask_midpoint for n, g in ours.items()} == {n: g.mask_midpoint for n, g in theirs.items()}


def test_a_larger_render_is_the_same_camera_at_a_finer_resolution(vima5):
    vima5.reset(0)
    small = vima5.observe()
    large = vima5.render_views((512, 1024))
    assert vima5.observe() is small  # rendering for a model changes nothing the agent or the tools see
    for name, view in large.items():
        centre = np.array([[0.5, 0.0, 0.0]])
        rows, cols = view.world_to_pixels(centre)
        small_rows, small_cols = small.views[name].world_to_pixels(centre)
        assert rows[0] + 0.5 == pytest.approx((small_rows[0] + 0.5) * 4, abs=0.05)
        assert cols[0] + 0.5 == pytest.approx((small_cols[0] + 0.5) * 4, abs=0.05)
        for object_id in small.objects.values():  # every object is where the small view shows it, 4 times finer
            r, c = np.nonzero(small.views[name].segmentation == object_id)
            if len(r):
                hit = view.segmentation[(r * 4 + 2).clip(0, 511), (c * 4 + 2).clip(0, 1023)]
                assert (hit == object_id).mean() > 0.8
    assert isinstance(vima5, RendersViews)


def test_a_narrower_image_still_shows_the_whole_table(vima5):
    square = vima5.render_views((256, 256))["top"]
    for corner in ((0.25, -0.5, 0.0), (0.75, 0.5, 0.0)):
        rows, cols = square.world_to_pixels(np.array([corner]))
        assert -0.501 <= rows[0] <= 255.501 and -0.501 <= cols[0] <= 255.501  # within the image's edges


# --- the grid overlay -----------------------------------------------------------------------------------


def line_width(image: np.ndarray, column: int) -> int:
    """The widest run of white grid-line rows in one column of a grid overlay."""
    white = np.all(image[:, column] == 255, axis=-1)
    runs, run = [], 0
    for pixel in white:
        run = run + 1 if pixel else 0
        runs.append(run)
    return max(runs)


def label_height(image: np.ndarray) -> int:
    """Rows spanned by the yellow label of cell A1 (the overlay's top-left cell)."""
    cell = image[: image.shape[0] // 5, : image.shape[1] // 10].astype(int)
    yellow = (cell[..., 0] > 180) & (cell[..., 1] > 180) & (cell[..., 2] < 90)
    rows = np.nonzero(yellow.any(axis=1))[0]
    return int(rows.max() - rows.min() + 1)


@pytest.mark.slow
def test_the_grid_overlay_scales_with_the_image_it_is_drawn_over(vima5):
    vima5.reset(0)
    sizes = {}
    for size in ((512, 1024), (1024, 2048)):
        overlay = grid_overlay(vima5.render_views(size)["top"])
        assert overlay.shape == (*size, 3)  # a view a model can read is drawn on as it is
        sizes[size] = line_width(overlay, column=size[1] // 20 + 3)
    assert sizes[(512, 1024)] == 1 and sizes[(1024, 2048)] == 2
    small, large = (label_height(grid_overlay(vima5.render_views(size)["top"])) for size in ((512, 1024), (1024, 2048)))
    assert small >= 12 and large == pytest.approx(2 * small, abs=3)  # labels legible, and as tall twice as large


# --- a world that cannot render larger --------------------------------------------------------------------


def test_a_world_that_cannot_render_larger_is_upsampled_and_says_so(caplog):
    robot = ModelViewRobot(StillRobot(), (192, 256))
    assert robot.upsampled
    with caplog.at_level(logging.WARNING, logger="ive.world"):
        observation = robot.observe()
        assert robot.observe() is observation  # extended once per observation of the world
    assert "cannot render its views at 192x256" in caplog.text and caplog.text.count("cannot render") == 1
    own, shown = observation.view("top"), observation.model_view("top")
    assert own.shape == (96, 128) and shown.shape == (192, 256)
    assert np.array_equal(shown.rgb[::2, ::2], own.rgb)  # nearest neighbour: no detail is made up
    point = np.array([[0.5, 0.1, 0.04]])
    (r1, c1), (r2, c2) = own.world_to_pixels(point), shown.world_to_pixels(point)
    assert r2[0] + 0.5 == pytest.approx((r1[0] + 0.5) * 2) and c2[0] + 0.5 == pytest.approx((c1[0] + 0.5) * 2)


def test_resize_view_keeps_segmentation_and_depth_aligned_with_the_camera():
    view = StillRobot().observe().view("top")
    larger = resize_view(view, (288, 384))
    rows, cols = np.nonzero(larger.segmentation >= 0)
    points = larger.pixels_to_world(rows, cols)
    assert np.allclose(points[:, 2], 0.04, atol=1e-6)  # every object pixel lands on a block's top


# --- the record/replay cache tells sizes apart ----------------------------------------------------------


def test_requests_with_images_of_different_sizes_are_different_requests(vima5):
    vima5.reset(0)
    from ive.agent.images import png_bytes

    def request(size):
        views = vima5.render_views(size)
        parts = tuple(ImagePart(png_bytes(views[n].rgb), n) for n in ("top", "front"))
        return ChatRequest((Message("user", "describe", parts),), module="describer")

    assert request_key(request((256, 512)), "m") != request_key(request((512, 1024)), "m")
    assert request_key(request((512, 1024)), "m") == request_key(request((512, 1024)), "m")


# --- bad sizes ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "size"), [("512x1024", (512, 1024)), ("4x", (512, 1024)), ("x2", (256, 512)), ("256 x 256", (256, 256))]
)
def test_an_image_size_is_height_by_width_or_a_scale_of_the_simulators(text, size):
    assert parse_image_size(text) == size


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("0x0", "sides must be 16 to 2048 pixels, got 0 x 0"),
        ("512x99999", "sides must be 16 to 2048 pixels"),
        ("-5x10", "sides must be 16 to 2048"),
        ("big", "HEIGHTxWIDTH (e.g. 512x1024) or a whole scale 1-8 of 128x256"),
        ("512", "got '512'"),
        ("9x", "whole scale 1-8"),
        ("512x1024x3", "got '512x1024x3'"),
    ],
)
def test_a_bad_image_size_is_refused_saying_what_was_expected(text, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        parse_image_size(text)


def test_the_config_refuses_bad_sizes_and_sizes_no_model_sees():
    with pytest.raises(ConfigError, match="image_size: .*sides must be 16 to 2048"):
        LoopAgent(image_size=(8, 8))
    with pytest.raises(ConfigError, match=r"image_size: an image size is \(height, width\)"):
        LoopAgent(image_size=(512.5, 1024))
    with pytest.raises(ConfigError, match="--image-size sets the images a model is shown, and --scene-as-text"):
        LoopAgent(image_size=(512, 1024), scene_as_text=True)
    with pytest.raises(ConfigError, match="--image-size sets what a model is shown, and no module of this run calls"):
        LoopAgent(image_size=(512, 1024)).check()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--image-size", "0x0"], "--image-size: image size '0x0': an image size's sides must be 16 to 2048"),
        (["--image-size", "huge"], "--image-size: an image size is HEIGHTxWIDTH"),
        (["--image-size", "512x1024"], "no module of this run calls a model"),
        (["--image-size", "512x1024", "--scene-as-text", "--model", "gpt-4o"], "pick one"),
    ],
)
def test_the_cli_refuses_a_bad_image_size_in_one_line(args, message, tmp_path):
    result = runner.invoke(app, ["explore", "--steps", "1", "--out", str(tmp_path / "run"), *args])
    assert result.exit_code == 2, result.output
    assert message in " ".join(result.output.split())
    assert not (tmp_path / "run").exists()


def test_the_banner_states_the_image_size(fake_server, tmp_path):
    fake_server.script(default=EXPLORER_REPLY)
    result = runner.invoke(
        app,
        [
            "explore",
            "--steps",
            "1",
            "--explorer",
            f"openai-compat:fake@{fake_server.url}",
            "--image-size",
            "2x",
            "--no-frames",
            "--out",
            str(tmp_path / "run"),
        ],
    )
    assert result.exit_code == 0, result.output
    assert "model images 256x512 (perception keeps the world's own)" in " ".join(result.output.split())


# --- resuming -----------------------------------------------------------------------------------------


class Interrupted(Exception):
    """Raised by the progress callback to stop a run after its first interaction, as Ctrl-C would."""


@pytest.mark.parametrize("cut_at", [1, 2])  # mid-plan, and after the first plan's two skills
@pytest.mark.slow
def test_a_resumed_run_shows_the_model_the_same_larger_views(fake_server, tmp_path, cut_at):
    from ive.methods import explore, resume
    from ive.runs.store import RunStore

    fake_server.script(default=EXPLORER_REPLY)
    config = config_for(
        "ive", steps=4, explorer=f"openai-compat:fake@{fake_server.url}", image_size=(256, 512), save_frames=False
    )

    def stop_after_one(progress) -> None:
        if progress.step == cut_at:
            raise Interrupted

    explore(config, tmp_path / "whole")
    with pytest.raises(Interrupted):
        explore(config, tmp_path / "cut", stop_after_one)
    resume(tmp_path / "cut")

    def images(out):
        with RunStore.open(out / "run.sqlite") as store:
            return [call.image_sha256 for call in store.model_calls()]

    whole = images(tmp_path / "whole")
    assert len(whole) >= 2 and images(tmp_path / "cut") == whole
