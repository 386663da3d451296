"""Target geometry: a coloured triangle mesh of the chosen instance.

``sim-mesh`` (default): the instance's geoms from the scene model, rebuilt from what the demo recorded —
LIBERO through ``mindvla.sims.libero.LiberoEnv(suite, task)`` (``env_args`` suite/task, or the official
files' BDDL file name), metaworld through ``mindvla.sims.metaworld.MetaworldEnv(task)`` — and put in the
demo's first state (``states[0]``). Visual geoms are used when the instance has any (LIBERO's group-1
meshes), else all its geoms. Mesh, box, sphere, cylinder, capsule and ellipsoid geoms become triangles;
colours come from the 2D texture sampled at the mesh's texture coordinates, else the material or geom
RGBA. The mesh is returned in the instance's root-body frame (``to_world`` maps it back). SAM 3 candidates
carry no simulator name: they take the rebuilt scene's instance whose name matches the phrase best
(``match_scene_instance``), which is how official LIBERO files (no depth, no segmentation) get meshes.

``rgbd-fusion``: the instance's masked depth on the key frames *before contact* (before the gripper
first comes within ``NEAR_M`` of it, at most ``MAX_FUSION_FRAMES`` frames; a frame whose candidate position is
more than ``STILL_M`` from the last such frame's is left out: the object stands still before contact, so such a
frame is a track that switched to another object) is back-projected with the
camera matrices into a world-frame point cloud (mask eroded by one pixel against edge bleeding, 5 mm
voxel filter, points farther than 3 median distances from the centroid dropped), then meshed as its
convex hull with per-vertex colours of the nearest cloud point. From one static camera this sees one
side only and the hull fills concavities (a bowl comes out solid): a coarse but pose-consistent shape. Demos
with the wrist camera's depth and pose (``mindvla demos add-depth --wrist``) add its pre-contact frames (the
end effector within ``WRIST_NEAR_M``, before ``NEAR_M``): wrist points within ``WRIST_GROW_M`` of the agentview
cloud and above the table plane, the robot's own body masked by its kinematics ("rgbd-fusion+wrist").
The unseen back of an object a hand can hold (cloud at most ``MIRROR_MAX_M`` wide on the table) is completed by
symmetry (``mirror_points``, after Bohg et al. 2011): the cloud reflected through the vertical axis of the circle
fitted to its table projection, reflected points that the image shows as free space dropped ("+mirror"). Chosen
on LIBERO-Goal demos (22 reconstructions: bowls and bottles 1-8 mm better, cabinets and the stove worse by up
to 5 mm, hence the width rule), checked on LIBERO-10 (38: 31 better, none worse). Such an object standing on
the table (its lowest point within ``SUPPORT_MAX_M`` of the table plane) reaches down to it: its lowest ring of
points is projected onto the plane (``support_points``, "+support"), what the camera never sees where the object
meets the table.

SAM 3D Objects (image-to-3D) is not available here (no weights, no network); it is not implemented.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from mindvla.errors import UserError
from mindvla.supervision.candidates import is_object_name
from mindvla.supervision.canonical import canonical_frame
from mindvla.supervision.rank import lexical_similarity

NEAR_M = 0.12
MAX_FUSION_FRAMES = 8
STILL_M = 0.03  # a pre-contact frame whose candidate position is this far from the last one's is left out (m)
WRIST_NEAR_M = 0.35  # the wrist camera's frames count once the end effector is this close to the candidate (m)
WRIST_GROW_M = 0.015  # a wrist point joins the cloud within this distance of the agentview's points (m)
WRIST_ABOVE_TABLE_M = 0.004  # and this far above the fitted table plane (m)
MIRROR_MAX_M = 0.15  # clouds wider than this (m, on the table) are fixtures: not mirrored
MIRROR_FREE_M = 0.01  # a mirrored point this much nearer the camera than the observed depth lies in free space (m)
SUPPORT_MAX_M = 0.06  # m: a hand-sized cloud whose lowest point is this close above the table stands on it
SUPPORT_RING_M = 0.02  # m: ... and its points this close above its lowest are projected down onto the table
METHODS = ("sim-mesh", "rgbd-fusion")


class ReconstructError(UserError):
    """The target geometry cannot be built from this demo; names the file and what is missing."""


@dataclass
class TargetMesh:
    vertices: np.ndarray  # [V, 3]
    faces: np.ndarray  # [F, 3]
    colors: np.ndarray  # [V, 3] uint8
    method: str
    to_world: np.ndarray = field(default_factory=lambda: np.eye(4))
    points: np.ndarray | None = None  # the fused cloud (rgbd-fusion), world frame

    def trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, vertex_colors=self.colors, process=False)

    def geometry_hash(self) -> str:
        """Hash of the canonicalised geometry and colours: equal objects in different poses share it."""

        fr = canonical_frame(self.vertices, self.faces)
        v = np.round(fr.apply(self.vertices), 3)
        order = np.lexsort(v.T[::-1])
        h = hashlib.sha256()
        h.update(v[order].astype(np.float32).tobytes())
        h.update(np.asarray(self.colors)[order].astype(np.uint8).tobytes())
        h.update(self.method.encode())
        return h.hexdigest()[:16]


# ---------------------------------------------------------------------------- mujoco geoms → triangles
def _primitive(gtype: int, size: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    import mujoco
    import trimesh

    T = mujoco.mjtGeom
    if gtype == T.mjGEOM_BOX:
        m = trimesh.creation.box(extents=2 * size[:3])
    elif gtype == T.mjGEOM_SPHERE:
        m = trimesh.creation.icosphere(subdivisions=2, radius=size[0])
    elif gtype == T.mjGEOM_ELLIPSOID:
        m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        m.vertices *= size[:3]
    elif gtype == T.mjGEOM_CYLINDER:
        m = trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=24)
    elif gtype == T.mjGEOM_CAPSULE:
        m = trimesh.creation.capsule(radius=size[0], height=2 * size[1], count=[12, 12])
    else:
        return None
    return np.asarray(m.vertices), np.asarray(m.faces)


def _texture_rgb(model: Any, tex: int) -> np.ndarray | None:
    """[H, W, 3] uint8 of a 2D texture (None for cube/skybox textures)."""
    if int(model.tex_type[tex]) != 0:
        return None
    h, w, c = int(model.tex_height[tex]), int(model.tex_width[tex]), int(model.tex_nchannel[tex])
    a = int(model.tex_adr[tex])
    data = np.asarray(model.tex_data[a:a + h * w * c]).reshape(h, w, c)
    return data[..., :3] if c >= 3 else np.repeat(data[..., :1], 3, -1)


def geoms_to_mesh(model: Any, data: Any, geoms: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World-frame vertices [V,3], faces [F,3], colours [V,3] uint8 of the given geoms (current state)."""
    import mujoco

    vs, fs, cs = [], [], []
    n = 0
    for g in geoms:
        gtype = int(model.geom_type[g])
        rgba = np.asarray(model.geom_rgba[g][:3], float)
        mat = int(model.geom_matid[g])
        tex = -1
        if mat >= 0:
            if np.allclose(model.geom_rgba[g], (0.5, 0.5, 0.5, 1.0)):  # an explicit geom rgba wins
                rgba = np.asarray(model.mat_rgba[mat][:3], float)
            tid = np.atleast_1d(model.mat_texid[mat])
            tex = int(tid[int(mujoco.mjtTextureRole.mjTEXROLE_RGB)] if tid.size > 1 else tid[0])
        if gtype == mujoco.mjtGeom.mjGEOM_MESH:
            mid = int(model.geom_dataid[g])
            va, vn = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
            fa, fn = int(model.mesh_faceadr[mid]), int(model.mesh_facenum[mid])
            v = np.asarray(model.mesh_vert[va:va + vn], float)
            f = np.asarray(model.mesh_face[fa:fa + fn], np.int64)
            img = _texture_rgb(model, tex) if tex >= 0 else None
            ta = int(model.mesh_texcoordadr[mid])
            if img is not None and ta >= 0:
                # split vertices per face corner so each corner gets its own texture coordinate
                uv_idx = np.asarray(model.mesh_facetexcoord[fa:fa + fn], np.int64)
                uv = np.asarray(model.mesh_texcoord[ta:ta + int(model.mesh_texcoordnum[mid])], float)[uv_idx.ravel()]
                h, w = img.shape[:2]
                px = np.clip((uv[:, 0] % 1.0) * (w - 1), 0, w - 1).astype(int)
                py = np.clip((1 - uv[:, 1] % 1.0) * (h - 1), 0, h - 1).astype(int)
                col = img[py, px].astype(float) * rgba
                v = v[f.ravel()]
                f = np.arange(len(v)).reshape(-1, 3)
            else:
                base = rgba * (255.0 if img is None else img.reshape(-1, 3).mean(0))
                col = np.repeat(base[None], len(v), 0)
        else:
            prim = _primitive(gtype, np.asarray(model.geom_size[g]))
            if prim is None:
                continue
            v, f = prim
            base = rgba * (255.0 if tex < 0 or _texture_rgb(model, tex) is None
                           else _texture_rgb(model, tex).reshape(-1, 3).mean(0))
            col = np.repeat(base[None], len(v), 0)
        R = np.asarray(data.geom_xmat[g]).reshape(3, 3)
        vs.append(v @ R.T + np.asarray(data.geom_xpos[g]))
        fs.append(f + n)
        cs.append(np.clip(col, 0, 255).astype(np.uint8))
        n += len(v)
    if not vs:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.uint8)
    return np.concatenate(vs), np.concatenate(fs), np.concatenate(cs)


