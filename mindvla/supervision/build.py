"""``mindvla supervise build``: demo files → the instruction-aware supervision cache of one suite.

    from mindvla.supervision.build import build_supervision
    audit = build_supervision("demos/libero_10", "supervision/libero_10", teachers=None, workers=2)

Per task (one demo file), in this order:

1. parse the instruction once (``parse.parse``, or the Qwen3-VL parser when given);
2. per demo: candidates on ``KEY_FRAMES`` key frames (recorded segmentation, or SAM 3), ranked per target
   (``rank.rank``); the task's instance per target is the majority choice over its demos;
3. reconstruct each chosen instance (``sim-mesh`` or ``rgbd-fusion``) from the first demo that chose it,
   render its canonical views, hash the canonical geometry; the teachers encode a geometry only once per
   output directory (target id ``<instance>-<hash8>``: an object used by many tasks is encoded once);
4. per demo: temporal assignment m_t and the phase check (``assign.assign``; push stages from the chosen
   objects' point tracks, ``tracks.track_steps``), dynamic-region masks,
   scene-frame and target-crop teacher features on the key frames (float16, stored with ``geo_steps``;
   the store expands them to every step);
5. the task's record and arrays go to ``SupervisionWriter`` (atomic; a finished task is skipped on rerun),
   the audit (``audit.md``, ``audit.json``) is rewritten after each task; ``supervision.rrd`` (rerun) gets
   frames, segmentation, candidate scores, clouds / meshes and canonical views (a resumed run that builds
   more tasks writes ``supervision-2.rrd``, ... next to it; open them together in the viewer).

Where the demo carries its BDDL, the audit checks that the chosen instances are goal objects (the first
argument of each goal predicate, regions mapped to their object) and lists goal objects no target chose.
Workers (``workers > 1``) run steps 1-4 except the teachers; the main process encodes, writes and records.
"""

from __future__ import annotations

import json
import os
import re
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mindvla.errors import UserError
from mindvla.formats.hdf5 import DemoFile, DemoFileError, list_demo_files
from mindvla.runs import atomic_write_json, atomic_write_text, spawn_pool
from mindvla.sims import goal_objects as sim_goal_objects
from mindvla.supervision import assign as assign_mod
from mindvla.supervision import candidates as cand_mod
from mindvla.supervision import oracle as oracle_mod
from mindvla.supervision.canonical import canonical_views
from mindvla.supervision.dynamic import dynamic_masks
from mindvla.supervision.parse import parse, parse_roles
from mindvla.supervision.rank import rank
from mindvla.supervision.reconstruct import (
    METHODS,
    SceneModels,
    demo_layout,
    fusion_frames,
    match_scene_instance,
    rgbd_fusion,
    sim_mesh,
)
from mindvla.supervision.store import SupervisionWriter
from mindvla.supervision.tracks import track_steps
from mindvla.teachers.registry import teacher_labels

BUILD_VERSION = 1
DYN_SIZE = 32  # dynamic-mask resolution
CROP_SIZE = 112  # target-crop resolution for crop features
GEO_FRAMES = 16  # key frames with scene / crop teacher features per demo


CANDIDATE_SOURCES = ("recorded", "rgbd")


class BuildError(UserError):
    """Supervision building cannot continue; the message names the file and the problem."""


# ---------------------------------------------------------------------------- BDDL goal objects
def bddl_goal_objects(bddl: str) -> list[str]:
    """Objects that the goal predicates act on: each predicate's first argument, regions → their object."""
    names: list[str] = []
    for sec in ("objects", "fixtures"):
        m = re.search(r"\(:" + sec + r"(.*?)\)", bddl, re.S | re.I)
        if m:
            for line in m.group(1).splitlines():
                names += line.split(" - ")[0].split() if " - " in line else []
    g = re.search(r"\(:goal(.*)", bddl, re.S | re.I)
    if not g:
        return []
    out = []
    for pred in re.findall(r"\(\s*([A-Za-z]+)\s+([^\s()]+)", g.group(1)):
        if pred[0].lower() in ("and", "or", "not"):
            continue
        arg = pred[1]
        owner = max((n for n in names if arg == n or arg.startswith(n + "_")), key=len, default=arg)
        if owner not in out:
            out.append(owner)
    return out


# ---------------------------------------------------------------------------- task analysis (worker)
def _parse_task(language: str, parser: Any) -> tuple[list[str], list[int], list[str], list[str]]:
    """(target phrases, entity ids, verbs, destination phrases) of one instruction."""
    if parser is not None:
        roles = parser.roles(language)
        phrases = [str(p) for p in roles.targets]
        return phrases, list(range(len(phrases))), ["" for _ in phrases], list(roles.destinations)
    ts = parse(language)
    return [t.phrase for t in ts], [t.entity for t in ts], [t.verb for t in ts], parse_roles(language).destinations


