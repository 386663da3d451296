"""Offscreen MuJoCo rendering: GL backend check, fast settings, RGB / depth / segmentation, camera matrices.

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when ``mujoco`` is first imported; importing this
module sets ``MUJOCO_GL=egl`` if it is unset. ``check_gl()`` opens a 1x1 context and, when that fails,
raises one line naming the variable (and, probed in a subprocess, which backend would work instead).

Camera conventions of ``CameraRenderer`` (images upright: row 0 at the top)::

    K             [3, 3]  pinhole intrinsics in pixels, principal point at (W/2, H/2)
    T_world       [4, 4]  world -> camera, OpenCV frame (x right, y down, z forward), metres
    pixel (u, v)  = K @ (T_world @ [p, 1])[:3] / z   for a world point p
    depth         [H, W]  float32 z-depth along the optical axis in metres (0 where nothing was hit)
    seg           [H, W]  int32 instance id per pixel: ``model.body_rootid`` of the geom's body (-1 background)

``flip=True`` (metaworld's corner cameras, mounted upside down) rotates the image 180 degrees; the
returned K / T_world describe the rotated (upright) image, so back-projection stays consistent.
"""

from __future__ import annotations

import os
import subprocess
import sys
from functools import lru_cache

import numpy as np

from mindvla.errors import UserError

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402  (after MUJOCO_GL is set)

GL_BACKENDS = ("egl", "osmesa")
_GL_TO_CV = np.diag([1.0, -1.0, -1.0])  # OpenGL camera (y up, looks -z) -> OpenCV (y down, looks +z)
_ROT180 = np.diag([-1.0, -1.0, 1.0])  # image rotated 180 degrees about the optical axis


class GLBackendError(UserError):
    """No offscreen OpenGL backend works; the message names MUJOCO_GL."""


def _probe_backend(backend: str) -> bool:
    """Whether ``MUJOCO_GL=backend`` can open an offscreen context (in a fresh subprocess)."""
    code = ("import mujoco; r = mujoco.Renderer(mujoco.MjModel.from_xml_string('<mujoco/>'), 8, 8); "
            "r.render(); r.close()")
    env = {**os.environ, "MUJOCO_GL": backend}
    env.pop("PYOPENGL_PLATFORM", None)
    try:
        r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return r.returncode == 0


@lru_cache(maxsize=1)
def check_gl() -> str:
    """Render one tiny offscreen frame with the current ``MUJOCO_GL``; returns the backend name.

    Raises GLBackendError (one line) naming MUJOCO_GL and the backends that do work, if any.
    """
    backend = os.environ.get("MUJOCO_GL", "")
    try:
        r = mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 8, 8)
        r.render()
        r.close()
        return backend
    except Exception as e:  # noqa: BLE001 - any GL failure means the same thing to the user
        err = str(e).splitlines()[0] if str(e) else type(e).__name__
        others = [b for b in GL_BACKENDS if b != backend and _probe_backend(b)]
        hint = (f"MUJOCO_GL={others[0]} works here, rerun with it" if others else
                "neither MUJOCO_GL=egl (EGL/GPU driver, libEGL) nor MUJOCO_GL=osmesa (libOSMesa) works; "
                "install one of them")
        raise GLBackendError(f"offscreen rendering failed with MUJOCO_GL={backend or '(unset)'} ({err}); "
                             f"{hint}") from None


def fast_render_settings(model: mujoco.MjModel) -> None:
    """Model-side speed settings that do not change the task: no anti-aliasing, no shadows."""
    model.vis.quality.offsamples = 0
    model.light_castshadow[:] = 0


def camera_intrinsics(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """[3, 3] pinhole K of a MuJoCo camera with vertical field of view ``fovy_deg``."""
    f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])


def camera_extrinsics(data: mujoco.MjData, cam_id: int, flip: bool = False) -> np.ndarray:
    """[4, 4] world -> camera (OpenCV frame) of camera ``cam_id`` in the current state."""
    R_wc = data.cam_xmat[cam_id].reshape(3, 3) @ _GL_TO_CV  # columns: camera axes in world (OpenCV)
    if flip:
        R_wc = R_wc @ _ROT180
    T = np.eye(4)
    T[:3, :3] = R_wc.T
    T[:3, 3] = -R_wc.T @ data.cam_xpos[cam_id]
    return T


