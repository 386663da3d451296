"""Candidate instances for the target phrases, found in a demo's frames.

Backends:

* ``recorded`` (default): the instance segmentation the demo recorded (``obs/agentview_seg``) and the
  instance names of its ``env_args`` (``instance_names``: id → name). Every visible instance that is not
  robot, table, arena or background is a candidate, with segmentation confidence 1.
* ``rgbd``: class-agnostic objects on the table from depth, the camera calibration and the robot's own body
  mask (``objects3d.py``); reads no simulator instance id, name, pose or mesh (``load_demo_view(...,
  privileged=False)`` does not even load them).
* ``sam3``: SAM 3 (``teachers.sam3.segment``) on key frames with a low threshold (0.1), prompted with the
  phrase and its generic category prompt; masks are linked across key frames by IoU. Official LIBERO files
  (no depth, no segmentation) need this backend.

For each candidate the module measures where it is per frame (world points from depth + camera matrices,
or recorded object poses, or pixel centroids when neither exists) and how much it moves while the end
effector is near it (``rank.motion_scores``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mindvla.formats.hdf5 import DemoFile, DemoFileError
from mindvla.supervision import objects3d
from mindvla.supervision.objects3d import back_project, mask_iou
from mindvla.supervision.rank import Looks, motion_scores

NON_OBJECT = ("panda", "gripper", "robot", "mount", "arena", "background", "table", "floor", "wall", "world",
              "mocap", "tablelink", "retainingwall", "sawyer", "pedestal", "controller", "occluder", "right_",
              "camera", "light", "skybox")
ROBOT_ROOTS = ("base",)
MIN_PIXELS = 3  # an instance must cover this many pixels in some key frame
KEY_FRAMES = 32  # frames analysed per demo
CLOSED_ABOVE = 0.5  # commanded gripper action above this = closed (LIBERO: +1 close; metaworld: effort, noisy)
CONTACT_M = 0.05  # end effector this close (m) to a candidate's nearest point counts as contact


# ---------------------------------------------------------------------------- demo view
@dataclass
class DemoView:
    """What supervision needs from one demo, on key frames ``frames`` (indices into the T steps)."""

    path: Path
    name: str
    T: int
    frames: np.ndarray  # [F] step indices
    rgb: np.ndarray  # [F, H, W, 3] uint8
    depth: np.ndarray | None  # [F, H, W] float32 metric z-depth
    seg: np.ndarray | None  # [F, H, W] int32 instance ids
    ee: np.ndarray | None  # [T, 3] end-effector position (world)
    closed: np.ndarray  # [T] bool gripper closed (commanded)
    poses: dict[str, np.ndarray]  # name -> [T, 7]
    K: np.ndarray | None  # [3, 3]
    T_world: np.ndarray | None  # [4, 4] world -> camera (OpenCV)
    instance_names: dict[int, str]
    rgb_all: Any = None  # full-rate frames [T, H, W, 3] (upright) for tracking
    robot: np.ndarray | None = None  # [F, H, W] bool the robot's own body (obs/agentview_robot_mask)
    wrist_depth: np.ndarray | None = None  # [F, H, W] float32 the wrist camera's z-depth (obs/eye_in_hand_depth)
    wrist_robot: np.ndarray | None = None  # [F, H, W] bool the robot's own body in the wrist camera
    wrist_rgb: np.ndarray | None = None  # [F, H, W, 3] uint8
    wrist_K: np.ndarray | None = None  # [3, 3]
    wrist_T_world: np.ndarray | None = None  # [F, 4, 4] world -> wrist camera (OpenCV), from the arm's kinematics
    _points: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)  # key_points()

    @property
    def hw(self) -> tuple[int, int]:
        return self.rgb.shape[1], self.rgb.shape[2]

    def key_points(self) -> np.ndarray | None:
        """[F, H, W, 3] world points of every key frame's pixels (``back_project``; None without depth/camera),
        computed once: candidates, ranking and reconstruction read them hundreds of times a demo. Read-only."""
        if self.depth is None or self.K is None or self.T_world is None:
            return None
        if self._points is None:
            self._points = np.stack([back_project(d, self.K, self.T_world) for d in self.depth])
            self._points.flags.writeable = False
        return self._points

    def world_points(self, k: int, mask: np.ndarray) -> np.ndarray | None:
        """World points [N, 3] of mask pixels in key frame k (None without depth/camera)."""
        points = self.key_points()
        if points is None:
            return None
        pts = points[k][mask]
        return pts[np.isfinite(pts).all(1)]


def _find(d: dict, *keys: str) -> Any:
    for k in keys:
        if k in d and d[k] is not None:
            return d[k]
    return None


def camera_from_env_args(env_args: dict) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(K, T_world) of the agentview camera from a demo's env_args (several spellings accepted)."""
    K = _find(env_args, "camera_K", "agentview_K", "K")
    T = _find(env_args, "camera_T_world", "agentview_T_world", "T_world")
    cams = env_args.get("cameras") or env_args.get("camera_matrices")
    if (K is None or T is None) and isinstance(cams, dict) and cams:
        cam = cams.get("agentview") or cams.get(env_args.get("agentview_camera", "")) or next(iter(cams.values()))
        if isinstance(cam, dict):
            K = K if K is not None else _find(cam, "K", "camera_K")
            T = T if T is not None else _find(cam, "T_world", "camera_T_world")
    return (None if K is None else np.asarray(K, float).reshape(3, 3),
            None if T is None else np.asarray(T, float).reshape(4, 4))


