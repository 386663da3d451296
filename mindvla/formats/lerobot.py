"""LeRobot v3 datasets in and out (``mindvla demos import-lerobot`` / ``export-lerobot``).

    from mindvla.formats.lerobot import export_lerobot, import_lerobot
    export_lerobot("demos/libero_goal", "lerobot/libero_goal_mindvla")      # one dataset, every task file
    import_lerobot("/data/lerobot/libero", "demos/lerobot_libero")          # one HDF5 per task string

Written with pyarrow and PyAV by hand: the ``lerobot`` package and its standalone dataset package both import
torchvision, which cannot join torch 2.13 here. Layout (LeRobot ``v3.0``)::

    meta/info.json                       codebase_version, fps, features (dtype, shape, names), splits,
                                         chunks_size, data_path / video_path templates, totals
    meta/tasks.parquet                   task strings (the pandas index "task") -> task_index
    meta/episodes/chunk-000/file-000.parquet   one row per episode: episode_index, tasks, length,
                                         data/chunk_index, data/file_index, dataset_from_index, dataset_to_index,
                                         videos/<key>/{chunk_index, file_index, from_timestamp, to_timestamp}
    meta/stats.json                      mean / std / min / max / count per feature
    data/chunk-000/file-000.parquet      one row per frame: observation.state, action, timestamp,
                                         frame_index, episode_index, index, task_index
    videos/<key>/chunk-000/file-000.mp4  every episode's frames of one camera, back to back

Keys (``KEYS``, LIBERO's LeRobot ports): ``observation.images.image`` = agentview_rgb,
``observation.images.wrist_image`` = eye_in_hand_rgb, ``observation.state`` = concat(ee_states,
gripper_states) (LIBERO: 6 + 2 = 8), ``action``.

Image orientation (``images``): ``"libero"`` (default for LIBERO suites and for importing) is how the LIBERO
LeRobot ports store frames, robosuite's raw offscreen frame rotated 180° (``raw[::-1, ::-1]``, as openpi's
LIBERO client sends live images), which is the upright image mirrored left-right; ``"upright"`` stores
images as mindvla does (default for other suites). ``info.json`` records the choice under ``"mindvla"``, and
import reads it back, so a round trip is exact up to the video codec.

What an imported dataset lacks: simulator states, depth, segmentation and camera calibration. Training reads
it as it is; supervision building and the held-out check say in one line what is missing.
"""

from __future__ import annotations

import json
import re
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from mindvla.errors import UserError
from mindvla.formats.hdf5 import Demo, DemoFile, DemoWriter, list_demo_files
from mindvla.sims.suites import SUITES

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
KEYS = {"agentview_rgb": "observation.images.image", "eye_in_hand_rgb": "observation.images.wrist_image"}
STATE_KEY, ACTION_KEY = "observation.state", "action"
ORIENTATIONS = ("libero", "upright")
class LeRobotError(UserError):
    """A dataset folder that is not a readable LeRobot v3 dataset; one line naming the file."""


def mirror(images: np.ndarray) -> np.ndarray:
    """upright <-> "libero" orientation: a left-right mirror (its own inverse) of [..., H, W, 3] images."""
    return np.ascontiguousarray(images[..., ::-1, :])


def _to_store(images: np.ndarray, orientation: str) -> np.ndarray:
    """Upright [T, H, W, 3] -> the stored orientation (a left-right mirror for "libero")."""
    return mirror(images) if orientation == "libero" else images


_from_store = _to_store  # the mirror is its own inverse


def _check_orientation(images: str) -> None:
    if images not in ORIENTATIONS:
        raise LeRobotError(f"--images must be one of {', '.join(ORIENTATIONS)}, got {images!r}")


# ---------------------------------------------------------------- video (PyAV)