class CameraRenderer:
    """One ``mujoco.Renderer`` per env, shared by its cameras; fast settings applied.

    ``flip_cameras``: names of cameras whose images are rotated 180 degrees to come out upright.
    ``hidden_groups``: geom groups not drawn (robosuite hides its collision geoms, group 0).
    ``render_model``: a ``mindvla.sims.lod.RenderModel`` (decimated visual meshes) to draw instead of
    ``model``; the physics state is copied into it before each frame.
    Depth and segmentation passes draw no sites: a transparent site adds nothing to the RGB image but writes
    the depth buffer (robosuite's invisible grip-site cylinder, a 15-pixel line of depth under the open
    gripper at 64²), which no RGB-D sensor would see.
    ``cull``: leave out of each frame the geoms whose bounding sphere lies wholly outside the camera's view
    frustum (no shadows or reflections are drawn, so such a geom adds no pixel: the images are the same bit for
    bit, tested; the wrist camera sees well under half the scene). MuJoCo culls nothing before the GPU, and on
    a software GL every geom sent costs vertex work.
    """

    def __init__(self, model: mujoco.MjModel, height: int, width: int, flip_cameras: tuple[str, ...] = (),
                 hidden_groups: tuple[int, ...] = (), render_model: object | None = None, cull: bool = True):
        check_gl()
        self.render_model = render_model
        drawn = render_model.model if render_model is not None else model
        for m in {id(model): model, id(drawn): drawn}.values():
            fast_render_settings(m)
            m.vis.global_.offwidth = max(m.vis.global_.offwidth, width)
            m.vis.global_.offheight = max(m.vis.global_.offheight, height)
        self.model, self.height, self.width = model, height, width
        self.flip_cameras = set(flip_cameras)
        self._r = mujoco.Renderer(drawn, height, width)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
            self._r.scene.flags[flag] = False
        self._opt = mujoco.MjvOption()
        for g in hidden_groups:
            self._opt.geomgroup[g] = 0
        self._sensor_opt = mujoco.MjvOption()  # depth / segmentation: the same geoms, no sites
        self._sensor_opt.geomgroup[:] = self._opt.geomgroup
        self._sensor_opt.sitegroup[:] = 0
        self._mode = "rgb"
        # culled geoms move for one scene update to a geom group no geom uses, hidden in both options
        spare = sorted(set(range(mujoco.mjNGROUP)) - set(np.unique(drawn.geom_group).tolist()))
        self.cull = cull  # may be switched off later (a benchmark's "before" leg)
        self._cull_group = spare[-1] if cull and spare else None
        if self._cull_group is not None:
            self._opt.geomgroup[self._cull_group] = self._sensor_opt.geomgroup[self._cull_group] = 0
            self._cull_setup(drawn)

    def _cull_setup(self, m: mujoco.MjModel) -> None:
        """What culling needs of the drawn model that does not change while it runs."""
        G = mujoco.mjtGeom
        t = m.geom_type
        kinds = (G.mjGEOM_SPHERE, G.mjGEOM_CAPSULE, G.mjGEOM_ELLIPSOID, G.mjGEOM_CYLINDER, G.mjGEOM_BOX)
        self._meshes = np.flatnonzero((t == G.mjGEOM_MESH) & (m.geom_rbound > 0))
        self._prims = [np.flatnonzero(t == k) for k in kinds]  # a primitive's bound comes from its size now
        self._cullable = np.concatenate([self._meshes, *self._prims])  # planes, lines etc. are always drawn
        self._mesh_rbound = m.geom_rbound[self._meshes].copy()
        self._cams: dict[str, int] = {}
        self._plain_cam = ~(m.cam_orthographic.astype(bool) | np.any(m.cam_sensorsize != 0, axis=1))

    def _outside(self, m: mujoco.MjModel, d: mujoco.MjData, camera: str) -> np.ndarray:
        """Indices of the geoms whose bounding sphere lies wholly outside the camera's frustum."""
        cid = self._cams.get(camera)
        if cid is None:
            cid = self._cams[camera] = m.camera(camera).id
        if not self._plain_cam[cid]:
            return self._cullable[:0]  # a camera not described by its fovy alone: draw everything
        size = m.geom_size
        sph, cap, ell, cyl, box = self._prims
        # an occluder is resized after compiling, so a primitive's bound is taken from its size now
        r = np.concatenate([self._mesh_rbound, size[sph, 0], size[cap, 0] + size[cap, 1], size[ell].max(1),
                            np.hypot(size[cyl, 0], size[cyl, 1]), np.sqrt((size[box] ** 2).sum(1))])
        p = (d.geom_xpos[self._cullable] - d.cam_xpos[cid]) @ d.cam_xmat[cid].reshape(3, 3)  # looks along -z
        z = -p[:, 2]
        ty = np.tan(np.deg2rad(m.cam_fovy[cid]) / 2)
        tx = ty * self.width / self.height
        vmap, extent = m.vis.map, m.stat.extent
        out = (z + r < vmap.znear * extent) | (z - r > vmap.zfar * extent)
        out |= np.abs(p[:, 0]) - z * tx > r * np.sqrt(1.0 + tx * tx)  # side planes: |x| cos a - z sin a > r
        out |= np.abs(p[:, 1]) - z * ty > r * np.sqrt(1.0 + ty * ty)
        return self._cullable[out]

    def _set_mode(self, mode: str) -> None:
        if mode == self._mode:
            return
        self._r.disable_depth_rendering()
        self._r.disable_segmentation_rendering()
        if mode == "depth":
            self._r.enable_depth_rendering()
        elif mode == "seg":
            self._r.enable_segmentation_rendering()
        self._mode = mode

    def _render(self, data: mujoco.MjData, camera: str, mode: str) -> np.ndarray:
        self._set_mode(mode)
        if self.render_model is not None:
            data = self.render_model.sync(self.model, data)
        option = self._opt if mode == "rgb" else self._sensor_opt
        if self._cull_group is None or not self.cull:
            self._r.update_scene(data, camera=camera, scene_option=option)
        else:
            groups = self._r.model.geom_group
            outside = self._outside(self._r.model, data, camera)
            kept = groups[outside]  # fancy indexing: a copy
            groups[outside] = self._cull_group
            try:
                self._r.update_scene(data, camera=camera, scene_option=option)
            finally:
                groups[outside] = kept
        img = self._r.render()
        if camera in self.flip_cameras:
            img = img[::-1, ::-1]
        return np.ascontiguousarray(img)

    def rgb(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """[H, W, 3] uint8, upright."""
        return self._render(data, camera, "rgb")

    def depth(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """[H, W] float32 metric z-depth, upright."""
        return self._render(data, camera, "depth").astype(np.float32)

    def geom_ids(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """[H, W] int32 geom id per pixel (-1 where no geom), upright."""
        raw = self._render(data, camera, "seg")
        ids = raw[..., 0].astype(np.int32)
        ids[raw[..., 1] != int(mujoco.mjtObj.mjOBJ_GEOM)] = -1
        return ids

    def depth_and_geom_ids(self, data: mujoco.MjData, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """``depth`` and ``geom_ids`` of one frame from one pass: the segmentation pass's own depth buffer, read
        as ``mujoco.Renderer`` reads a depth pass (which renders with the same segment flags), so both equal
        the two separate passes bit for bit (tested). ``mujoco.Renderer`` reads one buffer per render, hence
        the read by hand."""
        ids = self.geom_ids(data, camera)
        r = self._r
        raw = np.empty((self.height, self.width), np.float32)
        mujoco.mjr_readPixels(None, raw, r._rect, r._mjr_context)
        extent = r._model.stat.extent
        znear = np.float32(r._model.vis.map.znear * extent)
        zfar = np.float32(r._model.vis.map.zfar * extent)
        c = np.float32(-0.5) * (-(zfar + znear) / (zfar - znear)) - np.float32(0.5)
        d = np.float32(-0.5) * (-(np.float32(2) * zfar * znear) / (zfar - znear))
        depth = (d / (raw.astype(np.float64) + c)).astype(np.float32)[::-1]
        if camera in self.flip_cameras:
            depth = depth[::-1, ::-1]
        return np.ascontiguousarray(depth), ids

    def seg(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """[H, W] int32 instance id (root body id of the geom's body; -1 background), upright."""
        return self.instances(self.geom_ids(data, camera))

    def instances(self, g: np.ndarray) -> np.ndarray:
        """Geom ids [H, W] (``geom_ids``) -> instance ids as ``seg`` gives them."""
        lut = self.model.body_rootid[self.model.geom_bodyid]
        return np.where(g >= 0, lut[np.maximum(g, 0)], -1).astype(np.int32)

    def K(self, camera: str) -> np.ndarray:
        cam = self.model.camera(camera)
        return camera_intrinsics(float(self.model.cam_fovy[cam.id]), self.height, self.width)

    def T_world(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        return camera_extrinsics(data, self.model.camera(camera).id, flip=camera in self.flip_cameras)

    def close(self) -> None:
        self._r.close()


def project(K: np.ndarray, T_world: np.ndarray, points: np.ndarray) -> np.ndarray:
    """World points [N, 3] -> pixel coordinates [N, 2] (u = column, v = row) and depth [N]."""
    p = (T_world[:3, :3] @ np.asarray(points, float).T).T + T_world[:3, 3]
    uv = (K @ p.T).T
    return np.concatenate([uv[:, :2] / uv[:, 2:3], p[:, 2:3]], axis=1)