def _candidates(view: cand_mod.DemoView, phrases: list[str], sam3: Any, clip: Any, source: str = "recorded"
                ) -> tuple[list[cand_mod.Candidate], np.ndarray | None]:
    if sam3 is not None:
        cands: list[cand_mod.Candidate] = []
        for j, p in enumerate(dict.fromkeys(phrases)):
            cands += cand_mod.sam3_candidates(view, sam3, p, start_id=1000 * (j + 1))
    elif source == "rgbd":
        cands = cand_mod.rgbd_candidates(view)
    else:
        cands = cand_mod.recorded_candidates(view)
    sem = None
    if clip is not None and cands:
        sem = np.asarray(clip.similarity(list(cand_mod.crops(view, cands)), phrases), np.float64).T  # [P, C]
    return cands, sem


def _goal_objects(f: DemoFile) -> list[str]:
    """The task's goal objects: its BDDL goal's, else the suite's declared object (``sims.goal_objects``)."""
    env = f.env_args
    return bddl_goal_objects(f.bddl) if f.bddl else sim_goal_objects(env.get("suite", ""), env.get("task", ""))


def _choose(view: cand_mod.DemoView, phrases: list[str], entities: list[int], sam3: Any, clip: Any,
            candidates: str) -> tuple[list[cand_mod.Candidate], list[Any], list[cand_mod.Candidate | None]]:
    """Candidates of one demo, their ranking per target phrase, and the chosen candidate per target."""
    if not phrases:  # no target to look for (metaworld's reach: a point in space): no candidates to find
        return [], [], []
    cands, sem = _candidates(view, phrases, sam3, clip, candidates)
    mot = cand_mod.candidate_motion(view, cands)
    ranked = rank(phrases, entities, [c.name for c in cands], [c.instance for c in cands],
                  np.array([c.seg_score for c in cands]), mot, sem, cand_mod.interaction_times(view, cands),
                  cand_mod.handled_in_order(view, cands), cand_mod.looks(view, cands))
    by_id = {c.instance: c for c in cands}
    chosen = [by_id.get(r.chosen) if r.chosen is not None else None for r in ranked]
    if sam3 is None and candidates == "rgbd":  # a chosen part becomes its whole rigid body (not another target)
        ids = {c.instance for c in chosen if c is not None}
        rest = [c for c in cands if c.instance not in ids]
        chosen = [cand_mod.with_rigid_parts(view, c, rest) if c is not None else None for c in chosen]
    return cands, ranked, chosen


def choice_audit(path: str, start: int = 0, stop: int | None = None, candidates: str = "rgbd",
                 key_frames: int = 32) -> dict[str, Any]:
    """The oracle's verdict on the target choice alone (no reconstruction, no features) for demos
    ``[start, stop)`` of one task file: per demo, each target's (median IoU, coverage) or None."""
    with DemoFile(path) as f:
        goal = _goal_objects(f)
        phrases, entities, _, _ = _parse_task(f.language, None)
        against = oracle_mod.target_objects(phrases, f.env_args, goal)
        demos: dict[str, list[tuple[float, float] | None]] = {}
        for name in f.demo_names()[start:stop]:
            view = cand_mod.load_demo_view(f, name, need_seg=False, key_frames=key_frames, privileged=False)
            _, _, chosen = _choose(view, phrases, entities, None, None, candidates)
            demos[name] = [oracle_mod.target_iou(f, name, view.frames, c.masks if c else None, g)
                           for c, g in zip(chosen, against, strict=True)]
    return {"task": f.path.stem, "phrases": phrases, "against": against, "demos": demos}


def choice_table(demo_dir: str | Path, start: int = 0, stop: int | None = None, candidates: str = "rgbd",
                 workers: int = 1) -> tuple[str, dict[str, Any]]:
    """``choice_audit`` of every task file under ``demo_dir`` -> (markdown table, per-task results)."""
    files = [str(p) for p in list_demo_files(demo_dir)]
    args = [(p, start, stop, candidates) for p in files]
    if workers > 1:
        with spawn_pool(workers) as pool:
            results = list(tqdm(pool.map(choice_audit, *zip(*args)), total=len(files), desc="choose", unit="task"))
    else:
        results = [choice_audit(*a) for a in tqdm(args, desc="choose", unit="task")]
    rows = ["| task | targets (oracle object) | demos | right (IoU >= 0.5) |", "|---|---|---|---|"]
    ok = n = 0
    for r in results:
        checks = [x for v in r["demos"].values() for x in v if x is not None]
        right = sum(x[0] >= oracle_mod.IOU_OK for x in checks)
        ok, n = ok + right, n + len(checks)
        named = ", ".join(f"{p} ({'/'.join(a) or '-'})" for p, a in zip(r["phrases"], r["against"], strict=True))
        rows.append(f"| {r['task']} | {named} | {len(r['demos'])} | {right}/{len(checks)} |")
    rows.append(f"| **all** | | | **{ok}/{n}** |")
    return "\n".join(rows) + "\n", {r["task"]: r for r in results}