def instance_names_from_env_args(env_args: dict) -> dict[int, str]:
    raw = _find(env_args, "instance_names", "instances", "seg_names")
    if isinstance(raw, dict):
        return {int(k): str(v) for k, v in raw.items()}
    if isinstance(raw, list):
        return dict(enumerate(str(v) for v in raw))
    return {}


def key_frame_indices(T: int, n: int = KEY_FRAMES) -> np.ndarray:
    return np.unique(np.linspace(0, T - 1, min(n, T)).round().astype(int))


def load_demo_view(f: DemoFile, name: str, need_seg: bool = True, key_frames: int = KEY_FRAMES,
                   privileged: bool = True) -> DemoView:
    """Read one demo's key frames and signals; a missing key raises one line naming file and key.

    ``privileged=False``: leave out what only the simulator knows (instance segmentation, object poses,
    instance names)."""
    g = f.data[name]
    T = f.length(name)
    if "obs" not in g:
        raise DemoFileError(f"{f.path}: data/{name} has no 'obs'")
    obs = g["obs"]
    for key in ("agentview_rgb",) + (("agentview_seg",) if need_seg else ()):
        if key not in obs:
            hint = " (recorded segmentation needed; pass --sam3 PATH for files without it)" if key.endswith(
                "seg") else ""
            raise DemoFileError(f"{f.path}: data/{name}/obs has no '{key}'{hint}")
    idx = key_frame_indices(T, key_frames)
    rgb = f.frames(name, "agentview_rgb", idx)
    depth = f.frames(name, "agentview_depth", idx).astype(np.float32) if "agentview_depth" in obs else None
    seg = f.frames(name, "agentview_seg", idx).astype(np.int32) if privileged and "agentview_seg" in obs else None
    robot = f.frames(name, "agentview_robot_mask", idx) > 0 if "agentview_robot_mask" in obs else None
    ee = np.asarray(obs["ee_states"], np.float64)[:, :3] if "ee_states" in obs else None
    actions = np.asarray(f.require(name, "actions"))
    closed = actions[:, -1] > CLOSED_ABOVE
    poses = ({k: np.asarray(v) for k, v in g["object_poses"].items()} if privileged and "object_poses" in g
             else {})
    env_args = f.env_args
    K, Tw = camera_from_env_args(env_args)
    if K is None and "camera_K" in obs:
        K = np.asarray(obs["camera_K"][0], float)
    if Tw is None and "camera_T_world" in obs:
        Tw = np.asarray(obs["camera_T_world"][0], float)
    names = instance_names_from_env_args(env_args) if privileged else {}
    if privileged and not names and "instance_names" in f.data.attrs:
        try:
            names = {int(k): v for k, v in json.loads(f.attrs["instance_names"]).items()}
        except (json.JSONDecodeError, TypeError, ValueError):
            names = {}
    if seg is not None and not names and need_seg:
        raise DemoFileError(f"{f.path}: data.env_args has no 'instance_names' (needed to name segmentation ids)")
    wrist: dict[str, Any] = {}
    wK = env_args.get("eye_in_hand_K")
    if "eye_in_hand_depth" in obs and "eye_in_hand_T_world" in obs and wK is not None:
        wrist = {"wrist_depth": f.frames(name, "eye_in_hand_depth", idx).astype(np.float32),
                 "wrist_robot": (f.frames(name, "eye_in_hand_robot_mask", idx) > 0
                                 if "eye_in_hand_robot_mask" in obs else None),
                 "wrist_rgb": f.frames(name, "eye_in_hand_rgb", idx) if "eye_in_hand_rgb" in obs else None,
                 "wrist_K": np.asarray(wK, float).reshape(3, 3),
                 "wrist_T_world": np.asarray(obs["eye_in_hand_T_world"][idx], float)}  # poses: never flipped
    return DemoView(f.path, name, T, idx, rgb, depth, seg, ee, closed, poses, K, Tw, names,
                    rgb_all=f.frames(name, "agentview_rgb"), robot=robot, **wrist)