def _visual_first(model: Any, geoms: list[int]) -> list[int]:
    import mujoco

    geoms = [g for g in geoms if int(model.geom_type[g]) != mujoco.mjtGeom.mjGEOM_PLANE]
    visual = [g for g in geoms if model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0]
    return visual or geoms


def _body_pose(data: Any, body: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(data.xmat[body]).reshape(3, 3)
    T[:3, 3] = data.xpos[body]
    return T


def _in_body_frame(v: np.ndarray, T: np.ndarray) -> np.ndarray:
    return (v - T[:3, 3]) @ T[:3, :3]


# ---------------------------------------------------------------------------- scene rebuild
class SceneModels:
    """Rebuilt scene models, one per (suite, task), shared by every demo and target of that task."""

    def __init__(self) -> None:
        self._envs: dict[tuple[str, str], Any] = {}

    def env(self, path: Any, env_args: dict, bddl: str | None) -> Any:
        suite, task = env_args.get("suite"), env_args.get("task")
        if not suite or not task:
            suite, task = _official_libero_task(path, env_args, bddl)
        key = (suite, task)
        if key not in self._envs:
            from mindvla.sims.suites import SUITES

            if suite not in SUITES:
                raise ReconstructError(f"{path}: sim-mesh cannot rebuild suite {suite!r} (use --reconstruct "
                                       "rgbd-fusion)")
            self._envs[key] = SUITES[suite].make_env(task, cameras=False)
        return self._envs[key]

    def close(self) -> None:
        for e in self._envs.values():
            e.close()
        self._envs.clear()


def _official_libero_task(path: Any, env_args: dict, bddl: str | None) -> tuple[str, str]:
    """(suite, task) of an official LIBERO file from its BDDL file name."""
    kw = env_args.get("env_kwargs", {}) if isinstance(env_args.get("env_kwargs"), dict) else {}
    name = kw.get("bddl_file_name") or env_args.get("bddl_file") or ""
    stem = os.path.splitext(os.path.basename(str(name)))[0]
    if stem:
        from mindvla.sims.libero import SUITES, task_names

        for suite in SUITES:
            if stem in task_names(suite):
                return suite, stem
    raise ReconstructError(f"{path}: data.env_args has no 'suite'/'task' and no known BDDL file name; "
                           "cannot rebuild the scene for sim-mesh (use --reconstruct rgbd-fusion)")


def _set_state(env: Any, state: np.ndarray, layout: dict | None = None) -> tuple[Any, Any]:
    """Put the rebuilt env in a recorded flat state (its world bodies first where ``layout`` puts them:
    ``mindvla.sims.replay.load_state``); returns (mj model, mj data)."""
    from mindvla.sims.replay import load_state

    load_state(env, state, layout)
    if hasattr(env, "sim"):  # LIBERO
        return env.sim.model._model, env.sim.data._data
    return env.model, env.data  # metaworld


def instance_geoms(env: Any, name: str) -> tuple[list[int], int]:
    """Geom ids and root body id of the instance called ``name`` in a rebuilt env."""
    if hasattr(env, "env") and hasattr(env.env, "model") and hasattr(env.env.model, "geom_ids_to_instances"):
        m = env.sim.model._model
        gi = dict(env.env.model.geom_ids_to_instances)
        geoms = [g for g, n in gi.items() if n == name]
        body = int(env.env.obj_body_id[name]) if name in getattr(env.env, "obj_body_id", {}) else (
            int(m.geom_bodyid[geoms[0]]) if geoms else 0)
        if not geoms:  # arena bodies (named by body)
            import mujoco

            geoms = [g for g in range(m.ngeom)
                     if mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.geom_bodyid[g])) == name]
        return geoms, body
    m = env.model
    try:
        root = m.body(name).id
    except KeyError:
        return [], 0
    geoms = [g for g in range(m.ngeom) if int(m.body_rootid[m.geom_bodyid[g]]) == root]
    return geoms, root


