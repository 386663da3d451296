"""Privileged geometry of a LiberoEnv the expert plans from: object boxes, sites, joints, gripper frame."""

from __future__ import annotations

from typing import Any

import numpy as np


class Scene:
    """Privileged geometry of a LiberoEnv: object boxes, sites, joints, gripper frame."""

    def __init__(self, env: Any):
        import mujoco

        self.env, self.mj = env, mujoco
        self.m = env.sim.model._model
        self.d = env.sim.data._data
        self.robot = env.env.robots[0]
        m = self.m
        self._geoms: dict[int, list[int]] = {}
        collide = (m.geom_contype != 0) | (m.geom_conaffinity != 0)
        for g in np.nonzero(collide)[0]:
            self._geoms.setdefault(int(m.geom_bodyid[g]), []).append(int(g))

    # frames
    def eef(self) -> np.ndarray:
        return np.array(self.d.site_xpos[self.robot.eef_site_id])

    def eef_R(self) -> np.ndarray:
        return np.array(self.d.site_xmat[self.robot.eef_site_id]).reshape(3, 3)

    def finger_axis(self) -> np.ndarray:
        """World direction from the left to the right finger (the closing axis)."""
        lf = self.d.xpos[self.m.body("gripper0_leftfinger").id]
        rf = self.d.xpos[self.m.body("gripper0_rightfinger").id]
        v = rf - lf
        return v / max(np.linalg.norm(v), 1e-9)

    def gripper_width(self) -> float:
        q = self.d.qpos[self.robot._ref_gripper_joint_pos_indexes]
        return float(abs(q[0]) + abs(q[1]))

    # bodies / geoms
    def body(self, name: str) -> int:
        return int(self.env.env.obj_body_id[name])

    def subtree(self, body: int) -> list[int]:
        m = self.m
        out, stack = [], [body]
        while stack:
            b = stack.pop()
            out.append(b)
            stack.extend(int(c) for c in np.nonzero(m.body_parentid == b)[0] if c != b and c != 0)
        return out

    def geoms(self, body: int, subtree: bool = True) -> list[int]:
        bodies = self.subtree(body) if subtree else [body]
        return [g for b in bodies for g in self._geoms.get(b, [])]

    def box(self, geoms: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """World AABB (lo, hi) of geoms."""
        m, d = self.m, self.d
        corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
        pts = []
        for g in geoms:
            c, h = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
            R = d.geom_xmat[g].reshape(3, 3)
            pts.append(d.geom_xpos[g] + (c + corners * h) @ R.T)
        p = np.concatenate(pts) if pts else np.zeros((1, 3))
        return p.min(0), p.max(0)

    def obj_box(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        return self.box(self.geoms(self.body(name)))

    def local_extent(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Object axes in world [3, 3] (columns) and half extents along them (body frame AABB)."""
        b = self.body(name)
        R = self.d.xmat[b].reshape(3, 3)
        p0 = self.d.xpos[b]
        corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
        pts = []
        for g in self.geoms(b):
            c, h = self.m.geom_aabb[g, :3], self.m.geom_aabb[g, 3:]
            Rg = self.d.geom_xmat[g].reshape(3, 3)
            pts.append((self.d.geom_xpos[g] + (c + corners * h) @ Rg.T - p0) @ R)
        p = np.concatenate(pts)
        return R, (p.max(0) - p.min(0)) / 2

    def site(self, name: str) -> tuple[np.ndarray, np.ndarray, int]:
        s = self.m.site(name)
        return np.array(self.d.site_xpos[s.id]), np.array(self.m.site_size[s.id]), int(self.m.site_bodyid[s.id])

    def is_site(self, name: str) -> bool:
        return name in self.env.env.object_sites_dict

    def joint_of(self, body: int) -> int | None:
        """First hinge/slide joint on the body or its ancestors below the object root."""
        m = self.m
        b = body
        while b > 0:
            for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
                if m.jnt_type[j] in (2, 3):  # slide, hinge
                    return j
            if m.body_parentid[b] == 0:
                break
            b = int(m.body_parentid[b])
        return None

    def pred(self, *p: str) -> bool:
        return self.env.eval_predicate(list(p))

    def top_z_near(self, xy: np.ndarray, radius: float, exclude: set[int]) -> float:
        """Highest collision-geom top within ``radius`` of xy (obstacles), ignoring bodies in exclude."""
        z = 0.0
        m, _d = self.m, self.d
        for b, gs in self._geoms.items():
            root = int(m.body_rootid[b])
            if root in exclude:
                continue
            name = self.mj.mj_id2name(m, self.mj.mjtObj.mjOBJ_BODY, root) or ""
            if name.startswith(("robot", "gripper", "mount")) or name in ("world", "table", "floor"):
                continue
            for g in gs:
                if m.geom_type[g] == self.mj.mjtGeom.mjGEOM_PLANE:
                    continue
                lo, hi = self.box([g])
                if np.all(xy >= lo[:2] - radius) and np.all(xy <= hi[:2] + radius):
                    z = max(z, float(hi[2]))
        return z