def analyse_task(path: str, reconstruct: str = "rgbd-fusion", teachers: Any = None, key_frames: int = 32,
                 max_demos: int | None = None, scenes: SceneModels | None = None,
                 candidates: str = "rgbd") -> dict[str, Any]:
    """Everything of one task that needs no VGGT/VAE: parse, candidates, rank, meshes, views, m_t, dyn."""
    sam3 = getattr(teachers, "sam3", None)
    clip = getattr(teachers, "clip", None)
    parser = getattr(teachers, "parser", None)
    own_scenes = scenes is None
    scenes = scenes or SceneModels()
    try:
        with DemoFile(path) as f:
            t0 = time.perf_counter()
            res = _analyse(f, reconstruct, sam3, clip, parser, key_frames, max_demos, scenes, candidates)
            res["seconds"] = {"analyse": time.perf_counter() - t0, "oracle": res.pop("oracle_seconds")}
            return res
    finally:
        if own_scenes:
            scenes.close()


def _analyse(f: DemoFile, reconstruct: str, sam3: Any, clip: Any, parser: Any, key_frames: int,
             max_demos: int | None, scenes: SceneModels, candidates: str = "recorded") -> dict[str, Any]:
    named = sam3 is None and candidates == "recorded"  # candidates carry the simulator's stable names
    env = f.env_args
    goal = _goal_objects(f)
    language = f.language
    phrases, entities, verbs, destinations = _parse_task(language, parser)
    demos = f.demo_names()[:max_demos] if max_demos else f.demo_names()
    if not demos:
        raise DemoFileError(f"{f.path}: no demo_* groups in data")
    per_demo: dict[str, dict[str, Any]] = {}
    oracle_s = 0.0  # seconds spent on the oracle's checks (audit only, not part of the supervision)
    votes: list[Counter] = [Counter() for _ in phrases]
    first_ranking: list[dict] = []
    for name in demos:
        view = cand_mod.load_demo_view(f, name, need_seg=named, key_frames=key_frames, privileged=named)
        cands, ranked, chosen = _choose(view, phrases, entities, sam3, clip, candidates)
        for j, c in enumerate(chosen):
            if c is not None:
                votes[j][c.name if named else f"{phrases[j]}#{j}"] += 1
        if not first_ranking:
            first_ranking = [{"phrase": r.phrase, "candidates": r.scores[:6], "why": r.why} for r in ranked]
        per_demo[name] = {"view": view, "cands": cands, "chosen": chosen, "ranked": ranked}
    # the task's instance per target: majority over demos (recorded names are stable across demos)
    task_names: list[str | None] = []
    for j in range(len(phrases)):
        task_names.append(votes[j].most_common(1)[0][0] if votes[j] else None)
    # reconstruct + canonical views per distinct chosen instance
    oracle_goal = [] if named else oracle_mod.target_objects(phrases, env, goal)  # what audits each target
    meshes: dict[str, dict[str, Any]] = {}
    for j, inst_name in enumerate(task_names):
        if inst_name is None or inst_name in meshes:
            continue
        src = next((d for d, pd in per_demo.items() if pd["chosen"][j] is not None
                    and (not named or pd["chosen"][j].name == inst_name)), None)
        pd = per_demo[src]
        cand = pd["chosen"][j]
        label = inst_name
        if reconstruct == "sim-mesh":
            label = cand.name if cand.source == "recorded" else match_scene_instance(
                scenes, f.path, f.env_args, f.bddl, phrases[j])
            tm = sim_mesh(scenes, f.path, f.env_args, f.bddl, np.asarray(f.require(src, "states")[0]), label,
                          demo_layout(scenes, f, src))
        else:
            tm = rgbd_fusion(pd["view"], cand)
        mesh = tm.trimesh()
        chamfer = None
        if not named and reconstruct == "rgbd-fusion" and oracle_goal[j]:  # the simulator's mesh as the oracle
            step = int(pd["view"].frames[fusion_frames(pd["view"], cand)[0]])
            t1 = time.perf_counter()
            chamfer = oracle_mod.reconstruction_chamfer(scenes, f, src, step, mesh, oracle_goal[j])
            oracle_s += time.perf_counter() - t1
        views, frame = canonical_views(mesh)
        world = tm.vertices @ tm.to_world[:3, :3].T + tm.to_world[:3, 3]
        meshes[inst_name] = {"hash": tm.geometry_hash(), "views": {"rgb": views["rgb"], "depth": views["depth"],
                                                                   "mask": views["mask"].astype(np.uint8)},
                             "frame": frame.to_dict(), "method": tm.method, "source_demo": src, "label": label,
                             "cloud": tm.points if tm.points is not None else world, "n_faces": int(len(tm.faces)),
                             "oracle_chamfer": chamfer}
    # per demo: assignment, phase check, dynamic masks, geo key frames
    demos_out: dict[str, dict[str, Any]] = {}
    for name, pd in per_demo.items():
        view = pd["view"]
        chosen = [c if (c is not None and (not named or c.name == task_names[j])) else None
                  for j, c in enumerate(pd["chosen"])]
        if named:  # the task's choice, located in this demo
            by_name = {c.name: c for c in pd["cands"]}
            chosen = [by_name.get(n) if n else None for n in task_names]
        inst = [c.instance if c is not None else None for c in chosen]
        positions = {}
        for c in chosen:
            if c is None or c.instance in positions:
                continue
            pose = view.poses.get(c.pose_name) if c.pose_name else None
            positions[c.instance] = (np.asarray(pose[:, :3], float) if pose is not None and len(pose) == view.T
                                     else assign_mod.interpolate_positions(view.frames, c.position, c.valid, view.T))
        world = all(c is None or c.world for c in chosen)
        scale = 1.0 if world else 0.5  # image-height units without depth: looser thresholds
        rgb_all = np.asarray(view.rgb_all)
        obs = f.data[name]["obs"]
        depth_all = f.frames(name, "agentview_depth") if "agentview_depth" in obs else None
        tracked = {}
        if world and depth_all is not None and view.K is not None and view.T_world is not None:
            robot_all = f.frames(name, "agentview_robot_mask") > 0 if "agentview_robot_mask" in obs else None
            for c in chosen:  # point tracks for push stages (a recorded pose, privileged, needs none)
                if c is not None and c.pose_name is None and c.instance not in tracked:
                    tracked[c.instance] = track_steps(rgb_all, depth_all, view.K, view.T_world, view.frames,
                                                      c.masks, robot_all)
        a = assign_mod.assign(view.T, inst, view.closed, positions, view.ee if world else None,
                              move_min=assign_mod.MOVE_MIN * scale, push_speed=assign_mod.PUSH_SPEED * scale,
                              tracks=tracked)
        dyn = dynamic_masks(rgb_all, depth_all, out_size=DYN_SIZE)
        gk = np.unique(np.linspace(0, len(view.frames) - 1, min(GEO_FRAMES, len(view.frames))).round().astype(int))
        steps = view.frames[gk]
        crops, crop_masks, crop_ok = _target_crops(view, gk, a.m[steps], chosen)
        t1 = time.perf_counter()
        oracle = None if named else [oracle_mod.target_iou(f, name, view.frames, c.masks if c else None, g)
                                     for c, g in zip(chosen, oracle_goal, strict=True)]
        m_agree = None  # one target: m_t is 0 throughout in both, nothing to audit
        if not named and len(set(entities)) > 1 and all(oracle_goal):
            objs = oracle_mod.resolve_objects(f, name, view.frames, [c.masks if c else None for c in chosen],
                                              oracle_goal)
            touch = oracle_mod.contact_phases(scenes, f, name, objs)
            if touch is not None and len(touch) == view.T:
                m_agree = int((oracle_mod.oracle_m(touch, len(oracle_goal)) == a.m).sum())
        oracle_s += time.perf_counter() - t1
        demos_out[name] = {
            "m": a.m, "dyn": dyn, "summary": dict(a.summary(), chosen=[c.name if c else None for c in chosen],
                                                  oracle_iou=oracle, oracle_m_steps=m_agree),
            "geo_steps": steps.astype(np.int32), "scene_frames": view.rgb[gk],
            "scene_depth": None if view.depth is None else view.depth[gk], "crops": crops, "crop_masks": crop_masks,
            "crop_ok": crop_ok,
        }
    first = per_demo[demos[0]]
    rrd = {"frames": first["view"].rgb, "seg": first["view"].seg,
           "instance_names": first["view"].instance_names}
    return {"path": str(f.path), "task": f.path.stem, "language": language, "phrases": phrases,
            "destinations": destinations, "entities": entities, "verbs": verbs, "ranking": first_ranking,
            "votes": [dict(v) for v in votes], "instances": task_names, "meshes": meshes, "demos": demos_out,
            "goal_objects": goal, "named": named, "oracle_objects": oracle_goal,
            "env_args": {k: v for k, v in f.env_args.items() if k in ("suite", "task")},
            "rrd": rrd, "oracle_seconds": oracle_s}


