"""Depth for demos that have none, rendered from their recorded states: the RGB-D sensor's stand-in.

    mindvla demos add-depth /data/libero/libero_goal --out demos/libero_goal_rgbd

The seed's robot carries RGB-D cameras; the official LIBERO datasets (and any demo file recorded without
``--with-depth-seg``) hold RGB, proprio and the simulator's flat ``states`` only, so supervision from the
demonstration alone (``--candidates rgbd``) cannot run on them. ``add_depth`` rebuilds each file's scene
(``env_args`` suite/task, or the official files' BDDL file name), puts it in every recorded state and renders
what ``mindvla demos --with-depth-seg`` records live: ``obs/agentview_depth`` (metric z, m),
``obs/agentview_robot_mask`` (the robot's own body at its joint state), ``obs/agentview_seg`` (instance ids, for
the audit's oracle only; names in ``env_args.instance_names``) and the camera matrices (``env_args`` camera_K /
camera_T_world); with ``wrist`` also the wrist camera's depth, robot mask and per-frame pose from the arm's
kinematics (``obs/eye_in_hand_depth``, ``eye_in_hand_robot_mask``, ``eye_in_hand_T_world`` [T, 4, 4];
``env_args.eye_in_hand_K``), which ``rgbd-fusion`` reconstruction adds to the agentview's points.

The bodies a reset moves without a joint (LIBERO's fixtures) are put where the demo had them first
(``mindvla.sims.replay.recorded_layout``: ``scene_layout``, or the official files' ``model_file``); a file with
neither renders them where the rebuilt scene's reset put them, up to ~2 cm off, and says so
(``rgb_check.layout`` counts the demos per source, "not recorded" among them). Everything else is copied
unchanged, images stored upright (``image_orientation``).

Each output file records ``depth_source`` = "rendered from states" and ``rgb_check``: the mean absolute
difference (0-255) between the file's own agentview frames and the same states re-rendered here, on up to
``CHECK_FRAMES`` frames per demo, with its mirrored counterpart. A file whose states do not reproduce its
images (another scene, states of another layout) is refused, not converted: its re-render must be closer to
the recorded frame than to the frame upside down, and within ``MAX_RGB_DIFF``. Decimated meshes
(``--meshes lod-N``, the default below 128²) move a few pixels' colour, not the depth's geometry.

Output files are written under a temporary name and renamed; a rerun skips finished files.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mindvla.formats.hdf5 import DemoFile, DemoFileError, DemoWriter, list_demo_files
from mindvla.sims.replay import layout_source, load_state, recorded_layout

DEPTH_KEYS = ("agentview_depth", "agentview_seg", "agentview_robot_mask")
WRIST_KEYS = ("eye_in_hand_depth", "eye_in_hand_robot_mask", "eye_in_hand_T_world")  # the last one per frame
CHECK_FRAMES = 4  # frames per demo whose RGB is re-rendered to check that the states reproduce the images
MAX_RGB_DIFF = 40.0  # mean |difference| (0-255) above which a file's states are taken not to be its images'


def scene_of(f: DemoFile) -> tuple[str, str]:
    """(suite, task) a demo file was recorded in: ``env_args`` suite/task (mindvla), else the BDDL file name."""
    args = f.env_args
    suite, task = args.get("suite"), args.get("task")
    if suite and task:
        return str(suite), str(task)
    from mindvla.supervision.reconstruct import ReconstructError, _official_libero_task

    try:
        return _official_libero_task(f.path, args, f.bddl)
    except ReconstructError:
        raise DemoFileError(f"{f.path}: data.env_args names no suite/task and no known LIBERO BDDL file; "
                            "cannot rebuild its scene to render depth") from None


def _check_indices(T: int) -> list[int]:
    return sorted(set(np.linspace(0, T - 1, min(CHECK_FRAMES, T)).round().astype(int).tolist()))


def render_demo(env: Any, states: np.ndarray, rgb: np.ndarray | None, layout: dict | None = None,
                wrist: bool = False) -> tuple[dict[str, np.ndarray], list[float], list[float]]:
    """Depth, masks of every state (the world bodies where ``layout`` puts them, ``mindvla.sims.replay``; with
    ``wrist`` also the wrist camera's, ``WRIST_KEYS``); the RGB difference (and mirrored difference) on the check
    frames."""
    out: dict[str, list[np.ndarray]] = {k: [] for k in DEPTH_KEYS + (WRIST_KEYS if wrist else ())}
    check = set(_check_indices(len(states))) if rgb is not None else set()
    diff, mirrored = [], []
    cams = env.cameras
    try:
        for k, s in enumerate(states):
            load_state(env, s, layout if k == 0 else None)
            env.cameras = k in check
            obs = env.observe()
            if wrist:
                obs.update(env.wrist_rgbd())
            for key in out:
                out[key].append(obs[key])
            if k in check:
                live, rec = obs["agentview_rgb"].astype(np.float32), rgb[k].astype(np.float32)
                diff.append(float(np.abs(live - rec).mean()))
                mirrored.append(float(np.abs(live[::-1] - rec).mean()))
    finally:
        env.cameras = cams
    return {k: np.stack(v) for k, v in out.items()}, diff, mirrored


def add_depth_file(path: Path, out: Path, meshes: str | None = None, progress: bool = True,
                   wrist: bool = False) -> dict[str, Any]:
    """Write ``out``: ``path`` with depth, masks and camera matrices rendered from its states (module docstring)."""
    from mindvla.sims import make_env

    t0 = time.time()
    with DemoFile(path) as f:
        suite, task = scene_of(f)
        names = f.demo_names()
        if not names:
            raise DemoFileError(f"{path}: no demos")
        first = f.frames(names[0], "agentview_rgb", slice(0, 1))
        size = int(first.shape[1])
        if first.shape[1] != first.shape[2]:
            raise DemoFileError(f"{path}: agentview_rgb is {first.shape[1]}x{first.shape[2]}; only square images")
        env = make_env(suite, task, image_size=size, cameras=False, depth_seg=True, meshes=meshes)
        attrs = {k: v for k, v in f.attrs.items() if k not in ("env_args", "problem_info", "bddl_file_content",
                                                                 "image_orientation", "total")}
        info = f.problem_info
        writer = None
        try:
            diffs, mirrored = [], []
            sources: dict[str, int] = {}
            bar = tqdm(total=sum(f.length(n) for n in names), desc=f"depth {path.stem[:40]}", unit="frame",
                       disable=not progress, leave=False)
            for name in names:
                demo = f.read(name)
                if demo.states is None or demo.states.ndim != 2 or demo.states.shape[1] == 0:
                    raise DemoFileError(f"{path}: data/{name} has no recorded 'states' to render depth from")
                if len(demo.states) != len(demo):
                    raise DemoFileError(f"{path}: data/{name} has {len(demo.states)} states for {len(demo)} actions")
                try:
                    layout = recorded_layout(demo.attrs, env)
                    src = layout_source(demo.attrs)
                    sources[src] = sources.get(src, 0) + 1
                    arrays, d, m = render_demo(env, demo.states, demo.obs.get("agentview_rgb"), layout, wrist)
                except Exception as e:  # noqa: BLE001 - a state of another layout fails inside the simulator
                    raise DemoFileError(f"{path}: data/{name}: its states do not load into the rebuilt {task} "
                                        f"scene ({type(e).__name__}: {e})") from None
                diffs += d
                mirrored += m
                demo.obs.update(arrays)
                if writer is None:
                    env_args = dict(f.env_args, suite=suite, task=task, with_depth_seg=True,
                                    depth_source="rendered from states", render=env.render_settings(),
                                    instance_names={str(k): v for k, v in env.instance_names.items()})
                    obs = env.observe()
                    env_args["camera_K"] = np.asarray(obs["camera_K"]).tolist()
                    env_args["camera_T_world"] = np.asarray(obs["camera_T_world"]).tolist()
                    if wrist:
                        env_args["eye_in_hand_K"] = np.asarray(env.wrist_rgbd()["eye_in_hand_K"]).tolist()
                    writer = DemoWriter(out, language=f.language, env_args=env_args, bddl=f.bddl,
                                        problem_name=str(info.get("problem_name", "")), attrs=attrs)
                writer.add(demo)
                bar.update(len(demo))
            bar.close()
            check = {"frames": len(diffs), "mean_abs_diff": float(np.mean(diffs)) if diffs else None,
                     "mirrored_mean_abs_diff": float(np.mean(mirrored)) if mirrored else None, "layout": sources}
            if diffs and not (check["mean_abs_diff"] < check["mirrored_mean_abs_diff"]
                              and check["mean_abs_diff"] <= MAX_RGB_DIFF):
                raise DemoFileError(
                    f"{path}: its states do not reproduce its images in the rebuilt {suite}/{task} scene (mean "
                    f"|difference| {check['mean_abs_diff']:.1f} of 255, mirrored "
                    f"{check['mirrored_mean_abs_diff']:.1f})")
            writer.data.attrs["mindvla_rgb_check"] = json.dumps(check)
            writer.close()
            writer = None
        finally:
            if writer is not None:
                writer.abort()
            env.close()
    return {"file": str(out), "suite": suite, "task": task, "demos": len(names), "rgb_check": check,
            "seconds": round(time.time() - t0, 1)}


def _one(args: tuple[str, str, str | None, bool]) -> dict[str, Any]:
    return add_depth_file(Path(args[0]), Path(args[1]), args[2], progress=False, wrist=args[3])


def add_depth(demo_dir: str | Path, out_dir: str | Path, meshes: str | None = None, workers: int = 1,
              progress: bool = True, wrist: bool = False) -> list[dict[str, Any]]:
    """Every demo file of ``demo_dir`` with depth rendered from its states into ``out_dir`` (same file names);
    files already in ``out_dir`` are skipped. Returns one row per file (``add_depth_file``)."""
    files = list_demo_files(demo_dir)
    demo_dir, out_dir = Path(demo_dir), Path(out_dir)
    if out_dir.resolve() == Path(demo_dir).resolve():
        raise DemoFileError(f"{out_dir}: the output directory is the input; give another --out")
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, todo = [], []
    for p in files:
        dst = out_dir / p.relative_to(demo_dir)
        dst.parent.mkdir(parents=True, exist_ok=True)
        if dst.exists():
            with DemoFile(dst) as f:
                rows.append({"file": str(dst), "skipped": True, "rgb_check": json.loads(
                    f.attrs.get("mindvla_rgb_check", "null") or "null")})
        else:
            todo.append((str(p), str(dst), meshes, wrist))
    if workers > 1 and len(todo) > 1:
        from mindvla.runs import spawn_pool

        with spawn_pool(min(workers, len(todo))) as pool:
            rows += list(tqdm(pool.map(_one, todo), total=len(todo), desc="depth", unit="file", disable=not progress))
    else:
        rows += [add_depth_file(Path(a), Path(b), m, progress=progress, wrist=w) for a, b, m, w in todo]
    return rows
