"""LeRobot v3 datasets in and out (``mindvla demos import-lerobot`` / ``export-lerobot``).

    from mindvla.data.lerobot import export_lerobot, import_lerobot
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

from mindvla.data.hdf5 import Demo, DemoFile, DemoWriter, list_demo_files
from mindvla.errors import UserError

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
KEYS = {"agentview_rgb": "observation.images.image", "eye_in_hand_rgb": "observation.images.wrist_image"}
STATE_KEY, ACTION_KEY = "observation.state", "action"
ORIENTATIONS = ("libero", "upright")
FPS = {"libero": 20, "metaworld": 80}  # control rates: LIBERO 20 Hz; metaworld frame_skip 5 x 2.5 ms


class LeRobotError(UserError):
    """A dataset folder that is not a readable LeRobot v3 dataset; one line naming the file."""


def _to_store(images: np.ndarray, orientation: str) -> np.ndarray:
    """Upright [T, H, W, 3] -> the stored orientation (a left-right mirror for "libero")."""
    return np.ascontiguousarray(images[:, :, ::-1]) if orientation == "libero" else images


_from_store = _to_store  # the mirror is its own inverse


def _check_orientation(images: str) -> None:
    if images not in ORIENTATIONS:
        raise LeRobotError(f"--images must be one of {', '.join(ORIENTATIONS)}, got {images!r}")


# ---------------------------------------------------------------- video (PyAV)


def write_video(path: Path, frames: np.ndarray, fps: int, codec: str = "libx264", crf: int = 10) -> None:
    """[N, H, W, 3] uint8 frames -> one MP4 (yuv444p keeps colour edges of small images; temporary name first)."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.mp4")
    with av.open(str(tmp), "w") as out:
        stream = out.add_stream(codec, rate=fps)
        stream.width, stream.height = int(frames.shape[2]), int(frames.shape[1])
        stream.pix_fmt = "yuv444p" if codec == "libx264" else "yuv420p"
        stream.options = {"crf": str(crf), "g": "2"} if codec == "libx264" else {"g": "2"}
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    tmp.replace(path)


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


def _image_stats(frames: np.ndarray) -> dict[str, Any]:
    x = frames.reshape(-1, 3).astype(np.float64) / 255.0  # lerobot: per channel, [3, 1, 1], in [0, 1]
    return {k: [[[v]] for v in vals] for k, vals in (("mean", x.mean(0)), ("std", x.std(0)), ("min", x.min(0)),
                                                       ("max", x.max(0)))} | {"count": [int(frames.shape[0])]}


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
    images = images or ("libero" if suite.startswith("libero") else "upright")
    _check_orientation(images)
    fps = fps or next((v for k, v in FPS.items() if suite.startswith(k)), 20)
    frames: dict[str, list[np.ndarray]] = defaultdict(list)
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
                for key, lkey in KEYS.items():
                    imgs = _to_store(d.obs[key], images)
                    if shape.setdefault(lkey, imgs.shape[1:]) != imgs.shape[1:]:
                        raise LeRobotError(f"{path}: data/{name}/obs/{key} is {list(imgs.shape[1:])}, earlier demos "
                                           f"{list(shape[lkey])}; a LeRobot video has one size")
                    frames[lkey].append(imgs)
                state = d.state_vector()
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
    if len(ep_rows) > CHUNKS_SIZE:
        raise LeRobotError(f"{demo_dir}: {len(ep_rows)} episodes; this writer puts at most {CHUNKS_SIZE} in one chunk")
    state_all, action_all = np.concatenate(states), np.concatenate(actions)
    data = {STATE_KEY: _vectors(state_all), ACTION_KEY: _vectors(action_all),
            "timestamp": np.asarray(cols["timestamp"], np.float32), **{k: np.asarray(cols[k], np.int64)
                                                                       for k in ("frame_index", "episode_index",
                                                                                 "index", "task_index")}}
    _write_parquet(out / DATA_PATH.format(chunk_index=0, file_index=0), data)
    stats = {STATE_KEY: _stats(state_all), ACTION_KEY: _stats(action_all)}
    for lkey, chunks in frames.items():
        video = np.concatenate(chunks)
        write_video(out / VIDEO_PATH.format(video_key=lkey, chunk_index=0, file_index=0), video, fps, codec)
        stats[lkey] = _image_stats(video)
    ep_cols = {k: [r[k] for r in ep_rows] for k in ep_rows[0]}
    _write_parquet(out / EPISODES_PATH, ep_cols)
    _write_parquet(out / "meta" / "tasks.parquet", {"task_index": np.arange(len(tasks), dtype=np.int64),
                                                    "task": list(tasks)}, pandas_index="task")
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
            "total_episodes": len(ep_rows), "total_frames": cursor, "total_tasks": len(tasks),
            "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": 100, "video_files_size_in_mb": 500,
            "fps": fps, "splits": {"train": f"0:{len(ep_rows)}"}, "data_path": DATA_PATH, "video_path": VIDEO_PATH,
            "features": features, "mindvla": {"images": images, "source": str(demo_dir), "suite": suite}}
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    return out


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


