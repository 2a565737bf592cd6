"""`ive export --format lerobot`: a run becomes a LeRobot v3.0 dataset, checked against the v3.0 layout field by
field (lerobot 0.4.x's `lerobot.datasets.utils` and `lerobot_dataset.py`) and read back with pyarrow the way
LeRobot reads it: the data files globbed, an episode's frames sliced by its dataset_from/to_index.

With LeRobot itself (`LEROBOT_VERSION`, in an environment of its own: it pins torch < 2.11), the last test loads
the export with `LeRobotDataset` and trains its Diffusion Policy for a few steps with `lerobot-train`. It finds
LeRobot through ``IVE_LEROBOT_PYTHON`` (that environment's python) or a ``lerobot-train`` on PATH, and skips
without either."""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

pa = pytest.importorskip("pyarrow", reason="the LeRobot export needs pyarrow (extra 'learn')")
pq = pytest.importorskip("pyarrow.parquet")

from ive.downstream.data import load_run  # noqa: E402
from ive.downstream.export import DEFAULT_FEATURES, REST_XY, STATE_NAMES, export_lerobot  # noqa: E402

STATS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
IMAGE_KEYS = ("observation.images.top", "observation.images.front")
LEROBOT_VERSION = "0.4.4"
"""The LeRobot release the training test was written against (`pip install lerobot==0.4.4`, Python 3.11)."""


@pytest.fixture(scope="module")
def run_dir(finished_run) -> Path:
    """The random tool selector, 12 interactions in two episodes of 6, frames saved (some skills fail unexecuted)."""
    return finished_run("random", steps=12, episode_length=6, seed=3, save_frames=True)