def scene_instances(env: Any) -> list[str]:
    """Object instance names of a rebuilt env (robot, table and arena excluded)."""

    if hasattr(env, "env") and hasattr(env.env, "model") and hasattr(env.env.model, "geom_ids_to_instances"):
        names = list(dict.fromkeys(env.env.model.geom_ids_to_instances.values()))
    else:
        names = list(getattr(env, "instance_names", {}).values())
    return [n for n in names if is_object_name(n)]


def match_scene_instance(scenes: SceneModels, path: Any, env_args: dict, bddl: str | None, phrase: str) -> str:
    """The rebuilt scene's instance whose name best matches ``phrase`` (for SAM 3 candidates, which have no
    simulator name; identical distractors share their mesh, so the choice among them does not matter)."""

    names = scene_instances(scenes.env(path, env_args, bddl))
    if not names:
        raise ReconstructError(f"{path}: the rebuilt scene has no object instances")
    scores = [lexical_similarity(phrase, n) for n in names]
    if max(scores) <= 0:
        raise ReconstructError(f"{path}: no instance of the rebuilt scene matches {phrase!r} "
                               f"({', '.join(names)}); use --reconstruct rgbd-fusion")
    return names[int(np.argmax(scores))]


def demo_layout(scenes: SceneModels, f: Any, demo: str) -> dict | None:
    """The scene layout of demo ``demo`` of DemoFile ``f`` (``mindvla.sims.replay.recorded_layout``)."""
    from mindvla.sims.replay import recorded_layout

    return recorded_layout(f.demo_attrs(demo), scenes.env(f.path, f.env_args, f.bddl))