def import_lerobot(root: str | Path, out: str | Path, images: str | None = None, gripper_dims: int | None = None,
                   suite: str = "") -> list[Path]:
    """A LeRobot v3 dataset as one mindvla HDF5 per task string in ``out`` (``<slug>.hdf5``); returns them.

    ``observation.state`` is split into ``ee_states`` and its last ``gripper_dims`` columns as
    ``gripper_states`` (default 2 for an 8-D state, LIBERO's layout, else 1)."""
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
    data: dict[tuple[int, int], dict[str, list[Any]]] = {}
    videos: dict[tuple[str, int, int], np.ndarray] = {}
    by_task: dict[str, list[Demo]] = defaultdict(list)
    for i, ep in enumerate(episodes["episode_index"]):
        dkey = (int(episodes["data/chunk_index"][i]), int(episodes["data/file_index"][i]))
        if dkey not in data:
            data[dkey] = _read_table(root / info["data_path"].format(chunk_index=dkey[0], file_index=dkey[1]))
        table = data[dkey]
        rows = [j for j, e in enumerate(table["episode_index"]) if e == ep]
        rows.sort(key=lambda j: table["frame_index"][j])
        T = len(rows)
        if T != int(episodes["length"][i]):
            raise LeRobotError(f"{root}: episode {ep} has {T} data rows, meta/episodes says {episodes['length'][i]}")
        state = np.asarray([table[STATE_KEY][j] for j in rows], np.float32)
        action = np.asarray([table[ACTION_KEY][j] for j in rows], np.float32)
        g = gripper_dims if gripper_dims is not None else (2 if state.shape[1] == 8 else 1)
        split = state.shape[1] - g
        obs: dict[str, np.ndarray] = {"ee_states": state[:, :split], "gripper_states": state[:, split:]}
        for key, lkey in KEYS.items():
            vkey = (lkey, int(episodes[f"videos/{lkey}/chunk_index"][i]), int(episodes[f"videos/{lkey}/file_index"][i]))
            if vkey not in videos:
                videos[vkey] = read_video(root / info["video_path"].format(video_key=lkey, chunk_index=vkey[1],
                                                                           file_index=vkey[2]))
            first = int(round(float(episodes[f"videos/{lkey}/from_timestamp"][i]) * fps))
            clip = videos[vkey][first:first + T]
            if len(clip) != T:
                raise LeRobotError(f"{root}: episode {ep}: {lkey} video has {len(clip)} frames from frame {first}, "
                                   f"its data {T}")
            obs[key] = _from_store(clip, images)
        tasks = episodes["tasks"][i]
        task = tasks[0] if isinstance(tasks, list) else str(tasks)
        by_task[task].append(Demo(name="", actions=action, obs=obs, states=np.zeros((T, 0)),
                                  attrs={"init_stream": "lerobot", "lerobot_episode_index": int(ep)}))
    written = []
    slugs: dict[str, str] = {}
    for task, demos in by_task.items():
        slug = _slug(task)
        if slug in slugs.values():
            slug = f"{slug}_{len(slugs)}"
        slugs[task] = slug
        size = int(demos[0].obs["agentview_rgb"].shape[1])
        env_args = {"suite": suite or "lerobot", "task": slug, "image_size": size, "source": "lerobot",
                    "lerobot_dataset": str(root), "fps": fps}
        with DemoWriter(out / f"{slug}.hdf5", language=task, env_args=env_args, problem_name=slug) as w:
            for d in demos:
                w.add(d)
        written.append(out / f"{slug}.hdf5")
    return written
