"""`ive export --format lerobot`: a run becomes a LeRobot v3.0 dataset, checked against the v3.0 layout field by
field (lerobot 0.4.x's `lerobot.datasets.utils` and `lerobot_dataset.py`) and read back with pyarrow the way
LeRobot reads it: the data files globbed, an episode's frames sliced by its dataset_from/to_index."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

pa = pytest.importorskip("pyarrow", reason="the LeRobot export needs pyarrow (extra 'learn')")
pq = pytest.importorskip("pyarrow.parquet")

from ive.downstream.data import load_run  # noqa: E402
from ive.downstream.export import DEFAULT_FEATURES, export_lerobot  # noqa: E402
from ive.methods import config_for, explore  # noqa: E402

STATS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
IMAGE_KEYS = ("observation.images.top", "observation.images.front")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """The random tool selector, 12 interactions in two episodes of 6, frames saved (some skills fail unexecuted)."""
    out = tmp_path_factory.mktemp("export") / "run"
    explore(config_for("random", steps=12, episode_length=6, seed=3, save_frames=True), out)
    return out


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
    assert info["total_frames"] == len(run.transitions)  # one frame per executed interaction
    assert info["total_episodes"] == len({t.episode for t in run.transitions}) == 2
    assert info["total_tasks"] == len({t.skill for t in run.transitions})
    assert (info["chunks_size"], info["data_files_size_in_mb"], info["video_files_size_in_mb"]) == (1000, 100, 200)
    assert info["splits"] == {"train": "0:2"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] is None
    assert isinstance(info["fps"], int) and isinstance(info["robot_type"], str)


def test_features_name_both_views_the_action_the_graphs_and_the_flags(dataset):
    features = read_json(dataset / "meta/info.json")["features"]
    for key in IMAGE_KEYS:
        assert features[key] == {"dtype": "image", "shape": [128, 256, 3], "names": ["height", "width", "channels"]}
    assert features["action"] == {
        "dtype": "float32", "shape": [5], "names": ["pick_x", "pick_y", "place_x", "place_y", "rotation"]
    }  # fmt: skip
    state = features["observation.environment_state"]
    assert state["dtype"] == "float32" and state["shape"] == [15] and len(state["names"]) == 15  # 5 objects x xyz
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
    assert [r["interaction"] for r in rows] == [t.step for t in run.transitions]
    np.testing.assert_allclose([r["action"] for r in rows], [t.action for t in run.transitions], atol=1e-6)
    assert [r["next.success"] for r in rows] == [t.succeeded for t in run.transitions]
    first = rows[0]
    assert first["scene_graph"] == run.episodes[0].eval_graph and first["frame_index"] == 0


def test_each_frame_shows_the_scene_before_its_action_and_the_next_frame_the_scene_after(dataset, run_dir):
    rows = pq.read_table(dataset / "data/chunk-000/file-000.parquet").to_pylist()
    for row, following in zip(rows, rows[1:], strict=False):
        if following["episode_index"] == row["episode_index"]:
            assert following["scene_graph"] == row["next.scene_graph"]
            assert following["observation.images.top"]["bytes"] == _saved(run_dir, row["interaction"], "top")
    assert [r["next.done"] for r in rows].count(True) == 2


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