class VideoWriter:
    """Frames appended episode by episode to one MP4 (temporary name until ``close``); keeps per-channel
    statistics in lerobot's form. yuv444p (libx264) keeps the colour edges of small images."""

    def __init__(self, path: Path, fps: int, codec: str = "libx264", crf: int = 10):
        import av

        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.tmp = path, path.with_name(f".{path.name}.tmp.mp4")
        self._out = av.open(str(self.tmp), "w")
        self._stream = self._out.add_stream(codec, rate=fps)
        self._stream.pix_fmt = "yuv444p" if codec == "libx264" else "yuv420p"
        self._stream.options = {"crf": str(crf), "g": "2"} if codec == "libx264" else {"g": "2"}
        self.n, self._sum, self._sq = 0, np.zeros(3), np.zeros(3)
        self._min, self._max = np.full(3, np.inf), np.full(3, -np.inf)

    def add(self, frames: np.ndarray) -> None:
        import av

        if self.n == 0:
            self._stream.height, self._stream.width = int(frames.shape[1]), int(frames.shape[2])
        for f in frames:
            for packet in self._stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                self._out.mux(packet)
        x = frames.reshape(-1, 3).astype(np.float64) / 255.0
        self._sum += x.sum(0)
        self._sq += (x * x).sum(0)
        self._min, self._max = np.minimum(self._min, x.min(0)), np.maximum(self._max, x.max(0))
        self.n += len(frames)

    def stats(self) -> dict[str, Any]:
        """lerobot's image statistics: per channel, shaped [3, 1, 1], in [0, 1]."""
        px = self.n * self._stream.height * self._stream.width
        mean = self._sum / px
        std = np.sqrt(np.maximum(self._sq / px - mean ** 2, 0.0))
        return {k: [[[float(v)]] for v in vals] for k, vals in (("mean", mean), ("std", std), ("min", self._min),
                                                                ("max", self._max))} | {"count": [self.n]}

    def close(self) -> None:
        for packet in self._stream.encode():
            self._out.mux(packet)
        self._out.close()
        self.tmp.replace(self.path)

    def abort(self) -> None:
        self._out.close()
        self.tmp.unlink(missing_ok=True)


def read_video(path: Path) -> np.ndarray:
    """Every frame of an MP4 as [N, H, W, 3] uint8."""
    import av

    if not path.exists():
        raise LeRobotError(f"{path}: video file missing")
    try:
        with av.open(str(path)) as c:
            return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])
    except (av.error.FFmpegError, ValueError) as e:
        raise LeRobotError(f"{path}: not a readable video ({e})") from None


# ---------------------------------------------------------------- parquet helpers


def _write_parquet(path: Path, columns: dict[str, Any], pandas_index: str | None = None) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    path.parent.mkdir(parents=True, exist_ok=True)
    table = pa.table(columns)
    if pandas_index is not None:  # what pandas writes for a DataFrame indexed by this column (lerobot reads it so)
        meta = {"index_columns": [pandas_index], "column_indexes": [], "pandas_version": "2.2.0",
                "columns": [{"name": n, "field_name": n, "pandas_type": "unicode" if n == pandas_index else "int64",
                             "numpy_type": "object" if n == pandas_index else "int64", "metadata": None}
                            for n in table.column_names]}
        table = table.replace_schema_metadata({b"pandas": json.dumps(meta).encode()})
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(table, tmp)
    tmp.replace(path)


def _vectors(x: np.ndarray) -> Any:
    import pyarrow as pa

    x = np.asarray(x, np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), int(x.shape[1]))


def _stats(x: np.ndarray) -> dict[str, Any]:
    x = np.asarray(x, np.float64)
    return {"mean": x.mean(0).tolist(), "std": x.std(0).tolist(), "min": x.min(0).tolist(),
            "max": x.max(0).tolist(), "count": [int(x.shape[0])]}


# ---------------------------------------------------------------- export


def _suite_of(env_args: dict[str, Any]) -> str:
    return str(env_args.get("suite", ""))


