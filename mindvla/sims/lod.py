"""Low-poly visual meshes for low-resolution cameras: a render-only copy of the model.

A software-rendered LIBERO frame costs ~40 ms whatever its size: the scene's visual meshes carry
~240k triangles (a 42k-triangle bowl covers ~60 pixels of a 64² agentview). ``RenderModel`` compiles
the same MJCF a second time with every *visual-only* mesh (used by no geom that collides or sits in
group 0) replaced by a decimated copy of at most ``max_faces`` triangles, and renders from its own
``MjData`` whose pose is copied from the physics state before each frame. Physics never sees it: the
simulated trajectory is bit-for-bit the one of full meshes; only pixels change (measured by
``benchmarks/libero_speed.py``). ``meshes="full"`` (``mindvla demos --meshes full``) is one flag away.

Decimation: quadric edge collapse (``fast_simplification``) on the welded vertices of the compiled mesh;
each new triangle takes texture coordinates and normals from the original triangle nearest its centroid
(barycentric, per corner), so textured objects keep their texture. Decimated meshes are OBJ files cached
under ``$MINDVLA_CACHE/meshes`` (default ``~/.cache/mindvla/meshes``), keyed by the mesh data.
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from mindvla.sims.base import SimError
from mindvla.sims.render import mujoco  # MUJOCO_GL is set before mujoco is imported

DEFAULT_FACES = 500  # triangles per visual mesh for cameras up to 128²: pixel error in benchmarks/libero_speed.py
LOD_VERSION = 1  # bump when the decimation changes (cache key)
_MESH = int(mujoco.mjtGeom.mjGEOM_MESH)


def parse_meshes(meshes: str) -> int | None:
    """``"full"`` -> None, ``"lod-500"`` -> 500; SimError otherwise."""
    if meshes == "full":
        return None
    m = re.fullmatch(r"lod-(\d+)", str(meshes))
    if not m or int(m.group(1)) < 4:
        raise SimError(f"meshes must be 'full' or 'lod-N' (N >= 4 triangles per visual mesh), got {meshes!r}")
    return int(m.group(1))


def default_meshes(image_size: int) -> str:
    """``lod-DEFAULT_FACES`` for cameras up to 128², full meshes above (where the error was not measured)."""
    return meshes_label(DEFAULT_FACES) if image_size <= 128 else "full"


def meshes_label(max_faces: int | None) -> str:
    return "full" if max_faces is None else f"lod-{int(max_faces)}"


def with_legacy_render(render: dict[str, Any], suite: str | None) -> dict[str, Any]:
    """Render settings of a demo file, completed for LIBERO files recorded before the render-only model
    (no ``meshes`` key): those were drawn with full meshes and collision geoms, and evaluation draws the same."""
    from mindvla.sims.suites import SUITES

    spec = SUITES.get(suite or "")  # an imported dataset may name no simulated suite ("lerobot")
    if spec is not None and "meshes" not in render:
        render = {**render, "meshes": "full", **({"collision_geoms": True} if spec.is_libero else {})}
    return render


def cache_dir() -> Path:
    d = Path(os.environ.get("MINDVLA_CACHE", Path.home() / ".cache" / "mindvla")) / "meshes"
    d.mkdir(parents=True, exist_ok=True)
    return d


def visual_only_meshes(model: mujoco.MjModel, colliders: bool = False) -> np.ndarray:
    """[nmesh] bool: meshes used only by geoms that never collide and are not in group 0 (``colliders``: also
    those of colliding geoms outside group 0, drawn too; the render-only model never collides)."""
    ok = np.zeros(model.nmesh, bool)
    mesh_geoms = np.flatnonzero(model.geom_type == _MESH)
    ok[np.unique(model.geom_dataid[mesh_geoms])] = True
    for g in mesh_geoms:
        collides = bool(model.geom_contype[g] or model.geom_conaffinity[g]) and not colliders
        if collides or model.geom_group[g] == 0:
            ok[model.geom_dataid[g]] = False
    return ok


def _quat_mat(q: np.ndarray) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, float))
    return m.reshape(3, 3)


def _corner_barycentric(tri: np.ndarray, p: np.ndarray) -> np.ndarray:
    """[n, 3] barycentric coordinates of points p [n, 3] in the planes of triangles tri [n, 3, 3]."""
    a = tri[:, 0]
    v0, v1, v2 = tri[:, 1] - a, tri[:, 2] - a, p - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = d00 * d11 - d01 * d01
    den[den == 0] = 1.0
    b1 = (d11 * d20 - d01 * d21) / den
    b2 = (d00 * d21 - d01 * d20) / den
    return np.stack([1 - b1 - b2, b1, b2], 1)


def simplified_obj(model: mujoco.MjModel, mesh_id: int, max_faces: int) -> str:
    """OBJ text of compiled mesh ``mesh_id`` decimated to at most ``max_faces`` triangles, in the mesh
    file's frame (the compiler's centring undone) with per-corner normals and texture coordinates."""
    import fast_simplification
    from scipy.spatial import cKDTree

    i = mesh_id
    va, vn = model.mesh_vertadr[i], model.mesh_vertnum[i]
    fa, fn = model.mesh_faceadr[i], model.mesh_facenum[i]
    R = _quat_mat(model.mesh_quat[i])
    V = model.mesh_vert[va:va + vn].astype(np.float64) @ R.T + model.mesh_pos[i]
    F = model.mesh_face[fa:fa + fn].astype(np.int64)
    N = model.mesh_normal[model.mesh_normaladr[i]:model.mesh_normaladr[i] + model.mesh_normalnum[i]] @ R.T
    FN = model.mesh_facenormal[fa:fa + fn]
    has_uv = model.mesh_texcoordnum[i] > 0
    if has_uv:
        ta = model.mesh_texcoordadr[i]
        UV = model.mesh_texcoord[ta:ta + model.mesh_texcoordnum[i]].astype(np.float64)
        FT = model.mesh_facetexcoord[fa:fa + fn]
    _, weld = np.unique(np.round(V, 7), axis=0, return_inverse=True)  # compiled meshes repeat vertices
    weld = weld.ravel()
    P = np.zeros((weld.max() + 1, 3))
    P[weld] = V
    T = weld[F]
    if fn > max_faces:
        P, T = fast_simplification.simplify(P.astype(np.float32), T.astype(np.int32), target_count=max_faces)
        P, T = P.astype(np.float64), T.astype(np.int64)
    if len(T) == 0:
        raise SimError(f"decimating mesh {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_MESH, i)} left no triangles")
    _, nearest = cKDTree(V[F].mean(1)).query(P[T].mean(1))
    src = V[F[nearest]]  # [n, 3, 3] the original triangle nearest each new one
    normals, uvs = [], []
    for k in range(3):
        b = _corner_barycentric(src, P[T[:, k]])
        n = sum(b[:, j:j + 1] * N[FN[nearest, j]] for j in range(3))
        normals.append(n / (np.linalg.norm(n, axis=1, keepdims=True) + 1e-12))
        if has_uv:
            uvs.append(sum(b[:, j:j + 1] * UV[FT[nearest, j]] for j in range(3)))
    lines = [f"v {x:.7g} {y:.7g} {z:.7g}" for x, y, z in P]
    lines += [f"vn {x:.6g} {y:.6g} {z:.6g}" for x, y, z in np.stack(normals, 1).reshape(-1, 3)]
    c = np.arange(3 * len(T)).reshape(-1, 3) + 1
    if has_uv:  # the OBJ reader flips v back
        lines += [f"vt {u:.6g} {1 - v:.6g}" for u, v in np.stack(uvs, 1).reshape(-1, 2)]
        lines += [f"f {a + 1}/{ca}/{ca} {b + 1}/{cb}/{cb} {d + 1}/{cd}/{cd}"
                  for (a, b, d), (ca, cb, cd) in zip(T, c)]
    else:
        lines += [f"f {a + 1}//{ca} {b + 1}//{cb} {d + 1}//{cd}" for (a, b, d), (ca, cb, cd) in zip(T, c)]
    return "\n".join(lines) + "\n"


def _mesh_key(model: mujoco.MjModel, i: int, max_faces: int) -> str:
    h = hashlib.sha1(f"v{LOD_VERSION}:{max_faces}".encode())
    fa, fn = model.mesh_faceadr[i], model.mesh_facenum[i]
    for arr in (model.mesh_vert[model.mesh_vertadr[i]:model.mesh_vertadr[i] + model.mesh_vertnum[i]],
                model.mesh_face[fa:fa + fn], model.mesh_pos[i], model.mesh_quat[i],
                model.mesh_texcoord[model.mesh_texcoordadr[i]:model.mesh_texcoordadr[i]
                                    + model.mesh_texcoordnum[i]] if model.mesh_texcoordnum[i] else np.zeros(0)):
        h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()[:20]


def simplified_xml(xml: str, model: mujoco.MjModel, max_faces: int) -> str:
    """``xml`` (what compiled ``model``) with each visual-only mesh's file replaced by a cached decimated OBJ."""
    visual = visual_only_meshes(model)

    def swap(match: re.Match) -> str:
        tag = match.group(0)
        name = re.search(r'\bname="([^"]+)"', tag)
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MESH, name.group(1)) if name else -1
        if i < 0 or not visual[i] or 'file="' not in tag:
            return tag
        path = _cached_obj(model, i, max_faces)
        tag = re.sub(r'\bfile="[^"]*"', f'file="{path}"', tag)
        return re.sub(r'\s(scale|refpos|refquat)="[^"]*"', "", tag)  # the OBJ is already in the file frame

    return re.sub(r"<mesh\s[^>]*/>", swap, xml)


