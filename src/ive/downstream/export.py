"""`ive export --format lerobot`: a run directory as a LeRobot v3.0 dataset, written with pyarrow and Pillow/PyAV.

An episode of N executed interactions is N + 1 LeRobot frames, one per scene it passed through. Frame i < N
is the scene before interaction i (both views), the action taken there (pick x, y, place x, y, rotation),
the skill as the task, the scene graphs before and after, the success flag and the run's interaction
number. Interactions that executed nothing left the scene unchanged, so they are left out and frame i + 1
shows the scene after interaction i. The final frame N shows the scene after the episode's last executed
interaction; LeRobot gives every frame an action, and this one's is the no-op of a pick-place robot: pick
and place both where the cup is, no turn (never executed: the run ended there). It carries
``next.done`` = True (False on every other frame), ``next.success`` = False (it executed no skill),
``interaction`` = -1, both graphs equal to the scene's, and the episode's last skill as its task (the scene
that skill left, where a policy given it should stop). `fps` is 1: one interaction per second of timestamps.

Observations besides the views:

- ``observation.state`` (`STATE_NAMES`): the suction tool, as a pick-place primitive robot knows it. Every
  primitive ends by releasing, so between interactions the cup is empty, suction off, lifted over the
  last place point; it starts each episode at rest (`REST_XY`: the middle of the workspace edge nearest
  the robot). ``cup_x``, ``cup_y``: where it is; ``suction_on``: 0 (always, between primitives);
  ``last_pick_x``, ``last_pick_y``: where it last picked (`REST_XY` before the first); ``last_pick_held``:
  whether that pick held an object (its suction seal), 0 before the first. The floating cup has no modelled
  orientation; the turn is in the action.
- ``observation.environment_state``: the objects' ground-truth poses (privileged), from the run's logged
  poses: per object, in sorted name order, position x, y, z (m) and orientation quaternion qx, qy, qz, qw
  (names ``<object>.<x|y|z|qx|qy|qz|qw>``).

Layout (LeRobot's `lerobot.datasets.utils`, codebase v3.0), everything it reads to load the dataset:

- ``meta/info.json``: codebase_version, robot_type, totals, chunks_size, file size limits, fps, splits,
  data_path, video_path, features (dtype, shape, names; a video feature's ``info`` block);
- ``meta/stats.json``: min, max, mean, std, count, q01, q10, q50, q90, q99 per numeric feature (images per
  channel, shape (3, 1, 1), in [0, 1]);
- ``meta/tasks.parquet``: the task strings as the (pandas) index, column ``task_index``;
- ``meta/episodes/chunk-000/file-000.parquet``: episode_index, tasks, length, data/chunk_index,
  data/file_index, dataset_from_index, dataset_to_index, per video key its chunk, file and timestamps,
  meta/episodes/chunk_index and file_index, and the per-episode stats as ``stats/<feature>/<stat>``;
- ``data/chunk-CCC/file-FFF.parquet``: every frame's features with timestamp, frame_index, episode_index,
  index and task_index; an image is a struct of PNG bytes and a path;
- ``videos/<key>/chunk-CCC/file-FFF.mp4`` with ``video=True`` (AV1, as LeRobot encodes; lossy, so keep the
  PNG frames for world-model work).

This module needs pyarrow (and av for video), not torch; it knows nothing of learning.
"""

from __future__ import annotations

import io
import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from ive.runs.recorder import FRAMES_DIR
from ive.runs.store import PoseRecord
from ive.world import DEFAULT_WORKSPACE

from .config import DownstreamError, require
from .data import ACTION_NAMES, VIEWS, ExplorerRun, FrameReader, Transition, load_run
from .progress import OnStage, StageProgress, silent

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
ROBOT_TYPE = "ive_floating_suction"
FPS = 1

STATE_NAMES = ("cup_x", "cup_y", "suction_on", "last_pick_x", "last_pick_y", "last_pick_held")
"""`observation.state`: the suction cup's xy (m), its suction, and its last pick point and whether it held."""