def _target_crops(view: cand_mod.DemoView, gk: np.ndarray, m: np.ndarray, chosen: list
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Crops [N, S, S, 3] of the active target's box in each geo key frame (zeros where not visible)."""
    import cv2

    N = len(gk)
    out = np.zeros((N, CROP_SIZE, CROP_SIZE, 3), np.uint8)
    masks = np.zeros((N, CROP_SIZE, CROP_SIZE), bool)
    ok = np.zeros(N, bool)
    H, W = view.hw
    for i, (k, t) in enumerate(zip(gk, m, strict=True)):
        c = chosen[t] if 0 <= t < len(chosen) else None
        if c is None:
            continue
        ys, xs = np.nonzero(c.masks[k])
        if len(xs) < cand_mod.MIN_PIXELS:
            continue
        cy, cx = (ys.min() + ys.max()) / 2, (xs.min() + xs.max()) / 2
        half = max(ys.max() - ys.min(), xs.max() - xs.min(), 8) * 0.6 + 2
        y0, y1 = int(max(cy - half, 0)), int(min(cy + half + 1, H))
        x0, x1 = int(max(cx - half, 0)), int(min(cx + half + 1, W))
        out[i] = cv2.resize(np.ascontiguousarray(view.rgb[k, y0:y1, x0:x1]), (CROP_SIZE, CROP_SIZE))
        masks[i] = cv2.resize(c.masks[k, y0:y1, x0:x1].astype(np.uint8), (CROP_SIZE, CROP_SIZE),
                              interpolation=cv2.INTER_NEAREST) > 0
        ok[i] = True
    return out, masks, ok


def _worker(args: tuple) -> dict[str, Any]:
    path, reconstruct, key_frames, max_demos, paths, candidates = args
    teachers = None
    if paths and any(paths.get(k) for k in ("clip", "sam3", "parser")):
        from mindvla.teachers.registry import load_teachers

        teachers = load_teachers(clip=paths.get("clip"), sam3=paths.get("sam3"), parser=paths.get("parser"),
                                 device=paths.get("device", "cpu"))
    return analyse_task(path, reconstruct, teachers, key_frames, max_demos, candidates=candidates)


# ---------------------------------------------------------------------------- main process
def build_supervision(demos_dir: str | Path, out_dir: str | Path, teachers: Any = None, workers: int = 1,
                      reconstruct: str = "rgbd-fusion", teacher_paths: dict[str, Any] | None = None,
                      rrd: bool = True, key_frames: int = 32, max_demos: int | None = None,
                      progress: bool | None = None, candidates: str = "rgbd") -> dict[str, Any]:
    """Build (or resume) ``out_dir`` from every demo file under ``demos_dir``; returns the audit dict.

    Defaults: from the demonstration alone. ``candidates``: "rgbd" (class-agnostic objects from depth,
    calibration and the robot's own body mask: ``objects3d.py``) or "recorded" (the simulator's instance
    segmentation and names, privileged); ``reconstruct``: "rgbd-fusion" (the chosen object's masked depth)
    or "sim-mesh" (the simulator's mesh, privileged)."""
    if reconstruct not in METHODS:
        raise BuildError(f"--reconstruct {reconstruct!r}: expected one of {', '.join(METHODS)}")
    if candidates not in CANDIDATE_SOURCES:
        raise BuildError(f"--candidates {candidates!r}: expected one of {', '.join(CANDIDATE_SOURCES)}")
    files = list_demo_files(demos_dir)
    paths = {k: v for k, v in (teacher_paths or {}).items() if v is not None}
    if teachers is None:
        from mindvla.teachers.registry import load_teachers

        teachers = load_teachers(**paths)
    out = Path(out_dir)
    names = dict(teachers.names)
    layers = tuple(getattr(teachers.vggt, "layers", (4, 11, 17, 23)))
    old = out / "targets.json"
    if old.exists():
        try:
            prev = json.loads(old.read_text())
        except json.JSONDecodeError as e:
            raise BuildError(f"{old}: not valid JSON ({e.msg}); remove it or use another --out") from None
        if (prev.get("teachers") != names or prev.get("reconstruct", reconstruct) != reconstruct
                or prev.get("candidates", "recorded") != candidates):
            raise BuildError(f"{old}: built with teachers {prev.get('teachers')} / {prev.get('reconstruct')} / "
                             f"{prev.get('candidates', 'recorded')} candidates, not {names} / {reconstruct} / "
                             f"{candidates}; use another --out")
    writer = SupervisionWriter(out, names, tuple(), layers, extra={"reconstruct": reconstruct,
                                                                   "candidates": candidates,
                                                                   "build_version": BUILD_VERSION})
    if old.exists():
        writer.index["latent_shape"] = json.loads(old.read_text()).get("latent_shape", [])
    todo = [p for p in files if not (p.stem in writer.index["tasks"]
                                     and (out / "assignment" / f"{p.stem}.safetensors").exists())]
    if workers > 1 and len(todo) > 1:
        for k in ("clip", "sam3", "parser"):
            if getattr(teachers, k, None) is not None and not paths.get(k):
                raise BuildError(f"workers > 1 load the {k} teacher in each worker: pass its path in "
                                 f"teacher_paths['{k}'] (or use workers=1)")
    recorder = None
    if rrd and todo:  # a resumed run records its own tasks next to the earlier recording
        rrd_path, n = out / "supervision.rrd", 1
        while rrd_path.exists():
            n += 1
            rrd_path = out / f"supervision-{n}.rrd"
        recorder = _Recorder(rrd_path)
    bar = tqdm(total=len(todo), desc="supervise", unit="task", disable=None if progress is None else not progress)
    try:
        if workers <= 1 or len(todo) <= 1:
            scenes = SceneModels()
            try:
                for p in todo:
                    res = analyse_task(str(p), reconstruct, teachers, key_frames, max_demos, scenes, candidates)
                    _finish(res, writer, teachers, recorder)
                    _write_audit(out, writer)
                    bar.update(1)
            finally:
                scenes.close()
        else:
            with spawn_pool(workers) as pool:
                jobs = [(str(p), reconstruct, key_frames, max_demos, paths, candidates) for p in todo]
                for res in pool.map(_worker, jobs):
                    _finish(res, writer, teachers, recorder)
                    _write_audit(out, writer)
                    bar.update(1)
    finally:
        bar.close()
        if recorder is not None:
            recorder.close()
    return _write_audit(out, writer)


def _finish(res: dict[str, Any], writer: SupervisionWriter, teachers: Any, recorder: Any) -> None:
    """Encode new geometries, compute frame features, write the task, log it to the recording."""
    t0 = time.perf_counter()
    task = res["task"]
    tids: dict[str, str] = {}
    for inst, mesh in res["meshes"].items():
        tid = f"{re.sub(r'[^A-Za-z0-9_]+', '_', mesh['label']).strip('_')}-{mesh['hash'][:8]}"
        tids[inst] = tid
        v = mesh["views"]
        if not writer.has_target(tid):
            tri = np.asarray(teachers.vae.encode_views(v["rgb"], v["mask"].astype(bool)), np.float32)
            geo = np.asarray(teachers.vggt.canonical(v["rgb"], v["depth"], v["mask"].astype(bool)), np.float32)
            writer.add_target(tid, {"instance": mesh["label"], "geometry_hash": mesh["hash"], "method": mesh["method"],
                                    "frame": mesh["frame"], "faces": mesh["n_faces"], "tasks": [task]},
                              tri, geo, views=v)
            writer.index["latent_shape"] = list(tri.shape)
        elif task not in writer.index["targets"][tid].setdefault("tasks", []):
            writer.index["targets"][tid]["tasks"].append(task)
    targets = [tids.get(n) if n else None for n in res["instances"]]
    per_demo: dict[str, dict[str, np.ndarray]] = {}
    demos_info: dict[str, Any] = {}
    for name, d in res["demos"].items():
        scene = np.asarray(teachers.vggt.frames(d["scene_frames"], d["scene_depth"]), np.float16)
        crop = np.zeros_like(scene)
        if d["crop_ok"].any():
            ok = d["crop_ok"]
            crop[ok] = np.asarray(teachers.vggt.frames(d["crops"][ok], None, d["crop_masks"][ok]), np.float16)
        per_demo[name] = {"m": d["m"].astype(np.int16), "dyn": d["dyn"].astype(np.uint8), "geo_steps": d["geo_steps"],
                          "scene_geo": scene, "crop_geo": crop}
        ok = d["summary"]["phase_ok"] and all(t is not None for t in targets)
        demos_info[name] = dict(d["summary"], phase_ok=bool(ok))
        del demos_info[name]["stages"]
        demos_info[name]["stages"] = d["summary"]["stages"]
    goal = res["goal_objects"] if res.get("named", True) else None  # unnamed candidates: the oracle audits them
    chosen = [n for n in res["instances"] if n]
    sec = res.get("seconds")  # one process: analysis (oracle checks apart) + features; a resumed task has none
    timing = {} if not sec else {"seconds": round(sec["analyse"] - sec["oracle"] + time.perf_counter() - t0, 1),
                                 "oracle_seconds": round(sec["oracle"], 1)}
    audit = {
        **timing,
        "language": res["language"], "phrases": res["phrases"], "destinations": res["destinations"],
        "verbs": res["verbs"], "entities": res["entities"],
        "ranking": res["ranking"], "votes": res["votes"], "instances": res["instances"],
        "goal_objects": res["goal_objects"],
        # every chosen instance is one of the goal's objects (a goal may hold more: "Turnon flat_stove_1"
        # in "put both moka pots on the stove"); goal_missing lists those that no target chose
        "goal_match": None if goal is None else bool(chosen) and set(chosen) <= set(goal),
        "goal_missing": None if goal is None else [g for g in goal if g not in chosen],
        "phase_ok": sum(v["phase_ok"] for v in demos_info.values()), "demos": len(demos_info),
        "phase_failures": {d: v["reasons"] for d, v in demos_info.items() if not v["phase_ok"]},
    }
    checks = [x for v in demos_info.values() for x in (v.get("oracle_iou") or []) if x is not None]
    if checks:  # demonstration-only candidates, audited against the simulator's instance masks
        audit["oracle_iou_median"] = float(np.median([x[0] for x in checks]))
        audit["oracle_coverage_median"] = float(np.median([x[1] for x in checks]))
        audit["oracle_targets_ok"] = sum(x[0] >= oracle_mod.IOU_OK for x in checks)
        audit["oracle_targets"] = len(checks)
        audit["oracle_objects"] = res.get("oracle_objects") or []  # per target, what its IoU is measured against
    agree = [(v["oracle_m_steps"], v["length"]) for v in demos_info.values()
             if v.get("oracle_m_steps") is not None and v["phase_ok"]]
    if agree:  # m_t against the simulator's contact phases, over the demos that supervise (phase check passed)
        audit["oracle_m_steps"] = [sum(a for a, _ in agree), sum(n for _, n in agree)]
    chamfer = [res["meshes"].get(n, {}).get("oracle_chamfer") if n else None for n in res["instances"]]
    if any(c is not None for c in chamfer):  # per target: [mm, simulator object, accuracy, completeness]
        audit["oracle_chamfer_mm"] = [None if c is None else [round(c[0], 1), c[1], *(round(x, 1) for x in c[2:])]
                                      for c in chamfer]
    info = {"language": res["language"], "phrases": res["phrases"], "destinations": res["destinations"],
            "targets": [t for t in targets if t],
            "target_slots": targets, "demos": demos_info, "audit": audit, **res["env_args"]}
    writer.add_task(task, info, per_demo)
    if recorder is not None:
        recorder.log_task(res, tids)


def reconstruction_label(method: str | None) -> str | None:
    """The reconstruction method as the audit names it: sim-mesh reads the simulator's own geoms."""
    return "sim-mesh (the simulator's own geoms, privileged)" if method == "sim-mesh" else method


def candidates_label(teachers: dict[str, str], source: str = "recorded") -> str:
    """Where the candidate instances came from: SAM 3, RGB-D, or the simulator's segmentation and names."""
    if "sam3" in teachers:
        return "SAM 3 text-prompted masks"
    if source == "rgbd":
        return "class-agnostic RGB-D objects (depth, calibration, the robot's own body; no simulator labels)"
    return "the simulator's instance segmentation and object names (privileged)"


def _write_audit(out: Path, writer: SupervisionWriter) -> dict[str, Any]:
    tasks = writer.index["tasks"]
    rows = {t: info.get("audit", {}) for t, info in sorted(tasks.items())}
    bddl = [a for a in rows.values() if a.get("goal_match") is not None]
    summary = {"tasks": len(rows), "targets": len(writer.index["targets"]),
               "bddl_tasks": len(bddl), "bddl_match": sum(bool(a["goal_match"]) for a in bddl),
               "demos": sum(a.get("demos", 0) for a in rows.values()),
               "phase_ok": sum(a.get("phase_ok", 0) for a in rows.values()),
               "teachers": writer.index["teachers"], "reconstruct": writer.index.get("reconstruct"),
               "candidates": candidates_label(writer.index["teachers"], writer.index.get("candidates", "recorded")),
               "oracle_targets": sum(a.get("oracle_targets", 0) for a in rows.values()),
               "oracle_targets_ok": sum(a.get("oracle_targets_ok", 0) for a in rows.values())}
    secs = [a["seconds"] for a in rows.values() if "seconds" in a]
    if secs:  # per task, one process (CPU), the oracle's checks apart
        summary["seconds_per_task_median"] = round(float(np.median(secs)), 1)
        summary["seconds_per_task_max"] = round(float(max(secs)), 1)
        summary["seconds_tasks"] = len(secs)
    steps = [a["oracle_m_steps"] for a in rows.values() if a.get("oracle_m_steps")]
    if steps:
        summary["oracle_m_steps"] = [sum(a for a, _ in steps), sum(n for _, n in steps)]
    chamfer = [c[0] for a in rows.values() for c in a.get("oracle_chamfer_mm") or [] if c is not None]
    if chamfer:
        summary["oracle_chamfer_median_mm"] = round(float(np.median(chamfer)), 1)
        summary["oracle_chamfer_targets"] = len(chamfer)
        parts = [c[2:4] for a in rows.values() for c in a.get("oracle_chamfer_mm") or [] if c and len(c) >= 4]
        if parts:
            summary["oracle_accuracy_median_mm"] = round(float(np.median([p[0] for p in parts])), 1)
            summary["oracle_completeness_median_mm"] = round(float(np.median([p[1] for p in parts])), 1)
    audit = {"summary": summary, "tasks": rows}
    atomic_write_json(out / "audit.json", audit)
    atomic_write_text(out / "audit.md", audit_markdown(audit))
    return audit


def audit_markdown(audit: dict[str, Any]) -> str:
    s = audit["summary"]
    lines = ["# Supervision audit", "",
             f"- tasks: {s['tasks']}, distinct target geometries: {s['targets']}",
             f"- chosen instances = goal objects (the BDDL goal; metaworld: the task's object): "
             f"{s['bddl_match']}/{s['bddl_tasks']} tasks",
             f"- phase consistency: {s['phase_ok']}/{s['demos']} demos",
             f"- teachers: {teacher_labels(s['teachers'])}",
             f"- candidates: {s.get('candidates', 'unknown')}; "
             f"reconstruction: {reconstruction_label(s['reconstruct'])}"]
    if s.get("oracle_targets"):
        lines.append(f"- oracle (the simulator's instance masks, read only here): targets chosen correctly "
                     f"(IoU >= {oracle_mod.IOU_OK}) {s['oracle_targets_ok']}/{s['oracle_targets']} demo targets")
    if s.get("oracle_chamfer_targets"):
        lines.append(f"- reconstruction error (symmetric Chamfer to the simulator's mesh of the oracle object, read "
                     f"only here): median {s['oracle_chamfer_median_mm']} mm over {s['oracle_chamfer_targets']} "
                     "reconstructed targets" + (
                         f"; accuracy (reconstruction -> mesh) {s['oracle_accuracy_median_mm']} mm, completeness "
                         f"(mesh -> reconstruction) {s['oracle_completeness_median_mm']} mm"
                         if "oracle_accuracy_median_mm" in s else ""))
    if s.get("oracle_m_steps"):
        a, n = s["oracle_m_steps"]
        lines.append(f"- m_t equal to the simulator's contact phases (tasks with several targets, demos that passed "
                     f"the phase check): {a}/{n} steps ({100 * a / n:.1f}%); one-target tasks agree by construction")
    if s.get("seconds_tasks"):
        lines.append(f"- time per task (one process, CPU; candidates, ranking, reconstruction, views, assignment and "
                     f"features, the oracle's checks apart): median {s['seconds_per_task_median']} s, max "
                     f"{s['seconds_per_task_max']} s over {s['seconds_tasks']} tasks")
    lines += ["", "| task | phrases | instances | goal objects | match | oracle IoU "
              "| Chamfer (accuracy / completeness), mm | m_t = contact "
              "phases | phase ok | s |", "|---|---|---|---|---|---|---|---|---|---|"]
    for t, a in audit["tasks"].items():
        against = "; ".join("/".join(o) for o in a.get("oracle_objects", []))
        iou = (f"{a['oracle_iou_median']:.2f}, coverage {a['oracle_coverage_median']:.2f} "
               f"({a['oracle_targets_ok']}/{a['oracle_targets']}{' vs ' + against if against else ''})"
               ) if "oracle_iou_median" in a else "-"
        cd = ", ".join("-" if c is None else f"{c[0]:.1f}" + (f" ({c[2]:.1f} / {c[3]:.1f})" if len(c) >= 4 else "")
                       for c in a.get("oracle_chamfer_mm") or []) or "-"
        ms = a.get("oracle_m_steps")
        mt = f"{100 * ms[0] / ms[1]:.1f}% of {ms[1]} steps" if ms else "-"
        lines.append(f"| {t} | {', '.join(a.get('phrases', []))} | {', '.join(str(x) for x in a.get('instances', []))} "
                     f"| {', '.join(a.get('goal_objects') or []) or '-'} | "
                     f"{'-' if a.get('goal_match') is None else ('yes' if a['goal_match'] else 'NO')} | {iou} | {cd} | "
                     f"{mt} | {a.get('phase_ok', 0)}/{a.get('demos', 0)} | {a.get('seconds', '-')} |")
    lines.append("")
    for t, a in audit["tasks"].items():
        lines += [f"## {t}", "", f"instruction: {a.get('language', '')}", ""]
        for r in a.get("ranking", []):
            lines.append(f"- **{r['phrase']}** → {r['why'] or 'no choice'}")
            for c in r["candidates"]:
                lines.append(f"  - {c['name']}: {c['score']:.3f} (semantic {c['semantic']:.2f}, "
                             f"segmentation {c['segmentation']:.2f}, motion {c['motion']:.2f})")
        if a.get("goal_missing"):
            lines.append(f"- goal objects no target chose: {', '.join(a['goal_missing'])}")
        fails = a.get("phase_failures", {})
        if fails:
            lines.append(f"- phase check failed in {len(fails)} demo(s) (kept out of L_tri/L_geo):")
            for d, why in list(fails.items())[:20]:
                lines.append(f"  - {d}: {'; '.join(why) or 'no chosen instance'}")
        lines.append("")
    return "\n".join(lines) + "\n"


class _Recorder:
    """supervision.rrd: per task the first demo's key frames + segmentation, candidate scores, clouds, views."""

    def __init__(self, path: Path):
        import rerun as rr

        self.path = path
        self.tmp = path.with_name(f".{path.name}.tmp")
        self.rec = rr.RecordingStream("mindvla_supervision")
        self.rec.save(str(self.tmp))
        self.rr = rr

    def log_task(self, res: dict[str, Any], tids: dict[str, str]) -> None:
        rr, rec = self.rr, self.rec
        task = res["task"]
        rec.log(f"{task}/instruction", rr.TextDocument(f"{res['language']}\n\ntargets: {res['phrases']}\n"
                                                       f"instances: {res['instances']}"), static=True)
        fr = res["rrd"]
        for k, img in enumerate(fr["frames"]):
            rec.set_time("key_frame", sequence=k)
            rec.log(f"{task}/frames/rgb", rr.Image(img))
            if fr["seg"] is not None:
                rec.log(f"{task}/frames/seg", rr.SegmentationImage(np.maximum(fr["seg"][k], 0).astype(np.uint16)))
        rec.reset_time()
        for r in res["ranking"]:
            txt = "\n".join(f"{c['name']}: {c['score']:.3f} (sem {c['semantic']:.2f}, mot {c['motion']:.2f})"
                            for c in r["candidates"])
            rec.log(f"{task}/candidates/{re.sub(r'[^A-Za-z0-9_]+', '_', r['phrase'])}",
                    rr.TextDocument(f"{r['why']}\n\n{txt}"), static=True)
        for inst, mesh in res["meshes"].items():
            base = f"{task}/targets/{tids[inst]}"
            rec.log(f"{base}/cloud", rr.Points3D(np.asarray(mesh["cloud"], np.float32)), static=True)
            for v in range(3):
                rec.log(f"{base}/view{v}/rgb", rr.Image(mesh["views"]["rgb"][v]), static=True)
                rec.log(f"{base}/view{v}/depth", rr.DepthImage(mesh["views"]["depth"][v]), static=True)

    def close(self) -> None:

        self.rec.flush()
        self.rec.disconnect()
        if self.tmp.exists():
            os.replace(self.tmp, self.path)