def sim_mesh(scenes: SceneModels, path: Any, env_args: dict, bddl: str | None, state: np.ndarray,
             name: str, layout: dict | None = None) -> TargetMesh:
    """The instance ``name``'s geoms in recorded state ``state`` (the world bodies where ``layout`` puts them:
    ``demo_layout``), in its root-body frame."""
    env = scenes.env(path, env_args, bddl)
    model, data = _set_state(env, state, layout)
    geoms, body = instance_geoms(env, name)
    geoms = _visual_first(model, geoms)
    if not geoms:
        raise ReconstructError(f"{path}: instance {name!r} has no geoms in the rebuilt scene")
    v, f, c = geoms_to_mesh(model, data, geoms)
    if len(f) == 0:
        raise ReconstructError(f"{path}: instance {name!r} has no triangle geoms")
    T = _body_pose(data, body)
    return TargetMesh(_in_body_frame(v, T), f, c, "sim-mesh", T)


# ---------------------------------------------------------------------------- rgbd fusion
def _ee_distance(view: Any, cand: Any) -> tuple[np.ndarray, int]:
    """Per key frame, the end effector's distance to the candidate (m; inf without positions), and the first key
    frame where it comes within ``NEAR_M`` (the number of frames where it never does)."""
    F = len(view.frames)
    if view.ee is None or not cand.world:
        return np.full(F, np.inf), F
    d = np.linalg.norm(view.ee[view.frames] - cand.position, axis=1)
    near = np.nonzero((d < NEAR_M) & cand.valid)[0]
    return d, int(near[0]) if len(near) else F


def fusion_frames(view: Any, cand: Any) -> list[int]:
    """Key frames before the end effector first comes near the candidate (at most MAX_FUSION_FRAMES)."""
    F = len(view.frames)
    _, stop = _ee_distance(view, cand)
    keep = [k for k in range(max(stop, 1)) if cand.masks[k].sum() >= 4]
    if cand.world and len(keep) >= 2:  # before contact the object stands still: a frame whose mask sits elsewhere
        pos = np.asarray(cand.position)  # is a track that followed another object there (an identity switch)
        ok = [k for k in keep if cand.valid[k]]
        if ok:  # the anchor: the last frame before contact, next to the interaction that identified the object
            ref = pos[ok[-1]]
            keep = [k for k in keep if not cand.valid[k] or np.linalg.norm(pos[k] - ref) <= STILL_M] or keep
    if not keep:
        keep = [int(np.argmax(cand.masks.reshape(F, -1).sum(1)))]
    idx = np.unique(np.linspace(0, len(keep) - 1, min(MAX_FUSION_FRAMES, len(keep))).round().astype(int))
    return [keep[i] for i in idx]


