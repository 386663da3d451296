"""The occlusion variant: a static box between the agentview camera and the instruction's target.

Generic over any MuJoCo model (metaworld here, LIBERO/robosuite in libero.py)::

    xml = inject_occluder(xml)                 # MJCF string, before compile (robosuite builds XML strings)
    add_occluder_spec(spec)                    # or on a mujoco.MjSpec (metaworld builds from files)
    occluder = Occluder.find(model)            # after compile
    result = place_occluder(model, data, occluder, "agentview", target_geom_ids, 0.25, render_geom_ids)
    result.fraction                            # measured hidden fraction of the target's pixels
    occluder_contact(model, data, occluder.geom_ids, arm_geom_ids)   # per step

The occluder is a body without joints carrying one box geom that is seen, never felt: it takes part in no
collision (contype = conaffinity = 0), so the arm, the objects and a drawer opening move through it as if
it were not there and the test measures what it is meant to, how a policy copes with a target it sees only
in part (a colliding box on the camera-target ray stood in front of every drawer: the scripted expert failed
3 of 3 occluded "open the middle drawer" episodes). Placement, at each reset: the box faces the camera, sits
``distance`` metres in front of the target on the camera-target ray, is sized to cover the whole target,
and is slid sideways and up in the image plane (bisection, 30 degrees off the horizontal so that
its edge crosses the pixel grid diagonally) until the hidden fraction of the target's pixels,
measured from the segmentation, is within ``tol`` of the request. Hidden fraction = 1 - (target pixels
visible with the box) / (target pixels visible without it). When it is not used it is parked far away.
``occluder_contact`` reports whether an arm geom overlaps the box (MuJoCo's signed geom distance < 0): the
arm passing through where a real occluder would stand, recorded per episode, never an end of it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import mujoco
import numpy as np

from mindvla.errors import UserError

OCCLUDER_BODY = "mindvla_occluder"
OCCLUDER_GEOM = "mindvla_occluder_box"
OCCLUDER_RGBA = (0.45, 0.45, 0.5, 1.0)
PARKED = (0.0, 0.0, 50.0)  # where the box waits when it is not placed
_INIT_HALF = (0.05, 0.05, 0.01)  # compile-time half sizes; placement resizes the box
SLIDE_ANGLE = 30.0  # degrees between the slide direction and the image's horizontal


class OcclusionError(UserError):
    """The requested occlusion cannot be produced (target not visible, fraction not reachable)."""


@dataclass
class OcclusionResult:
    requested: float  # requested hidden fraction F
    fraction: float  # measured hidden fraction in the initial state
    target_pixels: int  # target pixels visible without the occluder
    position: list[float]  # box centre (world)
    half_size: list[float]  # box half sizes

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Occluder:
    body_id: int
    geom_ids: np.ndarray  # [G] the box geom(s)

    @staticmethod
    def find(model: mujoco.MjModel, name: str = OCCLUDER_BODY) -> Occluder:
        try:
            b = model.body(name).id
        except KeyError:
            raise OcclusionError(f"model has no occluder body '{name}' (inject it before compiling)") from None
        return Occluder(b, np.flatnonzero(model.geom_bodyid == b))


def occluder_xml(name: str = OCCLUDER_BODY) -> str:
    """The MJCF ``<body>`` element of the occluder (child of ``<worldbody>``)."""
    hx, hy, hz = _INIT_HALF
    r, g, b, a = OCCLUDER_RGBA
    px, py, pz = PARKED
    return (f'<body name="{name}" pos="{px} {py} {pz}">'
            f'<geom name="{OCCLUDER_GEOM}" type="box" size="{hx} {hy} {hz}" rgba="{r} {g} {b} {a}" '
            f'contype="0" conaffinity="0" group="1"/></body>')


def inject_occluder(xml: str, name: str = OCCLUDER_BODY) -> str:
    """Add the occluder body to an MJCF string (before the last ``</worldbody>``)."""
    i = xml.rfind("</worldbody>")
    if i < 0:
        raise OcclusionError("MJCF has no </worldbody>; cannot add the occluder")
    return xml[:i] + occluder_xml(name) + xml[i:]


def add_occluder_spec(spec: mujoco.MjSpec, name: str = OCCLUDER_BODY) -> None:
    """Add the occluder body to a ``mujoco.MjSpec`` (before ``spec.compile()``)."""
    body = spec.worldbody.add_body(name=name, pos=list(PARKED))
    body.add_geom(name=OCCLUDER_GEOM, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(_INIT_HALF),
                  rgba=list(OCCLUDER_RGBA), contype=0, conaffinity=0, group=1)


def _look_quat(forward: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) of a frame whose z axis is ``forward`` and x axis ``right``."""
    z = forward / np.linalg.norm(forward)
    x = right - z * (right @ z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z], axis=1)
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, R.ravel())
    return q


def _set_box(model: mujoco.MjModel, data: mujoco.MjData, occ: Occluder, pos: Any, quat: Any = None,
             half: Any = None) -> None:
    model.body_pos[occ.body_id] = pos
    if quat is not None:
        model.body_quat[occ.body_id] = quat
    if half is not None:
        for g in occ.geom_ids:
            model.geom_size[g] = half
            model.geom_rbound[g] = float(np.linalg.norm(half))
            model.geom_aabb[g] = [0.0, 0.0, 0.0, *half]
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)