def export_lerobot(demo_dir: str | Path, out: str | Path, images: str | None = None, fps: int | None = None,
                   codec: str = "libx264", robot_type: str = "") -> Path:
    """Every demo of every ``*.hdf5`` in ``demo_dir`` as one LeRobot v3 dataset in ``out`` (see the module
    docstring); ``images``/``fps`` default from the demos' suite. ``out`` must not hold a dataset yet."""
    out = Path(out)
    if (out / "meta" / "info.json").exists():
        raise LeRobotError(f"{out}: already holds a LeRobot dataset (meta/info.json); choose another --out")
    files = list_demo_files(demo_dir)
    with DemoFile(files[0]) as f:
        suite = _suite_of(f.env_args)
    spec = SUITES.get(suite)  # None: demos of a suite this tool does not simulate (an imported dataset)
    images = images or (spec.lerobot_images if spec else "upright")
    _check_orientation(images)
    fps = fps or (spec.control_hz if spec else 20)
    videos = {lkey: VideoWriter(out / VIDEO_PATH.format(video_key=lkey, chunk_index=0, file_index=0), fps, codec)
              for lkey in KEYS.values()}
    try:
        state_all, action_all, shape, n_eps, n_tasks = _export_episodes(files, images, fps, videos, out)
    except BaseException:
        for v in videos.values():
            v.abort()
        raise
    stats = {STATE_KEY: _stats(state_all), ACTION_KEY: _stats(action_all)}
    for lkey, v in videos.items():
        v.close()
        stats[lkey] = v.stats()
    (out / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))
    video_info = {"video.codec": "h264" if codec == "libx264" else codec, "video.fps": fps,
                  "video.pix_fmt": "yuv444p" if codec == "libx264" else "yuv420p", "video.is_depth_map": False,
                  "video.channels": 3, "has_audio": False}
    features: dict[str, Any] = {
        lkey: {"dtype": "video", "shape": list(shape[lkey]), "names": ["height", "width", "channels"],
               "info": {**video_info, "video.height": shape[lkey][0], "video.width": shape[lkey][1]}}
        for lkey in KEYS.values()}
    features |= {STATE_KEY: {"dtype": "float32", "shape": [state_all.shape[1]], "names": None},
                 ACTION_KEY: {"dtype": "float32", "shape": [action_all.shape[1]], "names": None},
                 "timestamp": {"dtype": "float32", "shape": [1], "names": None},
                 **{k: {"dtype": "int64", "shape": [1], "names": None}
                    for k in ("frame_index", "episode_index", "index", "task_index")}}
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type or suite or "unknown",
            "total_episodes": n_eps, "total_frames": int(state_all.shape[0]), "total_tasks": n_tasks,
            "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": 100, "video_files_size_in_mb": 500,
            "fps": fps, "splits": {"train": f"0:{n_eps}"}, "data_path": DATA_PATH, "video_path": VIDEO_PATH,
            "features": features, "mindvla": {"images": images, "source": str(demo_dir), "suite": suite}}
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=2))  # last: its presence marks a whole dataset
    return out


def _export_episodes(files: list[Path], images: str, fps: int, videos: dict[str, VideoWriter],
                     out: Path) -> tuple[np.ndarray, np.ndarray, dict[str, tuple[int, ...]], int, int]:
    """Write every demo's frames to ``videos`` and the data, episodes and tasks parquet files; returns
    (all states, all actions, image shape per camera key, episodes, tasks)."""
    states, actions, ep_rows, tasks = [], [], [], {}
    cols: dict[str, list[Any]] = defaultdict(list)
    cursor = 0
    shape: dict[str, tuple[int, ...]] = {}
    for path in files:
        with DemoFile(path) as f:
            language = f.language
            task_index = tasks.setdefault(language, len(tasks))
            for name in f.demo_names():
                d = f.read(name, obs_keys=(*KEYS, "ee_states", "gripper_states"), extras=False)
                T = len(d)
                ep = len(ep_rows)
                if ep == CHUNKS_SIZE:
                    raise LeRobotError(f"{path}: more than {CHUNKS_SIZE} episodes; this writer puts them in one chunk")
                for key, lkey in KEYS.items():
                    imgs = _to_store(d.obs[key], images)
                    if shape.setdefault(lkey, imgs.shape[1:]) != imgs.shape[1:]:
                        raise LeRobotError(f"{path}: data/{name}/obs/{key} is {list(imgs.shape[1:])}, earlier demos "
                                           f"{list(shape[lkey])}; a LeRobot video has one size")
                    videos[lkey].add(imgs)
                state = d.state_vector()
                if states and (state.shape[1], d.actions.shape[1]) != (states[0].shape[1], actions[0].shape[1]):
                    raise LeRobotError(f"{path}: data/{name} has state / action dims {state.shape[1]} / "
                                       f"{d.actions.shape[1]}, earlier demos {states[0].shape[1]} / "
                                       f"{actions[0].shape[1]}")
                states.append(state)
                actions.append(np.asarray(d.actions, np.float32))
                cols["timestamp"] += (np.arange(T) / fps).astype(np.float32).tolist()
                cols["frame_index"] += list(range(T))
                cols["episode_index"] += [ep] * T
                cols["index"] += list(range(cursor, cursor + T))
                cols["task_index"] += [task_index] * T
                row: dict[str, Any] = {"episode_index": ep, "tasks": [language], "length": T,
                                       "data/chunk_index": 0, "data/file_index": 0,
                                       "dataset_from_index": cursor, "dataset_to_index": cursor + T,
                                       "mindvla/source": f"{path.name}:{name}"}
                for lkey in KEYS.values():
                    row |= {f"videos/{lkey}/chunk_index": 0, f"videos/{lkey}/file_index": 0,
                            f"videos/{lkey}/from_timestamp": cursor / fps,
                            f"videos/{lkey}/to_timestamp": (cursor + T) / fps}
                ep_rows.append(row)
                cursor += T
    state_all, action_all = np.concatenate(states), np.concatenate(actions)
    data = {STATE_KEY: _vectors(state_all), ACTION_KEY: _vectors(action_all),
            "timestamp": np.asarray(cols["timestamp"], np.float32), **{k: np.asarray(cols[k], np.int64)
                                                                       for k in ("frame_index", "episode_index",
                                                                                 "index", "task_index")}}
    _write_parquet(out / DATA_PATH.format(chunk_index=0, file_index=0), data)
    _write_parquet(out / EPISODES_PATH, {k: [r[k] for r in ep_rows] for k in ep_rows[0]})
    _write_parquet(out / "meta" / "tasks.parquet", {"task_index": np.arange(len(tasks), dtype=np.int64),
                                                    "task": list(tasks)}, pandas_index="task")
    return state_all, action_all, shape, len(ep_rows), len(tasks)