def mirror_points(view: Any, P: np.ndarray, frame: int) -> np.ndarray:
    """Symmetric completion of a one-sided cloud ``P`` [N, 3] (world, z up): the points reflected
    through the vertical axis at the centre of the circle fitted to their table projection (least squares),
    kept only where the camera's depth of key frame ``frame`` does not show free space in front of them (a
    reflected point nearer to the camera than the observed surface by ``MIRROR_FREE_M`` contradicts the image).
    Bohg et al. 2011 ("Mind the gap") complete unseen backs the same way, with a mirror plane."""
    xy = P[:, :2]
    A = np.column_stack([2 * xy, np.ones(len(xy))])
    centroid = xy.mean(0)
    try:
        sol, *_ = np.linalg.lstsq(A, (xy ** 2).sum(1), rcond=None)
        c = sol[:2]
    except np.linalg.LinAlgError:
        c = centroid
    radius = float(np.linalg.norm(xy - centroid, axis=1).max())
    if not np.isfinite(c).all() or np.linalg.norm(c - centroid) > radius:  # a straight edge fits no circle
        c = centroid
    Q = P.copy()
    Q[:, :2] = 2 * c - xy
    R, t = view.T_world[:3, :3], view.T_world[:3, 3]
    cam = Q @ R.T + t
    z = cam[:, 2]
    H, W = view.depth[frame].shape
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.floor(view.K[0, 0] * cam[:, 0] / z + view.K[0, 2]).astype(np.int64)
        v = np.floor(view.K[1, 1] * cam[:, 1] / z + view.K[1, 2]).astype(np.int64)
    inside = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    seen = np.zeros(len(Q))
    seen[inside] = view.depth[frame][v[inside], u[inside]]
    free = inside & (seen > 0) & (z < seen - MIRROR_FREE_M)
    return Q[~free]


def support_points(view: Any, P: np.ndarray) -> np.ndarray:
    """The table under a cloud that stands on it: the points of ``P`` [N, 3] (world) within ``SUPPORT_RING_M`` of
    its lowest, projected onto the table plane (RANSAC over the first frame's depth, the robot excluded), when that
    lowest point is within ``SUPPORT_MAX_M`` of the table (an object resting on it; the camera never sees where it
    touches: the lowest pixels of its sides are hidden by the object itself or cut by the clustering's height)."""
    from mindvla.supervision.objects3d import table_plane

    try:
        plane = table_plane(view.depth[0], None if view.robot is None else view.robot[0], view.K, view.T_world)
    except ValueError:
        return np.zeros((0, 3))
    h = plane.height(P)
    if not len(P) or h.min() > SUPPORT_MAX_M or h.min() < -SUPPORT_MAX_M:
        return np.zeros((0, 3))
    Q = P[h <= h.min() + SUPPORT_RING_M].copy()
    Q[:, 2] = plane.a * Q[:, 0] + plane.b * Q[:, 1] + plane.c
    return Q