def park_occluder(model: mujoco.MjModel, data: mujoco.MjData, occ: Occluder) -> None:
    """Move the box out of sight and reach."""
    _set_box(model, data, occ, PARKED)


def _target_extent(model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre [3] and bounding radius of a set of geoms (from their bounding spheres)."""
    pos = data.geom_xpos[geoms]
    rb = model.geom_rbound[geoms]
    lo, hi = (pos - rb[:, None]).min(0), (pos + rb[:, None]).max(0)
    centre = (lo + hi) / 2
    radius = float(np.max(np.linalg.norm(pos - centre, axis=1) + rb))
    return centre, radius


def target_pixels(render_geom_ids: Callable[[], np.ndarray], target_geoms: np.ndarray) -> int:
    return int(np.isin(render_geom_ids(), target_geoms).sum())


def place_occluder(model: mujoco.MjModel, data: mujoco.MjData, occ: Occluder, camera: str,
                   target_geoms: np.ndarray, fraction: float, renderer: Any, distance: float = 0.2,
                   tol: float = 0.05, iters: int = 24) -> OcclusionResult:
    """Place the box so that ``fraction`` ± ``tol`` of the target's ``camera`` pixels are hidden.

    ``renderer``: an object with ``geom_ids(data, camera) -> [H, W]`` geom ids (render.CameraRenderer), or
    a callable ``f() -> [H, W]`` geom ids rendered from ``camera`` in the current state (upright or not:
    only pixel counts matter). Changes ``model.body_pos/quat`` and the box size; the simulation state
    (qpos, qvel) is untouched. Raises OcclusionError when the target is not visible.
    """
    target_geoms = np.asarray(target_geoms, int)
    render = renderer if callable(renderer) else (lambda: renderer.geom_ids(data, camera))
    park_occluder(model, data, occ)
    mask = np.isin(render(), target_geoms)
    n0 = int(mask.sum())
    if n0 == 0:
        raise OcclusionError(f"the target is not visible from camera '{camera}'; cannot occlude it")
    cam = model.camera(camera).id
    p_cam = data.cam_xpos[cam].copy()
    cam_xmat = data.cam_xmat[cam].reshape(3, 3)
    # Slide direction: the camera's right axis turned by SLIDE_ANGLE towards its up axis, so the box's
    # leading edge crosses the pixel grid diagonally and uncovers the target about one pixel at a time.
    a = np.deg2rad(SLIDE_ANGLE)
    cam_right = np.cos(a) * cam_xmat[:, 0] + np.sin(a) * cam_xmat[:, 1]
    centre, _ = _target_extent(model, data, target_geoms)
    ray = centre - p_cam
    d_t = float(np.linalg.norm(ray))
    fwd = ray / d_t
    distance = min(distance, 0.5 * d_t)
    d_o = d_t - distance
    # The target's silhouette, in metres at the occluder's distance, from its pixel bounding box.
    rows, cols = np.nonzero(mask)
    focal = 0.5 * mask.shape[0] / np.tan(np.deg2rad(float(model.cam_fovy[cam])) / 2)
    m_per_px = d_o / focal
    extent = (max(np.ptp(rows), np.ptp(cols)) + 1) * m_per_px
    half_face = 0.6 * extent + 2 * m_per_px  # covers the silhouette with a margin
    half = np.array([half_face, half_face, 0.01])
    quat = _look_quat(fwd, cam_right)
    base = p_cam + fwd * d_o
    right = cam_right - fwd * (cam_right @ fwd)
    right /= np.linalg.norm(right)
    # Hidden fraction goes from ~1 (t = 0, box centred on the ray) to 0 (t = t_max, box beside the target).
    t_lo, t_hi = 0.0, half_face + extent + 2 * m_per_px

    def hidden(t: float) -> float:
        _set_box(model, data, occ, base + right * t, quat, half)
        return 1.0 - target_pixels(render, target_geoms) / n0

    best_t, best_f = t_lo, hidden(t_lo)
    for _ in range(iters):
        if abs(best_f - fraction) <= tol / 4:  # well inside the tolerance
            break
        t = 0.5 * (t_lo + t_hi)
        f = hidden(t)
        if abs(f - fraction) < abs(best_f - fraction):
            best_t, best_f = t, f
        if f > fraction:
            t_lo = t
        else:
            t_hi = t
    f = hidden(best_t)
    return OcclusionResult(requested=float(fraction), fraction=float(f), target_pixels=n0,
                           position=(base + right * best_t).tolist(), half_size=half.tolist())


def occluder_contact(model: mujoco.MjModel, data: mujoco.MjData, occluder_geoms: np.ndarray,
                     arm_geoms: np.ndarray) -> bool:
    """Whether any arm geom overlaps an occluder geom (signed distance < 0; the box collides with nothing, so
    contacts never name it). Bounding spheres first: most steps no arm geom is near the box."""
    fromto = np.zeros(6)
    for o in occluder_geoms:
        near = np.linalg.norm(data.geom_xpos[arm_geoms] - data.geom_xpos[o], axis=1) \
            <= model.geom_rbound[arm_geoms] + model.geom_rbound[o]
        for g in np.asarray(arm_geoms)[near]:
            if mujoco.mj_geomDistance(model, data, int(o), int(g), 0.0, fromto) < 0:
                return True
    return False