# ---------------------------------------------------------------- import


def _read_table(path: Path) -> dict[str, list[Any]]:
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path).to_pydict()
    except Exception as e:  # noqa: BLE001 - pyarrow raises several types for a bad file
        raise LeRobotError(f"{path}: not a readable parquet file ({e})") from None


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")[:120] or "task"


def read_info(root: Path) -> dict[str, Any]:
    path = root / "meta" / "info.json"
    if not path.exists():
        raise LeRobotError(f"{path}: missing (not a LeRobot dataset)")
    info = json.loads(path.read_text())
    if not str(info.get("codebase_version", "")).startswith("v3"):
        raise LeRobotError(f"{path}: codebase_version {info.get('codebase_version')!r}; this reader takes v3.x "
                           f"(convert v2.1 datasets with lerobot's converter first)")
    for key in (STATE_KEY, ACTION_KEY, *KEYS.values()):
        if key not in info.get("features", {}):
            want = ", ".join((STATE_KEY, ACTION_KEY, *KEYS.values()))
            raise LeRobotError(f"{path}: features lack {key!r} (expected {want})")
    return info


class _VideoCursor:
    """Sequential frames of one MP4 (a whole dataset's video does not fit in memory): ``read(first, n)``."""

    def __init__(self, path: Path):
        if not path.exists():
            raise LeRobotError(f"{path}: video file missing")
        self.path, self.pos, self._open = path, 0, None

    def _restart(self) -> None:
        import av

        self.close()
        try:
            self._open = av.open(str(self.path))
        except (av.error.FFmpegError, ValueError) as e:
            raise LeRobotError(f"{self.path}: not a readable video ({e})") from None
        self._frames, self.pos = self._open.decode(video=0), 0

    def read(self, first: int, n: int) -> np.ndarray:
        if self._open is None or first < self.pos:
            self._restart()
        out = []
        for frame in self._frames:
            self.pos += 1
            if self.pos - 1 >= first:
                out.append(frame.to_ndarray(format="rgb24"))
                if len(out) == n:
                    break
        if len(out) != n:
            raise LeRobotError(f"{self.path}: {n} frames wanted from frame {first}, the video has {self.pos}")
        return np.stack(out)

    def close(self) -> None:
        if self._open is not None:
            self._open.close()
            self._open = None