# ---------------------------------------------------------------------------- candidates
@dataclass
class Candidate:
    """One candidate instance: its masks on the key frames and its per-frame position."""

    instance: int
    name: str
    masks: np.ndarray  # [F, H, W] bool
    seg_score: float
    source: str  # "recorded" | "sam3"
    position: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # [F, 3]
    valid: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # [F]
    world: bool = False  # positions in metres (world frame)
    pose_name: str | None = None  # the recorded pose that ``position`` follows (None: from the masks)
    ee_dist: np.ndarray | None = None  # [F] distance (m) of the end effector to the instance's nearest point

    def first_visible(self) -> int:
        area = self.masks.reshape(len(self.masks), -1).sum(1)
        return int(np.argmax(area >= MIN_PIXELS)) if (area >= MIN_PIXELS).any() else 0


def is_object_name(name: str) -> bool:
    n = name.lower()
    return n not in ROBOT_ROOTS and not any(s in n for s in NON_OBJECT)


def recorded_candidates(view: DemoView) -> list[Candidate]:
    """Every visible, non-robot, non-scene instance of the recorded segmentation."""
    if view.seg is None:
        raise DemoFileError(f"{view.path}: data/{view.name}/obs has no 'agentview_seg'")
    out = []
    ids, counts = np.unique(view.seg, return_counts=True)
    for i in ids:
        name = view.instance_names.get(int(i))
        if name is None or int(i) < 0 or not is_object_name(name):
            continue
        masks = view.seg == i
        if masks.reshape(len(masks), -1).sum(1).max() < MIN_PIXELS:
            continue
        out.append(Candidate(int(i), name, masks, 1.0, "recorded"))
    parts = pose_owners(view, {c.instance: c.name for c in out})
    for c in out:
        locate(view, c, parts.get(c.instance, []))
    return out


def rgbd_candidates(view: DemoView) -> list[Candidate]:
    """Class-agnostic objects on the table (``objects3d.track_objects``), located by depth."""
    where = f"{view.path}: data/{view.name}"
    if view.depth is None:
        raise DemoFileError(f"{where}/obs has no 'agentview_depth' (record demos with --with-depth-seg)")
    if view.K is None or view.T_world is None:
        raise DemoFileError(f"{where}: no camera calibration (env_args camera_K / camera_T_world)")
    if view.robot is None:
        raise DemoFileError(f"{where}/obs has no 'agentview_robot_mask' (record demos with --with-depth-seg)")
    try:
        ee = view.ee[view.frames] if view.ee is not None else None
        tracks, _ = objects3d.track_objects(view.depth, view.robot, view.K, view.T_world, view.rgb,
                                            objects3d.COLOUR_M, ee=ee, closed=view.closed[view.frames],
                                            points=view.key_points())
    except ValueError as e:
        raise DemoFileError(f"{where}: {e}") from None
    out = [_rgbd_candidate(view, j, f"object#{j}", masks) for j, masks in enumerate(tracks)]
    return [c for c in out if c is not None]