REST_XY = (DEFAULT_WORKSPACE.x_min, (DEFAULT_WORKSPACE.y_min + DEFAULT_WORKSPACE.y_max) / 2)
"""Where the cup waits before an episode's first interaction: the middle of the workspace edge nearest the robot."""

POSE_NAMES = ("x", "y", "z", "qx", "qy", "qz", "qw")
"""Each object's part of `observation.environment_state`: its position (m) and orientation quaternion (x, y, z, w)."""

DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
"""The columns LeRobot adds to every frame (`lerobot.datasets.utils.DEFAULT_FEATURES`)."""


@dataclass(frozen=True)
class ExportResult:
    """What `export_lerobot` wrote: the dataset root, its totals and the files."""

    out: Path
    episodes: int
    frames: int
    tasks: int
    files: tuple[Path, ...]


@dataclass(frozen=True)
class _Frame:
    """One LeRobot frame of an episode: the scene `key` shown (a run frame key) and what the row says of it."""

    key: tuple[str, int]
    action: tuple[float, ...]
    state: tuple[float, ...]
    succeeded: bool
    done: bool
    graph: str
    next_graph: str
    interaction: int
    skill: str


def _episode_frames(transitions: Sequence[Transition]) -> list[_Frame]:
    """An episode's executed interactions as its frames: one before each, and the final scene after the last."""
    frames = []
    state = tool_state(None)
    for t in transitions:
        row = (t.before, t.action, state, t.succeeded, False, t.graph_before, t.graph_after, t.step, t.skill)
        frames.append(_Frame(*row))
        state = tool_state(t)
    last = transitions[-1]
    graph = last.graph_after
    frames.append(_Frame(last.after, hold_action(state), state, False, True, graph, graph, -1, last.skill))
    return frames


def tool_state(previous: Transition | None) -> tuple[float, ...]:
    """`observation.state` (`STATE_NAMES`) after the interaction `previous` (None: at rest, an episode's start)."""
    if previous is None:
        return (*REST_XY, 0.0, *REST_XY, 0.0)
    pick_x, pick_y, place_x, place_y, _ = previous.action
    return (float(place_x), float(place_y), 0.0, float(pick_x), float(pick_y), float(previous.picked))


def hold_action(state: tuple[float, ...]) -> tuple[float, ...]:
    """The no-op of a pick-place robot whose cup is at `state`: pick and place where it is, no turn."""
    return (state[0], state[1], state[0], state[1], 0.0)


def image_key(view: str) -> str:
    return f"observation.images.{view}"


def dataset_features(objects: Sequence[str], image_shape: tuple[int, int, int], video: bool) -> dict[str, Any]:
    """The `features` of info.json: both views, the action, the tool's state, the objects' poses, flags, graphs."""
    names = [f"{name}.{part}" for name in objects for part in POSE_NAMES]
    features: dict[str, Any] = {
        image_key(view): {
            "dtype": "video" if video else "image",
            "shape": list(image_shape),
            "names": ["height", "width", "channels"],
        }
        for view in VIEWS
    }
    features |= {
        "action": {"dtype": "float32", "shape": [len(ACTION_NAMES)], "names": list(ACTION_NAMES)},
        "observation.state": {"dtype": "float32", "shape": [len(STATE_NAMES)], "names": list(STATE_NAMES)},
        "observation.environment_state": {"dtype": "float32", "shape": [len(names)], "names": names},
        "next.success": {"dtype": "bool", "shape": [1], "names": None},
        "next.done": {"dtype": "bool", "shape": [1], "names": None},
        "scene_graph": {"dtype": "string", "shape": [1], "names": None},
        "next.scene_graph": {"dtype": "string", "shape": [1], "names": None},
        "interaction": {"dtype": "int64", "shape": [1], "names": None},
    }
    return features | DEFAULT_FEATURES