def import_lerobot(root: str | Path, out: str | Path, images: str | None = None, gripper_dims: int | None = None,
                   suite: str = "") -> list[Path]:
    """A LeRobot v3 dataset as one mindvla HDF5 per task string in ``out`` (``<slug>.hdf5``); returns them.

    Streams episode by episode (one data file and one decoder per camera open at a time), so a dataset of
    any size imports in bounded memory. ``observation.state`` is split into ``ee_states`` and its last
    ``gripper_dims`` columns as ``gripper_states`` (default 2 for an 8-D state, LIBERO's layout, else 1)."""
    root, out = Path(root), Path(out)
    info = read_info(root)
    images = images or info.get("mindvla", {}).get("images", "libero")
    _check_orientation(images)
    fps = float(info["fps"])
    episodes: dict[str, list[Any]] = defaultdict(list)
    ep_files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not ep_files:
        raise LeRobotError(f"{root / 'meta' / 'episodes'}: no chunk-*/file-*.parquet")
    for p in ep_files:
        for k, v in _read_table(p).items():
            episodes[k] += v
    size = int(info["features"][KEYS["agentview_rgb"]]["shape"][0])
    order = sorted(range(len(episodes["episode_index"])),
                   key=lambda i: (episodes["data/chunk_index"][i], episodes["data/file_index"][i],
                                  episodes["dataset_from_index"][i]))
    writers: dict[str, DemoWriter] = {}
    cursors: dict[str, tuple[tuple[int, int], _VideoCursor]] = {}
    data_key, table, rows_of = None, {}, {}
    try:
        for i in order:
            ep = int(episodes["episode_index"][i])
            dkey = (int(episodes["data/chunk_index"][i]), int(episodes["data/file_index"][i]))
            if dkey != data_key:
                data_key = dkey
                table = _read_table(root / info["data_path"].format(chunk_index=dkey[0], file_index=dkey[1]))
                rows_of = defaultdict(list)
                for j, e in enumerate(table["episode_index"]):
                    rows_of[int(e)].append(j)
            rows = sorted(rows_of.get(ep, []), key=lambda j: table["frame_index"][j])
            T = len(rows)
            if T != int(episodes["length"][i]):
                raise LeRobotError(f"{root}: episode {ep} has {T} data rows, meta/episodes says "
                                   f"{episodes['length'][i]}")
            state = np.asarray([table[STATE_KEY][j] for j in rows], np.float32)
            action = np.asarray([table[ACTION_KEY][j] for j in rows], np.float32)
            g = gripper_dims if gripper_dims is not None else (2 if state.shape[1] == 8 else 1)
            split = state.shape[1] - g
            obs: dict[str, np.ndarray] = {"ee_states": state[:, :split], "gripper_states": state[:, split:]}
            for key, lkey in KEYS.items():
                vkey = (int(episodes[f"videos/{lkey}/chunk_index"][i]), int(episodes[f"videos/{lkey}/file_index"][i]))
                if lkey not in cursors or cursors[lkey][0] != vkey:
                    if lkey in cursors:
                        cursors[lkey][1].close()
                    cursors[lkey] = (vkey, _VideoCursor(root / info["video_path"].format(
                        video_key=lkey, chunk_index=vkey[0], file_index=vkey[1])))
                first = int(round(float(episodes[f"videos/{lkey}/from_timestamp"][i]) * fps))
                obs[key] = _from_store(cursors[lkey][1].read(first, T), images)
            tasks = episodes["tasks"][i]
            task = tasks[0] if isinstance(tasks, list) else str(tasks)
            if task not in writers:
                slug = _slug(task)
                if any(w.path.stem == slug for w in writers.values()):
                    slug = f"{slug}_{len(writers)}"
                env_args = {"suite": suite or "lerobot", "task": slug, "image_size": size, "source": "lerobot",
                            "lerobot_dataset": str(root), "fps": fps}
                writers[task] = DemoWriter(out / f"{slug}.hdf5", language=task, env_args=env_args, problem_name=slug)
            writers[task].add(Demo(name="", actions=action, obs=obs, states=np.zeros((T, 0)),
                                   attrs={"init_stream": "lerobot", "lerobot_episode_index": ep}))
    except BaseException:
        for w in writers.values():
            w.abort()
        raise
    finally:
        for _, c in cursors.values():
            c.close()
    return [w.close() for w in writers.values()]