def _rgbd_candidate(view: DemoView, instance: int, name: str, masks: np.ndarray) -> Candidate | None:
    """One RGB-D candidate of track ``masks`` [F, H, W], located by depth (None when never seen)."""
    seen = masks.reshape(len(masks), -1).sum(1) >= MIN_PIXELS
    if not seen.any():
        return None
    c = Candidate(instance, name, masks, float(seen.mean()), "rgbd")
    locate(view, c)  # the end effector's distance to the nearest point, per key frame
    c.position, c.valid = objects3d.track_positions(view.depth, masks, view.K, view.T_world, view.key_points())
    return c


def with_rigid_parts(view: DemoView, chosen: Candidate, others: list[Candidate]) -> Candidate:
    """``chosen`` grown by the RGB-D candidates in ``others`` rigidly joined to it (``objects3d.rigid_parts``):
    the whole body of a touched part (a knob is the stove). Unchanged when none is."""
    points = view.key_points()
    if points is None:
        return chosen
    parts = objects3d.rigid_parts(view.depth, view.K, view.T_world, chosen.masks, [o.masks for o in others], points)
    if not parts:
        return chosen
    masks = chosen.masks | np.any([others[j].masks for j in parts], axis=0)
    return _rgbd_candidate(view, chosen.instance, chosen.name, masks) or chosen


def pose_owners(view: DemoView, names: dict[int, str]) -> dict[int, list[str]]:
    """Recorded poses of each instance's moving parts (metaworld's "drawer_link", "button", ...).

    A pose named like the instance belongs to it; any other pose is projected into the key frames with the
    camera matrices and belongs to the instance its pixel shows most often (needs a recorded segmentation);
    without camera matrices a name that starts with the instance's name decides.
    """
    owners: dict[int, list[str]] = {}
    by_name = {n: i for i, n in names.items()}
    for pname, pose in view.poses.items():
        if pname in by_name:
            continue
        inst = None
        if view.seg is not None and view.K is not None and view.T_world is not None and len(pose) == view.T:
            from collections import Counter

            votes: Counter = Counter()
            H, W = view.hw
            for k, t in enumerate(view.frames):
                p = view.T_world[:3, :3] @ np.asarray(pose[t, :3], float) + view.T_world[:3, 3]
                if p[2] <= 0:
                    continue
                u, v = (view.K @ p)[:2] / p[2]
                if 0 <= int(v) < H and 0 <= int(u) < W:
                    i = int(view.seg[k, int(v), int(u)])
                    if i in names:
                        votes[i] += 1
            inst = votes.most_common(1)[0][0] if votes else None
        if inst is None:
            inst = next((i for n, i in sorted(by_name.items(), key=lambda x: -len(x[0])) if pname.startswith(n)),
                        None)
        if inst is not None:
            owners.setdefault(inst, []).append(pname)
    return owners


def sam3_candidates(view: DemoView, sam3: Any, phrase: str, threshold: float = 0.1,
                    n_key: int = 8, start_id: int = 1000) -> list[Candidate]:
    """SAM 3 masks for ``phrase`` (the segmenter adds its generic category prompt) on ``n_key`` key frames,
    linked across key frames by IoU > 0.3 into candidates (score = mean detection score)."""
    prompts = [phrase]
    F = len(view.frames)
    keys = np.unique(np.linspace(0, F - 1, min(n_key, F)).round().astype(int))
    tracks: list[dict] = []
    for k in keys:
        dets = sam3.segment(view.rgb[k], prompts, threshold)
        for mask, score, prompt in dets:
            mask = np.asarray(mask, bool)
            best = max(tracks, key=lambda t: mask_iou(t["last"], mask), default=None)
            if best is not None and mask_iou(best["last"], mask) > 0.3 and k not in best["masks"]:
                best["masks"][k], best["last"] = mask, mask
                best["scores"].append(float(score))
            else:
                tracks.append({"masks": {k: mask}, "last": mask, "scores": [float(score)], "prompt": prompt})
    out = []
    H, W = view.hw
    for j, t in enumerate(tracks):
        masks = np.zeros((F, H, W), bool)
        ks = sorted(t["masks"])
        for a in range(F):  # hold each key frame's mask until the next key frame
            prev = [k for k in ks if k <= a]
            masks[a] = t["masks"][prev[-1] if prev else ks[0]]
        c = Candidate(start_id + j, f"{t['prompt']}#{j}", masks, float(np.mean(t["scores"])), "sam3")
        locate(view, c)
        out.append(c)
    return out