def _cached_obj(model: mujoco.MjModel, i: int, max_faces: int) -> Path:
    """The decimated OBJ of mesh ``i`` in the cache, written (temporary name, then rename) if missing."""
    path = cache_dir() / f"{_mesh_key(model, i, max_faces)}.obj"
    if not path.exists():
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(simplified_obj(model, i, max_faces))
        tmp.replace(path)
    return path


def simplified_spec(spec: mujoco.MjSpec, model: mujoco.MjModel, max_faces: int,
                    colliders: bool = False) -> mujoco.MjSpec:
    """``spec`` (what compiled ``model``, edited in place) with each visual-only mesh's file (``colliders``: each
    drawn mesh's) replaced by a cached decimated OBJ in the file frame (models built from an ``MjSpec``)."""
    if len(spec.meshes) != model.nmesh:
        raise SimError(f"the spec has {len(spec.meshes)} meshes, the model {model.nmesh}")
    visual = visual_only_meshes(model, colliders)
    for i, mesh in enumerate(spec.meshes):  # spec order is compile order
        if visual[i] and mesh.file:
            mesh.file = str(_cached_obj(model, i, max_faces))
            mesh.scale, mesh.refpos, mesh.refquat = [1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]
    return spec


class RenderModel:
    """A render-only model with decimated visual meshes; ``sync`` copies the physics pose into it."""

    def __init__(self, xml: str | mujoco.MjSpec, model: mujoco.MjModel, max_faces: int,
                 sites_from_physics: bool = False, colliders: bool = False):
        """``xml``: the MJCF text that compiled ``model``, or the ``MjSpec`` that did (consumed).
        ``sites_from_physics``: draw sites where the physics data has them (metaworld writes its goal sites'
        positions into the data directly) rather than where the kinematics puts them. ``colliders``: decimate
        the drawn meshes of colliding geoms too (``MjSpec`` only; LIBERO keeps them, as its demos were drawn)."""
        self.sites_from_physics = sites_from_physics
        if isinstance(xml, mujoco.MjSpec):
            self.model = simplified_spec(xml, model, max_faces, colliders).compile()
        else:
            self.model = mujoco.MjModel.from_xml_string(simplified_xml(xml, model, max_faces))
        if (self.model.nbody, self.model.ngeom, self.model.nq, self.model.nmocap, self.model.ncam) != (
                model.nbody, model.ngeom, model.nq, model.nmocap, model.ncam):
            raise SimError("the render-only model does not match the physics model's structure")
        self.data = mujoco.MjData(self.model)
        self.max_faces = max_faces
        self._plain = np.flatnonzero(model.geom_type != _MESH)  # primitive geoms: their pose is not recentred

    def sync(self, model: mujoco.MjModel, data: mujoco.MjData) -> mujoco.MjData:
        """Copy what the physics side may have changed since compiling (fixture placements, hidden sites,
        an occluder's pose and size) and the state; compute the poses rendering needs."""
        m, d = self.model, self.data
        m.body_pos[:], m.body_quat[:] = model.body_pos, model.body_quat
        m.site_rgba[:], m.geom_rgba[:] = model.site_rgba, model.geom_rgba
        p = self._plain
        m.geom_pos[p], m.geom_quat[p], m.geom_size[p] = model.geom_pos[p], model.geom_quat[p], model.geom_size[p]
        m.cam_pos[:], m.cam_quat[:], m.cam_fovy[:] = model.cam_pos, model.cam_quat, model.cam_fovy
        m.light_pos[:], m.light_dir[:] = model.light_pos, model.light_dir
        d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = data.qpos, data.mocap_pos, data.mocap_quat
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_camlight(m, d)
        if self.sites_from_physics:
            d.site_xpos[:], d.site_xmat[:] = data.site_xpos, data.site_xmat
        return d