def rgbd_fusion(view: Any, cand: Any, voxel: float = 0.005, wrist: bool = True, mirror: bool = True,
                support: bool = True) -> TargetMesh:
    """Convex hull of the candidate's fused, pre-contact, world-frame point cloud (see module docstring); with
    ``wrist`` and a wrist depth in the demo, its pre-contact wrist points near the cloud join it."""
    import cv2
    import trimesh

    for key, val in (("agentview_depth", view.depth), ("camera_K", view.K), ("camera_T_world", view.T_world)):
        if val is None:
            where = "obs" if key == "agentview_depth" else "data.env_args"
            raise ReconstructError(f"{view.path}: {where} has no '{key}' (rgbd-fusion needs depth and camera "
                                   "matrices)")
    pts, cols = [], []
    frames = fusion_frames(view, cand)
    for k in frames:
        m = cv2.erode(cand.masks[k].astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        if m.sum() < 8:
            m = cand.masks[k]
        p = view.world_points(k, m)
        ys, xs = np.nonzero(m)
        ok = view.depth[k][ys, xs] > 0
        pts.append(p)
        cols.append(view.rgb[k][ys[ok], xs[ok]])
    P = np.concatenate(pts) if pts else np.zeros((0, 3))
    C = np.concatenate(cols) if cols else np.zeros((0, 3), np.uint8)
    if len(P) < 4:
        raise ReconstructError(f"{view.path}: {cand.name} has too few depth pixels to fuse ({len(P)})")
    _, keep = np.unique(np.floor(P / voxel).astype(np.int64), axis=0, return_index=True)
    P, C = P[keep], C[keep]
    d = np.linalg.norm(P - np.median(P, 0), axis=1)
    ok = d <= 3 * max(np.median(d), 1e-4)
    P, C = P[ok], C[ok]
    method = "rgbd-fusion"
    if mirror and np.ptp(P[:, :2], axis=0).max() <= MIRROR_MAX_M:  # what a hand holds, not a cabinet or a stove
        Q = mirror_points(view, P, frames[0])
        if len(Q):
            _, nn = cKDTree(P).query(Q)
            P, C = np.concatenate([P, Q]), np.concatenate([C, C[nn]])
            method = "rgbd-fusion+mirror"
    if wrist and view.wrist_depth is not None:
        Pw, Cw = wrist_points(view, cand, P)
        if len(Pw):
            P, C = np.concatenate([P, Pw]), np.concatenate([C, Cw])
            _, keep = np.unique(np.floor(P / voxel).astype(np.int64), axis=0, return_index=True)
            P, C = P[keep], C[keep]
            method += "+wrist"
    if support and np.ptp(P[:, :2], axis=0).max() <= MIRROR_MAX_M:  # not a fixture (a stove: its base is no ring)
        Q = support_points(view, P)
        if len(Q):
            _, nn = cKDTree(P).query(Q)
            P, C = np.concatenate([P, Q]), np.concatenate([C, C[nn]])
            method += "+support"
    try:
        hull = trimesh.convex.convex_hull(P)
    except Exception as e:  # noqa: BLE001 - qhull fails on degenerate (planar) clouds
        jitter = np.random.default_rng(0).normal(0, voxel * 0.2, P.shape)
        try:
            hull = trimesh.convex.convex_hull(P + jitter)
        except Exception:  # noqa: BLE001
            raise ReconstructError(f"{view.path}: {cand.name}: cannot mesh the fused cloud ({e})") from None
    _, nn = cKDTree(P).query(hull.vertices)
    return TargetMesh(np.asarray(hull.vertices), np.asarray(hull.faces), C[nn].astype(np.uint8), method,
                      np.eye(4), points=P)


def wrist_frames(view: Any, cand: Any) -> list[int]:
    """Key frames before contact in which the end effector is within ``WRIST_NEAR_M`` of the candidate (at most
    ``MAX_FUSION_FRAMES``, the latest ones: the closest views)."""
    if view.ee is None or not cand.world or view.wrist_depth is None:
        return []
    d, stop = _ee_distance(view, cand)
    keep = [k for k in range(stop) if cand.valid[k] and d[k] < WRIST_NEAR_M]
    return keep[-MAX_FUSION_FRAMES:]


def wrist_points(view: Any, cand: Any, seed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points [N, 3] and colours of the wrist camera's pre-contact frames (``wrist_frames``) that lie within
    ``WRIST_GROW_M`` of the agentview's fused cloud ``seed`` and above the table: the sides and top the static
    camera does not see (no segmentation in the wrist view; the robot's own body is masked by its kinematics)."""
    from mindvla.supervision.objects3d import back_project, fit_table

    frames = wrist_frames(view, cand)
    if not frames or len(seed) < 4 or view.wrist_K is None or view.wrist_T_world is None:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    tree = cKDTree(seed)
    try:
        table = back_project(view.depth[0], view.K, view.T_world).reshape(-1, 3)
        plane = fit_table(table[np.isfinite(table).all(1)])
    except ValueError:
        plane = None
    pts, cols = [], []
    for k in frames:
        p = back_project(view.wrist_depth[k], view.wrist_K, view.wrist_T_world[k])
        ok = np.isfinite(p).all(-1)
        if view.wrist_robot is not None:
            ok &= ~view.wrist_robot[k]
        q = p[ok]
        keep = tree.query(q, distance_upper_bound=WRIST_GROW_M)[0] < WRIST_GROW_M
        if plane is not None:
            keep &= plane.height(q) > WRIST_ABOVE_TABLE_M
        pts.append(q[keep])
        if view.wrist_rgb is not None:
            cols.append(view.wrist_rgb[k][ok][keep])
        else:
            cols.append(np.full((int(keep.sum()), 3), 128, np.uint8))
    return np.concatenate(pts), np.concatenate(cols).astype(np.uint8)