def export_lerobot(
    run_dir: Path,
    out: Path,
    *,
    video: bool = False,
    overwrite: bool = False,
    on_progress: OnStage = silent,
) -> ExportResult:
    """Write the run in `run_dir` as a LeRobot v3.0 dataset rooted at `out` (see the module docstring).

    Load it with ``LeRobotDataset("ive/<name>", root=out)`` (``video_backend="pyav"`` for a video export).
    DownstreamError if `out` exists and is not empty (unless `overwrite`), or the run executed nothing.
    """
    require("pyarrow", *(("av",) if video else ()))
    run = load_run(run_dir)
    if not run.transitions:
        raise DownstreamError(f"{run_dir} holds no executed interaction to export")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise DownstreamError(f"{out} exists and is not empty: choose another --out or pass --overwrite")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    return _Writer(run, out, video, on_progress).write()


class _Writer:
    """Writes one run's episodes in order: data rows, images or videos, per-episode stats, then the metadata."""

    def __init__(self, run: ExplorerRun, out: Path, video: bool, on_progress: OnStage) -> None:
        self.run = run
        self.out = out
        self.video = video
        self.on_progress = on_progress
        self.episodes = {e: _episode_frames(ts) for e, ts in _by_episode(run.transitions).items()}
        self.poses: dict[tuple[str, int], dict[str, PoseRecord]] = {
            ("start", e): dict(record.poses) for e, record in run.episodes.items() if record.poses
        }
        self.poses |= {t.after: t.poses_after for t in run.transitions if t.poses_after}
        self.objects: list[str] = []
        self.tasks: dict[str, int] = {}
        for frames in self.episodes.values():
            for f in frames:
                self.tasks.setdefault(f.skill, len(self.tasks))

    def write(self) -> ExportResult:
        import pyarrow as pa
        import pyarrow.parquet as pq

        total = sum(len(frames) for frames in self.episodes.values())
        rows: list[dict[str, Any]] = []
        records: list[dict[str, Any]] = []
        episode_stats: list[dict[str, dict[str, np.ndarray]]] = []
        video_frames: dict[str, list[np.ndarray]] = {view: [] for view in VIEWS}
        image_shape: tuple[int, int, int] | None = None
        with FrameReader(self.run) as reader:
            for new_index, frames in enumerate(self.episodes.values()):
                first = len(rows)
                images = {view: [reader.frame(f.key, view) for f in frames] for view in VIEWS}
                image_shape = image_shape or tuple(images["top"][0].shape)
                for i, f in enumerate(frames):
                    rows.append(self._row(f, new_index, i, first + i, images, reader))
                    self.on_progress(StageProgress("export", len(rows), total, "frames"))
                stats = self._episode_stats(rows[first:], images)
                episode_stats.append(stats)
                records.append(self._episode_record(new_index, frames, first, len(rows), stats))
                if self.video:
                    for view in VIEWS:
                        video_frames[view].extend(images[view])
        assert image_shape is not None
        features = dataset_features(self.objects, image_shape, self.video)
        files = self._write_data(rows, features, pa, pq)
        info_blocks: dict[str, dict[str, Any]] = {}
        if self.video:
            for view in VIEWS:
                path = self.out / VIDEO_PATH.format(video_key=image_key(view), chunk_index=0, file_index=0)
                info_blocks[image_key(view)] = _encode_video(video_frames[view], path, FPS)
                files.append(path)
            for key, block in info_blocks.items():
                features[key]["info"] = block
        files.append(self._write_episodes(records, pa, pq))
        files.append(self._write_tasks(pa, pq))
        files.append(_write_json(self.out / "meta/stats.json", _jsonable(aggregate_stats(episode_stats))))
        info = self._info(features, len(records), len(rows))
        files.append(_write_json(self.out / "meta/info.json", info))
        return ExportResult(self.out, len(records), len(rows), len(self.tasks), tuple(files))

    # --- rows ------------------------------------------------------------------------------------------

    def _row(
        self, f: _Frame, episode: int, frame: int, index: int, images: dict[str, list[np.ndarray]], reader: FrameReader
    ) -> dict[str, Any]:
        row: dict[str, Any] = {}
        if not self.video:
            for view in VIEWS:
                row[image_key(view)] = {
                    "bytes": _png_bytes(self.run.run_dir, f.key, view, images[view][frame]),
                    "path": f"frame-{frame:06d}.png",
                }
        row |= {
            "action": [float(a) for a in f.action],
            "observation.state": [float(v) for v in f.state],
            "observation.environment_state": self._object_poses(f.key, reader),
            "next.success": bool(f.succeeded),
            "next.done": bool(f.done),
            "scene_graph": f.graph,
            "next.scene_graph": f.next_graph,
            "interaction": int(f.interaction),
            "timestamp": float(frame / FPS),
            "frame_index": frame,
            "episode_index": episode,
            "index": index,
            "task_index": self.tasks[f.skill],
        }
        return row

    def _object_poses(self, key: tuple[str, int], reader: FrameReader) -> list[float]:
        """The objects' logged poses in frame `key` (an episode's start, or after an interaction), flattened."""
        poses = self.poses.get(key) or reader.poses_at(key)  # an unexecuted interaction's frame: from the store
        if not self.objects:
            self.objects = sorted(poses)
        missing = [name for name in self.objects if name not in poses]
        if missing:
            raise DownstreamError(f"{self.run.run_dir}: frame {key} has no logged pose of {', '.join(missing)}")
        return [float(v) for name in self.objects for v in (*poses[name].position, *poses[name].orientation)]

    # --- stats -----------------------------------------------------------------------------------------

    def _episode_stats(
        self, rows: list[dict[str, Any]], images: dict[str, list[np.ndarray]]
    ) -> dict[str, dict[str, np.ndarray]]:
        stats = {}
        for view in VIEWS:
            pixels = np.stack(images[view]).astype(np.float64) / 255.0  # (N, H, W, 3)
            stats[image_key(view)] = image_stats(pixels)
        for key in ("action", "observation.state", "observation.environment_state"):
            stats[key] = vector_stats(np.array([row[key] for row in rows], dtype=np.float64))
        for key in ("next.success", "next.done", "interaction", *DEFAULT_FEATURES):
            stats[key] = vector_stats(np.array([[row[key]] for row in rows], dtype=np.float64))
        return stats

    def _episode_record(
        self, episode: int, frames: list[_Frame], start: int, end: int, stats: dict[str, dict[str, Any]]
    ) -> dict[str, Any]:
        record: dict[str, Any] = {
            "episode_index": episode,
            "tasks": list(dict.fromkeys(f.skill for f in frames)),
            "length": end - start,
            "data/chunk_index": 0,
            "data/file_index": 0,
            "dataset_from_index": start,
            "dataset_to_index": end,
        }
        if self.video:
            for view in VIEWS:
                key = image_key(view)
                record |= {
                    f"videos/{key}/chunk_index": 0,
                    f"videos/{key}/file_index": 0,
                    f"videos/{key}/from_timestamp": start / FPS,
                    f"videos/{key}/to_timestamp": end / FPS,
                }
        record |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        for feature, values in stats.items():
            for name, value in values.items():
                record[f"stats/{feature}/{name}"] = value.tolist()
        return record

    # --- files -----------------------------------------------------------------------------------------

    def _write_data(self, rows: list[dict[str, Any]], features: dict[str, Any], pa: Any, pq: Any) -> list[Path]:
        """The frames in files of about `DATA_FILES_SIZE_IN_MB` at most (whole episodes), as LeRobot rolls them."""
        schema = _arrow_schema(features, pa)
        groups: list[list[dict[str, Any]]] = [[]]
        size = 0
        for row in rows:
            if row["frame_index"] == 0 and groups[-1] and size >= DATA_FILES_SIZE_IN_MB * 2**20:
                groups.append([])
                size = 0
            groups[-1].append(row)
            size += sum(len(row[image_key(v)]["bytes"]) for v in VIEWS) if not self.video else 0
        paths = []
        self._file_of_episode: dict[int, tuple[int, int]] = {}
        for number, group in enumerate(groups):
            chunk, file = divmod(number, CHUNKS_SIZE)
            path = self.out / DATA_PATH.format(chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            columns = {name: [row[name] for row in group] for name in schema.names}
            pq.write_table(pa.Table.from_pydict(columns, schema=schema), path, compression="snappy")
            for row in group:
                self._file_of_episode[row["episode_index"]] = (chunk, file)
            paths.append(path)
        return paths

    def _write_episodes(self, records: list[dict[str, Any]], pa: Any, pq: Any) -> Path:
        for record in records:
            chunk, file = self._file_of_episode[record["episode_index"]]
            record["data/chunk_index"], record["data/file_index"] = chunk, file
        path = self.out / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        columns = {name: [record[name] for record in records] for name in records[0]}
        pq.write_table(pa.Table.from_pydict(columns), path, compression="snappy")
        return path

    def _write_tasks(self, pa: Any, pq: Any) -> Path:
        """tasks.parquet as pandas writes a DataFrame indexed by the task strings (LeRobot reads it with pandas)."""
        path = self.out / "meta/tasks.parquet"
        table = pa.table(
            {"task_index": pa.array(list(self.tasks.values()), pa.int64()), "__index_level_0__": list(self.tasks)}
        )
        table = table.replace_schema_metadata({b"pandas": json.dumps(_pandas_metadata(pa)).encode()})
        pq.write_table(table, path)
        return path

    def _info(self, features: dict[str, Any], episodes: int, frames: int) -> dict[str, Any]:
        return {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": ROBOT_TYPE,
            "total_episodes": episodes,
            "total_frames": frames,
            "total_tasks": len(self.tasks),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
            "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
            "fps": FPS,
            "splits": {"train": f"0:{episodes}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.video else None,
            "features": features,
        }


# --- stats (LeRobot's `compute_stats`, exact quantiles instead of its histogram estimate) ---------------


def vector_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """min, max, mean, std, count and quantiles of (N, D) values, per dimension."""
    stats = {
        "min": values.min(axis=0),
        "max": values.max(axis=0),
        "mean": values.mean(axis=0),
        "std": values.std(axis=0),
        "count": np.array([len(values)]),
    }
    for q in QUANTILES:
        stats[_quantile_key(q)] = np.quantile(values, q, axis=0)
    return stats


def image_stats(pixels: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats of (N, H, W, 3) pixels in [0, 1], each of shape (3, 1, 1) as LeRobot keeps them."""
    flat = pixels.reshape(-1, pixels.shape[-1])
    stats = vector_stats(flat)
    return {k: (v if k == "count" else v.reshape(-1, 1, 1)) for k, v in stats.items()} | {
        "count": np.array([len(pixels)])
    }


def aggregate_stats(stats: Sequence[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Episode stats combined as LeRobot's `aggregate_stats` does: weighted means, pooled variance, min of
    mins, max of maxes, count-weighted quantiles."""
    combined = {}
    for key in stats[0]:
        parts = [s[key] for s in stats]
        counts = np.array([p["count"][0] for p in parts], dtype=np.float64)
        shape = (-1,) + (1,) * parts[0]["mean"].ndim
        weights = counts.reshape(shape)
        means = np.stack([p["mean"] for p in parts])
        mean = (means * weights).sum(axis=0) / counts.sum()
        variance = ((np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2) * weights).sum(0) / counts.sum()
        combined[key] = {
            "min": np.min(np.stack([p["min"] for p in parts]), axis=0),
            "max": np.max(np.stack([p["max"] for p in parts]), axis=0),
            "mean": mean,
            "std": np.sqrt(variance),
            "count": np.array([int(counts.sum())]),
        }
        for q in QUANTILES:
            name = _quantile_key(q)
            combined[key][name] = (np.stack([p[name] for p in parts]) * weights).sum(axis=0) / counts.sum()
    return combined


def _quantile_key(q: float) -> str:
    return f"q{int(round(q * 100)):02d}"


# --- helpers ---------------------------------------------------------------------------------------------


def _by_episode(transitions: Sequence[Transition]) -> dict[int, list[Transition]]:
    episodes: dict[int, list[Transition]] = {}
    for t in transitions:
        episodes.setdefault(t.episode, []).append(t)
    return episodes


def _png_bytes(run_dir: Path, key: tuple[str, int], view: str, frame: np.ndarray) -> bytes:
    """The run's saved PNG of a frame when there is one (no re-encoding), else the rendered frame as PNG."""
    kind, number = key
    stem = f"episode{number:03d}_start" if kind == "start" else f"step{number:05d}"
    path = run_dir / FRAMES_DIR / f"{stem}_{view}.png"
    if path.is_file():
        return path.read_bytes()
    buffer = io.BytesIO()
    Image.fromarray(frame).save(buffer, format="PNG")
    return buffer.getvalue()


def _arrow_schema(features: dict[str, Any], pa: Any) -> Any:
    """The data files' schema, as `datasets` stores LeRobot's features (`get_hf_features_from_features`)."""
    fields: list[Any] = []
    hf: dict[str, dict[str, Any]] = {}  # the Hugging Face features block
    for name, feature in features.items():
        dtype, shape = feature["dtype"], feature["shape"]
        if dtype == "video":
            continue
        if dtype == "image":
            fields.append(pa.field(name, pa.struct([("bytes", pa.binary()), ("path", pa.string())])))
            hf[name] = {"_type": "Image"}
        elif shape == [1]:
            fields.append(pa.field(name, _arrow_type(dtype, pa)))
            hf[name] = {"dtype": dtype, "_type": "Value"}
        else:
            fields.append(pa.field(name, pa.list_(_arrow_type(dtype, pa), shape[0])))
            hf[name] = {"feature": {"dtype": dtype, "_type": "Value"}, "length": shape[0], "_type": "Sequence"}
    metadata = {b"huggingface": json.dumps({"info": {"features": hf}}).encode()}
    return pa.schema(fields, metadata=metadata)


def _arrow_type(dtype: str, pa: Any) -> Any:
    return {"float32": pa.float32(), "int64": pa.int64(), "bool": pa.bool_(), "string": pa.string()}[dtype]


def _pandas_metadata(pa: Any) -> dict[str, Any]:
    return {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [
            {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
             "metadata": {"encoding": "UTF-8"}}
        ],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }  # fmt: skip


def _encode_video(frames: list[np.ndarray], path: Path, fps: int) -> dict[str, Any]:
    """Encode `frames` as LeRobot does (libsvtav1, yuv420p, g=2, crf=30); the feature's `info` block."""
    import av

    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 logs its banner to stderr unless told otherwise
    path.parent.mkdir(parents=True, exist_ok=True)
    height, width = frames[0].shape[:2]
    codec = "libsvtav1" if "libsvtav1" in av.codecs_available else "libx264"
    options = {"g": "2", "crf": "30"}
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, fps, options=options)
        assert isinstance(stream, av.VideoStream)  # a video codec gives a video stream
        stream.pix_fmt = "yuv420p"
        stream.width, stream.height = width, height
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return {
        "video.height": height,
        "video.width": width,
        "video.codec": "av1" if codec == "libsvtav1" else "h264",
        "video.pix_fmt": "yuv420p",
        "video.is_depth_map": False,
        "video.fps": fps,
        "video.channels": 3,
        "has_audio": False,
    }


def _jsonable(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {key: {name: value.tolist() for name, value in values.items()} for key, values in stats.items()}


def _write_json(path: Path, record: dict[str, Any]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=4) + "\n")
    return path