def locate(view: DemoView, c: Candidate, parts: list[str] | None = None) -> None:
    """Fill ``c.position`` [F, 3] with the series that moves most among: the instance's recorded pose, the
    poses of its parts, the median of its world points (depth + camera); pixel centroids (in image heights)
    when none of those exists."""
    F = len(view.frames)
    series: list[tuple[np.ndarray, np.ndarray, str | None]] = []  # (position, valid, pose name)
    for pname in [c.name] + list(parts or []):
        pose = view.poses.get(pname)
        if pose is not None and len(pose) == view.T:
            series.append((np.asarray(pose[view.frames, :3], float), np.ones(F, bool), pname))
    world = view.depth is not None and view.K is not None and view.T_world is not None
    if world or not series:  # depth-based (metres) or, with neither depth nor poses, pixel centroids
        pos = np.zeros((F, 3))
        valid = np.zeros(F, bool)
        H = view.hw[0]
        for k in range(F):
            m = c.masks[k]
            if m.sum() < MIN_PIXELS:
                continue
            if world:
                pts = view.world_points(k, m)
                if pts is None or len(pts) == 0:
                    continue
                pos[k] = np.median(pts, 0)
            else:
                ys, xs = np.nonzero(m)
                pos[k] = (xs.mean() / H, ys.mean() / H, 0.0)
            valid[k] = True
        series.append((pos, valid, None))

    def travel(sv: tuple) -> float:
        p, ok, _ = sv
        return float(np.linalg.norm(p[ok] - p[ok][0], axis=1).max()) if ok.any() else -1.0

    c.position, c.valid, c.pose_name = max(series, key=travel)
    c.world = world or c.pose_name is not None
    if world and view.ee is not None:  # nearest visible point: a drawer handle is far from the cabinet origin
        d = np.full(F, np.inf)
        for k in range(F):
            if c.masks[k].sum() >= MIN_PIXELS:
                pts = view.world_points(k, c.masks[k])
                if pts is not None and len(pts):
                    d[k] = np.linalg.norm(pts - view.ee[view.frames[k]], axis=1).min()
        c.ee_dist = d


def contact_scores(view: DemoView, cands: list[Candidate]) -> np.ndarray:
    """Share of the closed-gripper key frames in which the end effector is within ``CONTACT_M`` of the
    candidate's nearest visible point: what the gripper held, also when it moved little (a drawer front
    on its cabinet) while something it bumped moved more."""
    closed = view.closed[view.frames]
    if view.ee is None or not closed.any():
        return np.zeros(len(cands))
    return np.array([float(((c.ee_dist < CONTACT_M) & closed).sum() / closed.sum()) if c.ee_dist is not None
                     else 0.0 for c in cands])


def interaction_times(view: DemoView, cands: list[Candidate]) -> np.ndarray:
    """Per candidate, the median key-frame index at which the closed gripper was within ``CONTACT_M`` of it
    (NaN: never held): the order in which a demonstration handled its objects."""
    closed = view.closed[view.frames]
    out = np.full(len(cands), np.nan)
    if view.ee is None:
        return out
    for j, c in enumerate(cands):
        if c.ee_dist is not None:
            held = np.nonzero((c.ee_dist < CONTACT_M) & closed)[0]
            if len(held):
                out[j] = float(np.median(held))
    return out