@pytest.fixture(scope="module")
def dataset(run_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export") / "lerobot"
    export_lerobot(run_dir, out)
    return out


def read_json(path: Path) -> dict:
    return json.loads(path.read_text())


def test_info_json_has_every_v30_field(dataset, run_dir):
    info = read_json(dataset / "meta/info.json")
    run = load_run(run_dir)
    assert info["codebase_version"] == "v3.0"
    assert set(info) == {
        "codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
        "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path", "features",
    }  # fmt: skip
    # one frame per executed interaction, and each episode's final scene
    assert info["total_episodes"] == len({t.episode for t in run.transitions}) == 2
    assert info["total_frames"] == len(run.transitions) + info["total_episodes"]
    assert info["total_tasks"] == len({t.skill for t in run.transitions})
    assert (info["chunks_size"], info["data_files_size_in_mb"], info["video_files_size_in_mb"]) == (1000, 100, 200)
    assert info["splits"] == {"train": "0:2"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] is None
    assert isinstance(info["fps"], int) and isinstance(info["robot_type"], str)


def test_features_name_both_views_the_action_the_states_the_graphs_and_the_flags(dataset):
    features = read_json(dataset / "meta/info.json")["features"]
    for key in IMAGE_KEYS:
        assert features[key] == {"dtype": "image", "shape": [128, 256, 3], "names": ["height", "width", "channels"]}
    assert features["action"] == {
        "dtype": "float32", "shape": [5], "names": ["pick_x", "pick_y", "place_x", "place_y", "rotation"]
    }  # fmt: skip
    assert features["observation.state"] == {"dtype": "float32", "shape": [6], "names": list(STATE_NAMES)}
    assert STATE_NAMES == ("cup_x", "cup_y", "suction_on", "last_pick_x", "last_pick_y", "last_pick_held")
    env = features["observation.environment_state"]
    assert env["dtype"] == "float32" and env["shape"] == [35] == [len(env["names"])]  # 5 objects x (xyz + xyzw)
    objects = [name.rsplit(".", 1)[0] for name in env["names"][::7]]
    assert objects == sorted(objects) and len(set(objects)) == 5
    assert env["names"][:7] == [f"{objects[0]}.{part}" for part in ("x", "y", "z", "qx", "qy", "qz", "qw")]
    for key in ("scene_graph", "next.scene_graph"):
        assert features[key] == {"dtype": "string", "shape": [1], "names": None}
    for key in ("next.success", "next.done"):
        assert features[key] == {"dtype": "bool", "shape": [1], "names": None}
    for key, feature in DEFAULT_FEATURES.items():
        assert features[key] == feature
    for key, feature in features.items():
        assert "/" not in key and set(feature) >= {"dtype", "shape", "names"}


def test_data_rows_carry_the_index_columns_and_images(dataset, run_dir):
    info = read_json(dataset / "meta/info.json")
    table = pq.read_table(dataset / "data/chunk-000/file-000.parquet")
    schema = table.schema
    assert schema.field("timestamp").type == pa.float32()
    for key in ("frame_index", "episode_index", "index", "task_index", "interaction"):
        assert schema.field(key).type == pa.int64()
    assert schema.field("action").type == pa.list_(pa.float32(), 5)
    assert schema.field("next.success").type == pa.bool_()
    assert schema.field("scene_graph").type == pa.string()
    for key in IMAGE_KEYS:
        assert schema.field(key).type == pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    hf = json.loads(schema.metadata[b"huggingface"])["info"]["features"]
    assert hf["observation.images.top"] == {"_type": "Image"} and hf["action"]["length"] == 5

    rows = table.to_pylist()
    assert [r["index"] for r in rows] == list(range(info["total_frames"]))
    for row in rows:
        assert row["timestamp"] == pytest.approx(row["frame_index"] / info["fps"])
        image = Image.open(io.BytesIO(row["observation.images.top"]["bytes"]))
        assert image.size == (256, 128) and image.format == "PNG"
    run = load_run(run_dir)
    executed = [r for r in rows if not r["next.done"]]  # every frame but the episodes' final ones
    assert [r["interaction"] for r in executed] == [t.step for t in run.transitions]
    np.testing.assert_allclose([r["action"] for r in executed], [t.action for t in run.transitions], atol=1e-6)
    assert [r["next.success"] for r in executed] == [t.succeeded for t in run.transitions]
    first = rows[0]
    assert first["scene_graph"] == run.episodes[0].eval_graph and first["frame_index"] == 0


def test_each_frame_shows_the_scene_before_its_action_and_the_next_frame_the_scene_after(dataset, run_dir):
    rows = pq.read_table(dataset / "data/chunk-000/file-000.parquet").to_pylist()
    for row, following in zip(rows, rows[1:], strict=False):
        if following["episode_index"] == row["episode_index"]:
            assert following["scene_graph"] == row["next.scene_graph"]
            assert following["observation.images.top"]["bytes"] == _saved(run_dir, row["interaction"], "top")
    assert [r["next.done"] for r in rows].count(True) == 2


def test_each_episode_ends_with_the_scene_after_its_last_interaction_and_a_no_op(dataset, run_dir):
    rows = pq.read_table(dataset / "data/chunk-000/file-000.parquet").to_pylist()
    episodes = pq.read_table(dataset / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    run = load_run(run_dir)
    for e in episodes:
        frames = rows[e["dataset_from_index"] : e["dataset_to_index"]]
        transitions = [t for t in run.transitions if t.episode == e["episode_index"]]
        assert len(frames) == len(transitions) + 1
        assert [f["next.done"] for f in frames] == [False] * len(transitions) + [True]
        final, last = frames[-1], transitions[-1]
        assert final["frame_index"] == len(transitions) and final["interaction"] == -1
        assert final["observation.images.top"]["bytes"] == _saved(run_dir, last.step, "top")
        assert final["observation.images.front"]["bytes"] == _saved(run_dir, last.step, "front")
        assert final["scene_graph"] == final["next.scene_graph"] == last.graph_after
        assert final["next.success"] is False and final["task_index"] == frames[-2]["task_index"]
        cup = final["observation.state"][:2]
        np.testing.assert_allclose(cup, last.action[2:4], atol=1e-6)  # the cup is over the last place point
        np.testing.assert_allclose(final["action"], [*cup, *cup, 0.0], atol=1e-6)  # pick = place there, no turn


def test_the_state_is_the_suction_cup_after_the_interaction_before(dataset, run_dir):
    rows = pq.read_table(dataset / "data/chunk-000/file-000.parquet").to_pylist()
    for row, following in zip(rows, rows[1:], strict=False):
        state = dict(zip(STATE_NAMES, row["observation.state"], strict=True))
        assert state["suction_on"] == 0.0  # every primitive ends by releasing
        if row["frame_index"] == 0:
            np.testing.assert_allclose([state["cup_x"], state["cup_y"]], REST_XY, atol=1e-6)
            assert state["last_pick_held"] == 0.0
        if following["episode_index"] == row["episode_index"]:
            pick_x, pick_y, place_x, place_y, _ = row["action"]
            np.testing.assert_allclose(following["observation.state"][:2], [place_x, place_y], atol=1e-6)
            np.testing.assert_allclose(following["observation.state"][3:5], [pick_x, pick_y], atol=1e-6)
    run = load_run(run_dir)
    held = [r["observation.state"][5] for r in rows if r["frame_index"] > 0]
    assert held == [float(t.picked) for t in run.transitions]


def test_the_environment_state_is_every_objects_logged_pose_in_the_frame(dataset, run_dir):
    features = read_json(dataset / "meta/info.json")["features"]
    objects = [name.rsplit(".", 1)[0] for name in features["observation.environment_state"]["names"][::7]]
    rows = pq.read_table(dataset / "data/chunk-000/file-000.parquet").to_pylist()
    run = load_run(run_dir)

    def flat(poses):
        return [v for name in objects for v in (*poses[name].position, *poses[name].orientation)]

    by_episode = {}
    for t in run.transitions:
        by_episode.setdefault(t.episode, []).append(t)
    expected = []
    for episode, transitions in by_episode.items():
        expected.append(flat(run.episodes[episode].poses))
        expected += [flat(t.poses_after) for t in transitions]  # each frame after the first shows the scene after one
    np.testing.assert_allclose([r["observation.environment_state"] for r in rows], expected, atol=1e-6)
    quaternions = np.array([r["observation.environment_state"] for r in rows]).reshape(len(rows), -1, 7)[..., 3:]
    np.testing.assert_allclose(np.linalg.norm(quaternions, axis=-1), 1.0, atol=1e-4)


def _saved(run_dir: Path, step: int, view: str) -> bytes:
    return (run_dir / "frames" / f"step{step:05d}_{view}.png").read_bytes()


def test_tasks_parquet_is_indexed_by_the_skill_text_as_pandas_writes_it(dataset):
    table = pq.read_table(dataset / "meta/tasks.parquet")
    assert table.column_names == ["task_index", "__index_level_0__"]
    pandas = json.loads(table.schema.metadata[b"pandas"])
    assert pandas["index_columns"] == ["__index_level_0__"]
    tasks = table.column("__index_level_0__").to_pylist()
    assert table.column("task_index").to_pylist() == list(range(len(tasks)))
    assert all(task.startswith(("move(", "arrange(")) for task in tasks)
    data = pq.read_table(dataset / "data/chunk-000/file-000.parquet", columns=["task_index", "interaction"])
    assert set(data.column("task_index").to_pylist()) == set(range(len(tasks)))


def test_episodes_parquet_locates_every_episode_and_holds_its_stats(dataset):
    episodes = pq.read_table(dataset / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in episodes] == [0, 1]
    assert episodes[0]["dataset_from_index"] == 0
    assert episodes[0]["dataset_to_index"] == episodes[1]["dataset_from_index"]
    for e in episodes:
        assert e["length"] == e["dataset_to_index"] - e["dataset_from_index"] > 0
        assert (e["data/chunk_index"], e["data/file_index"]) == (0, 0)
        assert (e["meta/episodes/chunk_index"], e["meta/episodes/file_index"]) == (0, 0)
        assert isinstance(e["tasks"], list) and e["tasks"]
        assert np.array(e["stats/observation.images.top/mean"]).shape == (3, 1, 1)
        assert e["stats/action/count"] == [e["length"]]
        assert {k.split("/")[-1] for k in e if k.startswith("stats/action/")} == STATS

    # LeRobot's reader: every data file at once, an episode's frames by its index range
    data = pq.ParquetDataset(sorted(str(p) for p in (dataset / "data").glob("*/*.parquet"))).read()
    for e in episodes:
        frames = data.slice(e["dataset_from_index"], e["length"]).column("episode_index").to_pylist()
        assert frames == [e["episode_index"]] * e["length"]


def test_stats_json_has_every_statistic_in_lerobot_shapes(dataset):
    stats = read_json(dataset / "meta/stats.json")
    info = read_json(dataset / "meta/info.json")
    numeric = {k for k, f in info["features"].items() if f["dtype"] != "string"}
    assert set(stats) == numeric
    for key, values in stats.items():
        assert set(values) == STATS, key
        assert values["count"] == ([info["total_frames"]])
    for key in IMAGE_KEYS:
        mean = np.array(stats[key]["mean"])
        assert mean.shape == (3, 1, 1) and ((mean >= 0) & (mean <= 1)).all()
    action = stats["action"]
    assert len(action["mean"]) == 5 and all(lo <= hi for lo, hi in zip(action["min"], action["max"], strict=True))
    assert len(stats["observation.state"]["mean"]) == 6 and len(stats["observation.environment_state"]["std"]) == 35


def test_a_run_without_frames_exports_the_same_images_rendered_from_its_poses(run_dir, dataset, tmp_path):
    bare = tmp_path / "bare-run"
    shutil.copytree(run_dir, bare, ignore=shutil.ignore_patterns("frames"))
    export_lerobot(bare, tmp_path / "rendered")
    saved = pq.read_table(dataset / "data/chunk-000/file-000.parquet").to_pylist()
    rendered = pq.read_table(tmp_path / "rendered/data/chunk-000/file-000.parquet").to_pylist()
    assert len(saved) == len(rendered)
    for a, b in zip(saved, rendered, strict=True):
        for key in IMAGE_KEYS:
            assert np.array_equal(_pixels(a[key]["bytes"]), _pixels(b[key]["bytes"]))


def _pixels(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def test_a_video_export_keeps_the_frames_in_one_mp4_per_view(run_dir, tmp_path):
    av = pytest.importorskip("av", reason="--video needs PyAV (extra 'learn')")
    out = tmp_path / "video"
    export_lerobot(run_dir, out, video=True)
    info = read_json(out / "meta/info.json")
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    episodes = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    for key in IMAGE_KEYS:
        feature = info["features"][key]
        assert feature["dtype"] == "video"
        assert feature["info"]["video.fps"] == info["fps"] and feature["info"]["has_audio"] is False
        with av.open(str(out / f"videos/{key}/chunk-000/file-000.mp4")) as container:
            frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
        assert len(frames) == info["total_frames"] and frames[0].shape == (128, 256, 3)
        last = episodes[-1]
        assert last[f"videos/{key}/to_timestamp"] == pytest.approx(info["total_frames"] / info["fps"])
        assert episodes[1][f"videos/{key}/from_timestamp"] == episodes[0][f"videos/{key}/to_timestamp"]
    assert key not in pq.read_table(out / "data/chunk-000/file-000.parquet").column_names


def test_export_refuses_a_directory_that_holds_something(run_dir, dataset):
    from ive.downstream import DownstreamError

    with pytest.raises(DownstreamError, match="not empty"):
        export_lerobot(run_dir, dataset)


# --- LeRobot itself ---------------------------------------------------------------------------------------------


def lerobot_python() -> Path | None:
    """The python of an environment with LeRobot: ``IVE_LEROBOT_PYTHON``, else that of a ``lerobot-train`` on PATH."""
    configured = os.environ.get("IVE_LEROBOT_PYTHON")
    if configured:
        return Path(configured)
    train = shutil.which("lerobot-train")
    if train is None:
        return None
    sibling = Path(train).with_name("python")
    if sibling.is_file():
        return sibling
    first = Path(train).read_text(errors="replace").splitlines()[:1]
    return Path(first[0][2:].split()[0]) if first and first[0].startswith("#!/") else None


def offline_environment(home: Path) -> dict[str, str]:
    """The environment for LeRobot: its own python (none of this one's), offline, no wandb, CPU, caches in `home`."""
    env = {k: v for k, v in os.environ.items() if k not in {"VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME"}}
    env |= {
        "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "HF_HUB_DISABLE_TELEMETRY": "1",
        "WANDB_MODE": "disabled", "WANDB_DISABLED": "true", "CUDA_VISIBLE_DEVICES": "", "HF_HOME": str(home),
        "HF_LEROBOT_HOME": str(home / "lerobot"), "TORCH_HOME": str(home / "torch"), "PYTHONNOUSERSITE": "1",
    }  # fmt: skip
    return env


LOAD_WITH_LEROBOT = textwrap.dedent(
    """
    import json, sys
    import lerobot
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset("ive/export", root=sys.argv[1])
    episodes = dataset.meta.episodes
    frames = [dataset[i] for i in range(len(dataset))]
    print(json.dumps({
        "version": lerobot.__version__,
        "len": len(dataset), "num_episodes": dataset.num_episodes, "fps": dataset.fps,
        "from": [int(i) for i in episodes["dataset_from_index"]], "to": [int(i) for i in episodes["dataset_to_index"]],
        "shapes": {k: list(v.shape) for k, v in frames[0].items() if hasattr(v, "shape")},
        "episode_index": [int(f["episode_index"]) for f in frames],
        "frame_index": [int(f["frame_index"]) for f in frames],
        "done": [bool(f["next.done"]) for f in frames],
        "state": [f["observation.state"].tolist() for f in frames],
        "task": [f["task"] for f in frames],
    }))
    """
)


@pytest.mark.slow
def test_lerobot_loads_the_export_and_trains_its_diffusion_policy_on_it(dataset, tmp_path):
    """LeRobot (`LEROBOT_VERSION`) reads every frame, final ones included, and `lerobot-train` runs 3 steps of
    its Diffusion Policy (tiny, no pretrained backbone, CPU, offline) and saves a checkpoint; about 30 s."""
    python = lerobot_python()
    if python is None:
        pytest.skip(
            f"LeRobot is not installed: set IVE_LEROBOT_PYTHON to the python of an environment with "
            f"lerobot=={LEROBOT_VERSION} (Python 3.11; it pins torch < 2.11), or put its lerobot-train on PATH"
        )
    assert python.is_file(), f"IVE_LEROBOT_PYTHON={python} is not a file"
    env = offline_environment(tmp_path / "home")
    loaded = subprocess.run(
        [str(python), "-c", LOAD_WITH_LEROBOT, str(dataset)],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert loaded.returncode == 0, loaded.stderr[-4000:]
    summary = json.loads(loaded.stdout.strip().splitlines()[-1])
    if summary["version"] != LEROBOT_VERSION:
        pytest.skip(f"{python} has lerobot {summary['version']}; this test pins lerobot=={LEROBOT_VERSION}")

    info = read_json(dataset / "meta/info.json")
    rows = pq.read_table(dataset / "data/chunk-000/file-000.parquet", columns=["observation.state", "task_index"])
    tasks = pq.read_table(dataset / "meta/tasks.parquet").column("__index_level_0__").to_pylist()
    assert summary["len"] == info["total_frames"] and summary["num_episodes"] == info["total_episodes"] == 2
    assert summary["fps"] == info["fps"]
    assert summary["from"][0] == 0 and summary["to"][-1] == summary["len"] and summary["from"][1] == summary["to"][0]
    assert summary["shapes"] == {
        "observation.images.top": [3, 128, 256], "observation.images.front": [3, 128, 256], "action": [5],
        "observation.state": [6], "observation.environment_state": [35], "next.success": [], "next.done": [],
        "interaction": [], "timestamp": [], "frame_index": [], "episode_index": [], "index": [], "task_index": [],
    }  # fmt: skip
    for episode, (start, end) in enumerate(zip(summary["from"], summary["to"], strict=True)):
        assert summary["episode_index"][start:end] == [episode] * (end - start)
        assert summary["frame_index"][start:end] == list(range(end - start))
        assert summary["done"][start:end] == [False] * (end - start - 1) + [True]  # the final frame is there
    np.testing.assert_allclose(summary["state"], rows.column("observation.state").to_pylist(), atol=1e-6)
    assert summary["task"] == [tasks[i] for i in rows.column("task_index").to_pylist()]

    out = tmp_path / "train"
    command = [
        str(python), "-m", "lerobot.scripts.lerobot_train",  # what lerobot-train runs
        "--dataset.repo_id=ive/export", f"--dataset.root={dataset}",
        "--policy.type=diffusion", "--policy.device=cpu", "--policy.push_to_hub=false",
        "--policy.pretrained_backbone_weights=null", "--policy.n_obs_steps=2", "--policy.horizon=4",
        "--policy.n_action_steps=2", "--policy.drop_n_last_frames=1", "--policy.down_dims=[16,32]",
        "--policy.diffusion_step_embed_dim=16", "--policy.spatial_softmax_num_keypoints=8",
        "--policy.num_train_timesteps=10", f"--output_dir={out}", "--steps=3", "--batch_size=2", "--num_workers=0",
        "--log_freq=1", "--save_freq=3", "--eval_freq=0", "--wandb.enable=false", "--seed=0",
    ]  # fmt: skip
    started = time.monotonic()
    trained = subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    log = trained.stdout + trained.stderr
    assert trained.returncode == 0, log[-4000:]
    assert "step:3 " in log, log[-4000:]
    model = out / "checkpoints/000003/pretrained_model"
    assert (model / "model.safetensors").is_file(), sorted(str(p) for p in out.rglob("*"))
    policy = read_json(model / "config.json")
    assert policy["type"] == "diffusion" and policy["pretrained_backbone_weights"] is None
    assert set(policy["input_features"]) == {*IMAGE_KEYS, "observation.state", "observation.environment_state"}
    assert policy["output_features"]["action"]["shape"] == [5]
    print(f"lerobot {summary['version']}: 3 Diffusion Policy steps in {time.monotonic() - started:.1f} s")