def handled_in_order(view: DemoView, cands: list[Candidate]) -> list[int]:
    """The instance each closed-gripper spell of the key frames held (the candidate within ``CONTACT_M`` of the
    end effector in most of its frames), in order, repeats collapsed: [bowl, drawer, bowl] for a demo that moves
    the bowl out of the drawer's way, opens the drawer, then puts the bowl in."""
    closed = view.closed[view.frames]
    if view.ee is None or not cands:
        return []
    near = np.stack([(c.ee_dist < CONTACT_M) if c.ee_dist is not None else np.zeros(len(closed), bool)
                     for c in cands])  # [C, F]
    out: list[int] = []
    edges = np.flatnonzero(np.diff(np.concatenate([[0], closed.astype(np.int8), [0]])))
    for a, b in zip(edges[::2], edges[1::2], strict=True):  # closed key frames [a, b)
        held = near[:, a:b].sum(1)
        if held.max() > 0:
            j = int(np.argmax(held))
            if not out or out[-1] != cands[j].instance:
                out.append(cands[j].instance)
    return out


def candidate_motion(view: DemoView, cands: list[Candidate]) -> np.ndarray:
    """Interaction cue per candidate in [0, 1]: ``rank.motion_scores`` on the key frames; for RGB-D objects
    (no name to match) the mean of that and ``contact_scores``."""
    if cands and all(c.source == "rgbd" for c in cands):
        return 0.5 * _motion(view, cands) + 0.5 * contact_scores(view, cands)
    return _motion(view, cands)


def _motion(view: DemoView, cands: list[Candidate]) -> np.ndarray:

    if not cands:
        return np.zeros(0)
    pos = np.stack([c.position for c in cands])
    valid = np.stack([c.valid for c in cands])
    world = all(c.world for c in cands)
    ee = view.ee[view.frames] if (world and view.ee is not None) else None
    closed = view.closed[view.frames]
    near = None
    if ee is not None:
        from mindvla.supervision.rank import NEAR_M

        near = np.stack([np.linalg.norm(c.position - ee, axis=1) < NEAR_M if c.ee_dist is None
                         else (c.ee_dist < NEAR_M) | (np.linalg.norm(c.position - ee, axis=1) < NEAR_M)
                         for c in cands])
    return motion_scores(pos, valid, ee, closed, near=near)


def looks(view: DemoView, cands: list[Candidate]) -> Looks:
    """Each candidate's mean colour over its visible key frames, and the area it shows (m²) and its world
    position on the first of them (the scene as the instruction describes it, before anything moved)."""
    C = len(cands)
    rgb, area, pos = np.zeros((C, 3)), np.full(C, np.nan), np.full((C, 3), np.nan)
    for i, c in enumerate(cands):
        seen = np.nonzero(c.masks.reshape(len(c.masks), -1).sum(1) >= MIN_PIXELS)[0]
        if not len(seen):
            continue
        rgb[i] = np.median([view.rgb[k][c.masks[k]].mean(0) for k in seen], axis=0) / 255.0
        k = int(seen[0])
        if c.world and c.valid[k]:
            pos[i] = c.position[k]
        if view.depth is not None and view.K is not None:
            z = view.depth[k][c.masks[k]]
            z = z[z > 0]
            if len(z):
                area[i] = len(z) * float(np.median(z)) ** 2 / (view.K[0, 0] * view.K[1, 1])
    return Looks(rgb, area, pos)


def crops(view: DemoView, cands: list[Candidate], size: int = 224) -> np.ndarray:
    """[C, size, size, 3] uint8 crop of each candidate at its first visible key frame (for CLIP)."""
    import cv2

    out = np.zeros((len(cands), size, size, 3), np.uint8)
    H, W = view.hw
    for j, c in enumerate(cands):
        k = c.first_visible()
        ys, xs = np.nonzero(c.masks[k])
        if len(xs) == 0:
            continue
        pad = 4
        y0, y1 = max(ys.min() - pad, 0), min(ys.max() + pad + 1, H)
        x0, x1 = max(xs.min() - pad, 0), min(xs.max() + pad + 1, W)
        out[j] = cv2.resize(np.ascontiguousarray(view.rgb[k, y0:y1, x0:x1]), (size, size),
                            interpolation=cv2.INTER_LINEAR)
    return out
