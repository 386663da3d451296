"""Scripted LIBERO experts driven by each task's BDDL goal, using privileged simulator state.

``LiberoExpert(env)`` turns the goal predicates of ``env`` (a ``LiberoEnv``) into primitives, in the
goal's order: ``(On|In obj target)`` -> [open the drawer if target is a closed drawer] pick(obj) +
place(obj, target) (push(obj, region) for plates on table regions); ``(Open|Close drawer_region |
microwave)`` -> pull/push the drawer handle or door; ``(Turnon|Turnoff stove)`` -> grasp the knob and
twist. Each primitive is a waypoint controller on OSC_POSE deltas (approach above, descend, grasp,
lift, move, lower, release, retreat) with the grasp yaw taken from the object's geometry; waypoints
and actions get seeded noise so demos differ. Feedback comes from the simulator (object poses, joint
states, predicates), never from images.

``expert_table`` measures success per task with cameras off and writes the Markdown table committed
as ``results/experts_libero.md`` (``python -m mindvla.sims.experts --help``).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

POS_SCALE = 0.05  # metres per unit OSC position action (controller output_max)
ROT_SCALE = 0.5  # radians per unit OSC rotation action
OPEN, CLOSE = -1.0, 1.0
SETTLE_STEPS = 30  # steps to wait after the plan for the goal to hold (objects settling) before giving up


@dataclass
class ExpertConfig:
    pos_noise: float = 0.004  # std (m) of waypoint jitter
    act_noise: float = 0.03  # std of action noise (action units)
    max_speed: float = 0.8  # cap of the position action per step (x 5 cm)
    hover: float = 0.10  # approach height above the grasp point (m)
    carry_clear: float = 0.06  # clearance of the held object above obstacles while carrying (m)


def _rz(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotvec(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector of rotation matrix R."""
    return Rotation.from_matrix(R).as_rotvec()


def _proj_max(lo: np.ndarray, hi: np.ndarray, u: np.ndarray) -> float:
    """Largest projection on direction u of a point of the box [lo, hi]."""
    return float(np.sum(np.maximum(lo * u, hi * u)))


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


class LiberoExpert:
    """BDDL-goal-driven scripted expert: ``reset(obs)`` then ``act(obs) -> [7]`` each step."""

    def __init__(self, env: Any, seed: int = 0, config: ExpertConfig | None = None):
        self.env = env
        self.cfg = config or ExpertConfig()
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.done = False
        self.failed = False
        self.stage = ""
        self._gen: Iterator[np.ndarray] | None = None
        self.push_plates = True  # plates to table regions are pushed (picking by the low rim slips)

    # -- episode -----------------------------------------------------------------------------
    def reset(self, obs: dict[str, Any] | None = None, seed: int | None = None) -> None:
        if seed is not None:
            self.seed = seed
        self.rng = np.random.default_rng(self.seed)
        self.seed += 1  # the next episode differs unless reseeded
        self.s = Scene(self.env)
        self.R0 = self.s.eef_R()  # top-down gripper orientation at the start
        self.c0 = self.R0.T @ self.s.finger_axis()  # closing axis in the gripper frame
        self.grip = OPEN
        self.done = self.failed = False
        self._idle = 0
        self._gen = self._plan()

    def act(self, obs: dict[str, Any] | None = None) -> np.ndarray:
        if self._gen is None:
            self.reset(obs)
        try:
            return next(self._gen)
        except StopIteration:
            self.done = True  # plan finished: hold still; give up if the goal does not hold after SETTLE
            self._idle += 1
            if self._idle > SETTLE_STEPS and not self.env.success():
                self.failed = True
            return self._hold()

    def _hold(self) -> np.ndarray:
        a = np.zeros(7)
        a[6] = self.grip
        return a

    # -- planning ----------------------------------------------------------------------------
    def _plan(self) -> Iterator[np.ndarray]:
        for _ in range(5):  # let objects settle
            yield self._hold()
        for pred in self._ordered_goal():
            kind, args = pred[0].lower(), pred[1:]
            self.stage = " ".join(pred)
            if kind in ("on", "in"):
                obj, target = args
                if self.s.pred(kind, obj, target):
                    continue
                if self._is_drawer(target) and not self.s.pred("open", target):
                    if self._under_drawer(obj, target):  # the open drawer would cover obj: move it aside first
                        yield from self.stash(obj, target)
                    yield from self.open_(target)
                if self._is_door(target) and not self.s.pred("open", self._door_of(target)):
                    yield from self.open_(self._door_of(target))
                if self.push_plates and "plate" in obj and self.s.is_site(target) and "table" in target:
                    yield from self.push(obj, target)
                elif self._is_door(target):  # into a microwave: through its front opening, hand kept outside
                    ok = yield from self.insert(obj, target)
                    if not ok and not self.s.pred(kind, obj, target):
                        yield from self.insert(obj, target)  # one retry
                else:
                    ok = yield from self.pick(obj)
                    if not ok:
                        ok = yield from self.pick(obj)  # one retry
                    yield from self.place(obj, target)
            elif kind == "open":
                if not self.s.pred("open", args[0]):
                    yield from self.open_(args[0])
            elif kind == "close":
                if not self.s.pred("close", args[0]):
                    yield from self.close_(args[0])
            elif kind == "turnon":
                if not self.s.pred("turnon", args[0]):
                    yield from self.turn(args[0], on=True)
            elif kind == "turnoff":
                if not self.s.pred("turnoff", args[0]):
                    yield from self.turn(args[0], on=False)
            else:
                self.failed = True
                return
        self.stage = "done"

    def _ordered_goal(self) -> list[list[str]]:
        """Goal predicates in execution order: a drawer / door is closed after putting things into it."""
        goal = [list(p) for p in self.env.goal]

        def into(p: list[str], c: list[str]) -> bool:
            return len(p) == 3 and p[0].lower() in ("in", "on") and p[2].startswith(c[1])

        late = [c for c in goal if c[0].lower() == "close" and any(into(p, c) for p in goal)]
        out = [p for p in goal if p not in late]
        for c in late:
            last = max(i for i, p in enumerate(out) if into(p, c))
            out.insert(last + 1, c)
        return out

    def _is_drawer(self, name: str) -> bool:
        if not self.s.is_site(name):
            return False
        _, _, b = self.s.site(name)
        j = self.s.joint_of(b)
        return j is not None and self.s.m.jnt_type[j] == 2 and self.s.m.jnt_bodyid[j] == b

    def _door_of(self, region: str) -> str:
        return region.split("_heating_region")[0].split("_contain_region")[0]

    def _is_door(self, region: str) -> bool:
        return "microwave" in region and region != self._door_of(region)

    # -- low-level control ---------------------------------------------------------------------
    def _R_yaw(self, yaw: float) -> np.ndarray:
        return _rz(yaw) @ self.R0

    def _frame_with(self, closing: np.ndarray, approach: np.ndarray) -> np.ndarray:
        """Gripper orientation whose closing axis is ``closing`` and approach (fingers) ``approach``."""
        a0 = self.R0.T @ np.array([0, 0, -1.0])  # approach axis in the gripper frame (points down at start)
        c0 = self.c0 - a0 * (self.c0 @ a0)
        c0 /= np.linalg.norm(c0)
        b0 = np.cross(a0, c0)
        cw = closing / np.linalg.norm(closing)
        aw = approach - cw * (approach @ cw)
        aw /= np.linalg.norm(aw)
        bw = np.cross(aw, cw)
        return np.stack([cw, aw, bw], 1) @ np.stack([c0, a0, b0], 1).T

    def yaw_for_axis(self, axis: np.ndarray) -> float:
        """Yaw (about world z) that aligns the closing axis with horizontal ``axis`` (mod pi, smallest)."""
        c = self.R0 @ self.c0
        a0 = np.arctan2(c[1], c[0])
        a1 = np.arctan2(axis[1], axis[0])
        y = (a1 - a0 + np.pi / 2) % np.pi - np.pi / 2
        return float(y)

    def _action(self, target: np.ndarray, R_des: np.ndarray, grip: float, speed: float | None = None) -> np.ndarray:
        s = self.s
        dp = (target - s.eef()) / POS_SCALE
        vmax = self.cfg.max_speed if speed is None else speed
        n = np.linalg.norm(dp)
        if n > vmax:
            dp = dp / n * vmax
        dr = _rotvec(R_des @ s.eef_R().T) / ROT_SCALE
        dr = np.clip(dr, -0.6, 0.6)
        a = np.concatenate([dp, dr, [grip]])
        a[:6] += self.rng.normal(0, self.cfg.act_noise, 6) * (n > 0.3)
        return np.clip(a, -1, 1)

    def move(self, target: np.ndarray, yaw: float | np.ndarray, tol: float = 0.008, max_steps: int = 80,
             speed: float | None = None, until: Any = None) -> Iterator[np.ndarray]:
        """Go to ``target`` with gripper yaw ``yaw`` (top-down) or orientation matrix ``yaw`` [3, 3]."""
        R = yaw if isinstance(yaw, np.ndarray) else self._R_yaw(yaw)
        for _ in range(max_steps):
            if until is not None and until():
                return
            err = np.linalg.norm(target - self.s.eef())
            ang = np.linalg.norm(_rotvec(R @ self.s.eef_R().T))
            if err < tol and ang < 0.08:
                return
            yield self._action(target, R, self.grip, speed)

    def gripper(self, value: float, steps: int = 12) -> Iterator[np.ndarray]:
        self.grip = value
        hold = self.s.eef().copy()
        R = self.s.eef_R()
        for _ in range(steps):
            a = self._action(hold, R, value)
            a[3:6] = 0
            yield a

    def jitter(self, scale: float = 1.0) -> np.ndarray:
        return self.rng.normal(0, self.cfg.pos_noise * scale, 3)

    # -- primitives ----------------------------------------------------------------------------
    def _grasp_pose(self, obj: str) -> tuple[np.ndarray, float]:
        """Grasp point (world) and yaw for a top-down grasp of obj."""
        s = self.s
        lo, hi = s.obj_box(obj)
        center = (lo + hi) / 2
        R, half = s.local_extent(obj)
        size = hi - lo
        if "moka" in obj:
            return self._handle_grasp(obj)
        wide = min(size[0], size[1]) > 0.075  # wider than the open gripper: grasp the rim / wall
        if wide and any(k in obj for k in ("bowl", "mug", "basket", "pot", "ramekin", "cup", "plate")):
            eef_xy = s.eef()[:2]
            r_dir = np.append(eef_xy - center[:2], 0)  # rim point on the robot side
            r_dir /= max(np.linalg.norm(r_dir), 1e-9)
            radius = min(size[0], size[1]) / 2
            p = center + r_dir * (radius - 0.012)
            p[2] = hi[2] - 0.025 if size[2] > 0.04 else lo[2] + 0.014  # flat (plate): pinch the low rim
            return p, self.yaw_for_axis(r_dir)
        # close across the shorter horizontal side of the object's own box
        axes = [R[:, 0], R[:, 1], R[:, 2]]
        horiz = [(half[i], axes[i]) for i in range(3) if abs(axes[i][2]) < 0.7]
        short = min(horiz, key=lambda t: t[0])[1] if horiz else np.array([1.0, 0, 0])
        p = center.copy()
        h = size[2]
        p[2] = hi[2] - min(0.035, max(0.5 * h, 0.01)) if h > 0.05 else lo[2] + 0.5 * h
        return p, self.yaw_for_axis(short)

    def _handle_grasp(self, obj: str) -> tuple[np.ndarray, float]:
        """Grasp point and yaw on the handle of a pot: the parts off the body that stick out furthest."""
        s = self.s
        R, _ = s.local_extent(obj)
        lo, hi = s.obj_box(obj)
        parts = [(g, *s.box([g])) for g in s.geoms(s.body(obj))]
        body = [(g, a, b) for g, a, b in parts if a[2] < lo[2] + 0.01]  # geoms standing on the table
        horiz = [R[:, i] for i in range(3) if abs(R[2, i]) < 0.7]
        best = None
        for ax in horiz:
            ax = ax / np.linalg.norm(ax)
            bmax = max(_proj_max(a, b, ax) for _, a, b in body)
            bmin = -max(_proj_max(a, b, -ax) for _, a, b in body)
            for sgn, edge in ((1.0, bmax), (-1.0, -bmin)):
                out = [(a, b) for _, a, b in parts if _proj_max(a, b, sgn * ax) > edge + 0.02 and a[2] > lo[2] + 0.01]
                if out:
                    reach = max(_proj_max(a, b, sgn * ax) for a, b in out) - edge
                    if best is None or reach > best[0]:
                        best = (reach, out, ax)
        if best is None:
            ctr = (lo + hi) / 2
            return ctr, self.yaw_for_axis(R[:, 0])
        _, out, ax = best
        hlo = np.min([a for a, _ in out], 0)
        hhi = np.max([b for _, b in out], 0)
        p = (hlo + hhi) / 2
        return p, self.yaw_for_axis(np.array([-ax[1], ax[0], 0.0]))

    def pick(self, obj: str) -> Iterator[np.ndarray]:
        s = self.s
        p, yaw = self._grasp_pose(obj)
        p = p + self.jitter() * np.array([1, 1, 0.3])
        yaw += self.rng.normal(0, 0.05)
        self.stage = f"pick {obj}"
        self.grip = OPEN
        above = p + np.array([0, 0, self.cfg.hover])
        above[2] = max(above[2], s.eef()[2] - 0.05 if s.eef()[2] < p[2] + 0.25 else p[2] + 0.1)
        yield from self.move(above, yaw, tol=0.015, max_steps=120)
        yield from self.move(p, yaw, tol=0.006, max_steps=60, speed=0.5)
        yield from self.gripper(CLOSE, 10)
        z0 = s.obj_box(obj)[0][2]
        up = p + np.array([0, 0, 0.12])
        yield from self.move(up, yaw, tol=0.02, max_steps=40, speed=0.6)
        lifted = s.obj_box(obj)[0][2] > z0 + 0.03
        if not lifted:
            yield from self.gripper(OPEN, 6)
        self._held_yaw = yaw
        return lifted

    def _target_spot(self, obj: str, target: str) -> tuple[np.ndarray, float]:
        """Where the held object's bottom centre should go (xy, support z)."""
        s = self.s
        if s.is_site(target):
            pos, size, body = s.site(target)
            xy = pos[:2].copy()
            if self._is_drawer(target):
                _, pull, _, _ = self._drawer_geometry(target)
                mouth = self._drawer_mouth(target)
                xy = xy + pull[:2] * (mouth - xy @ pull[:2])  # in the open part, not under the cabinet top
                return np.append(xy, 0), float(pos[2] - size[2] * 0.5)
            return np.append(xy, 0), float(pos[2])
        lo, hi = s.obj_box(target)
        return np.append((lo[:2] + hi[:2]) / 2, 0), float(hi[2])

    def place(self, obj: str, target: str, at: tuple[np.ndarray, float] | None = None) -> Iterator[np.ndarray]:
        """Carry the held obj over target (or the spot ``at`` = (xy, support z)), lower it and release."""
        s = self.s
        self.stage = f"place {obj} -> {target}"
        yaw = self._held_yaw
        spot, zs = at if at is not None else self._target_spot(obj, target)
        sharing = [p[1] for p in self.env.goal if p[0].lower() == "on" and p[2] == target]
        if at is None and len(sharing) > 1 and obj in sharing and s.is_site(target):
            # several objects on one region: side by side along the closing axis (the held object's narrow side)
            k = sharing.index(obj) - (len(sharing) - 1) / 2
            fa = s.finger_axis()
            spot = spot + np.append(fa[:2] / max(np.linalg.norm(fa[:2]), 1e-9), 0) * k * 0.09
        spot = spot + self.jitter(0.3 if self._is_drawer(target) or len(sharing) > 1 else 1.5) * np.array([1, 1, 0])
        lo, hi = s.obj_box(obj)
        ctr = (lo + hi) / 2
        off = s.eef() - np.array([ctr[0], ctr[1], lo[2]])  # eef relative to held object's bottom centre
        exclude = {int(s.m.body_rootid[s.body(obj)])}
        h_obj = hi[2] - lo[2]
        mid = (s.eef()[:2] + spot[:2] - off[:2]) / 2
        clear = max(s.top_z_near(spot[:2], 0.08, exclude), s.top_z_near(mid, 0.08, exclude), zs)
        carry_z = max(clear + self.cfg.carry_clear, zs + 0.05) + off[2]
        cur = s.eef()
        yield from self.move(np.array([cur[0], cur[1], max(carry_z, cur[2])]), yaw, tol=0.02, max_steps=40)
        dest = np.array([spot[0] + off[0], spot[1] + off[1], max(carry_z, cur[2])])
        yield from self.move(dest, yaw, tol=0.012, max_steps=120)
        low = np.array([dest[0], dest[1], zs + 0.015 + off[2]])
        if self._is_drawer(target):
            low[2] = zs + 0.03 + off[2]
        last_z, stuck = s.eef()[2], 0
        for a in self.move(low, yaw, tol=0.01, max_steps=60, speed=0.35):
            yield a
            z = s.eef()[2]
            stuck = stuck + 1 if abs(z - last_z) < 0.0008 else 0
            last_z = z
            if stuck >= 4 and h_obj > 0:
                break
        yield from self.gripper(OPEN, 10)
        yield from self.move(s.eef() + np.array([0, 0, 0.1]), yaw, tol=0.02, max_steps=30)

    def push(self, obj: str, target: str) -> Iterator[np.ndarray]:
        """Push obj across the table until it lies on target (a table region)."""
        s = self.s
        self.stage = f"push {obj} -> {target}"
        spot, _ = self._target_spot(obj, target)
        self.grip = CLOSE
        for _attempt in range(3):
            lo, hi = s.obj_box(obj)
            ctr = (lo + hi) / 2
            d = spot[:2] - ctr[:2]
            dist = np.linalg.norm(d)
            if s.pred("on", obj, target) or dist < 0.01:
                return
            if "plate" in obj:
                yield from self._drag(obj, target, spot)
                continue
            u = np.append(d / dist, 0)
            radius = max(hi[0] - lo[0], hi[1] - lo[1]) / 2
            yaw = self.yaw_for_axis(np.array([-u[1], u[0], 0]))
            lead = -(radius + 0.03)  # from behind the object
            start = np.append(ctr[:2] + u[:2] * lead, hi[2] + 0.08)
            low_z = lo[2] + 0.014
            yield from self.move(start + self.jitter(), yaw, tol=0.012, max_steps=100)
            start[2] = low_z
            yield from self.move(start, yaw, tol=0.01, max_steps=50, speed=0.4)
            end = np.append(spot[:2] + u[:2] * (lead + 0.01 * np.sign(lead)), start[2])
            yield from self.move(end, yaw, tol=0.008, max_steps=120, speed=0.3,
                                 until=lambda: s.pred("on", obj, target))
            yield from self.move(s.eef() - u * 0.03 + np.array([0, 0, 0.08]), yaw, tol=0.02, max_steps=30)

    def _drag(self, obj: str, target: str, spot: np.ndarray) -> Iterator[np.ndarray]:
        """Pinch a plate's leading rim and slide it over the table onto spot (pushed, fingertips ride over it)."""
        s = self.s
        lo, hi = s.obj_box(obj)
        ctr = (lo + hi) / 2
        d = spot[:2] - ctr[:2]
        u = np.append(d / max(np.linalg.norm(d), 1e-9), 0)
        radius = min(hi[0] - lo[0], hi[1] - lo[1]) / 2
        p = ctr + u * (radius - 0.012)
        p[2] = lo[2] + 0.014
        yaw = self.yaw_for_axis(u)
        self.grip = OPEN
        yield from self.move(p + np.array([0, 0, 0.08]) + self.jitter(), yaw, tol=0.012, max_steps=120)
        yield from self.move(p, yaw, tol=0.006, max_steps=60, speed=0.4)
        yield from self.gripper(CLOSE, 10)
        end = np.append(spot[:2] + u[:2] * (radius - 0.012), p[2] + 0.005)
        yield from self.move(end, yaw, tol=0.008, max_steps=120, speed=0.3, until=lambda: s.pred("on", obj, target))
        yield from self.gripper(OPEN, 8)
        yield from self.move(s.eef() + np.array([0, 0, 0.08]), yaw, tol=0.02, max_steps=30)

    def _drawer_parts(self, region: str) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray, float, float]:
        """Boxes of the drawer body's geoms, pull direction, qpos now and qpos when closed."""
        s = self.s
        _, _, body = s.site(region)
        j = s.joint_of(body)
        jb = int(s.m.jnt_bodyid[j])
        _, pull, _, _ = self._drawer_geometry(region)
        obj = s.env.env.get_object(self._fixture_of(region))
        closed = float(np.mean(obj.object_properties["articulation"]["default_close_ranges"]))
        q = float(s.d.qpos[s.m.jnt_qposadr[j]])
        return [s.box([g]) for g in s.geoms(jb, subtree=False)], pull, q, closed

    def _drawer_mouth(self, region: str) -> float:
        """Coordinate along the pull direction of the middle of the open part of the drawer (now)."""
        boxes, pull, q, closed = self._drawer_parts(region)
        ext = [_proj_max(lo, hi, pull) for lo, hi in boxes]
        far = max(ext)
        panel = max([e for e in ext if e < far - 0.012] or [far])  # drawer front panel (the handle sticks out)
        face = panel - abs(q - closed)  # the cabinet's face: the drawer front when closed
        return (face + panel - 0.01) / 2

    def _under_drawer(self, obj: str, region: str) -> bool:
        """Whether obj (with a hand's margin) lies where the drawer of region will be once pulled open."""
        boxes, pull, q, _ = self._drawer_parts(region)
        lo = np.min([b[0] for b in boxes], 0)[:2]
        hi = np.max([b[1] for b in boxes], 0)[:2]
        travel = pull[:2] * 0.16
        lo, hi = np.minimum(lo, lo + travel), np.maximum(hi, hi + travel)
        olo, ohi = self.s.obj_box(obj)
        m = 0.03
        return bool(np.all(olo[:2] < hi + m) and np.all(ohi[:2] > lo - m))

    def stash(self, obj: str, region: str) -> Iterator[np.ndarray]:
        """Move obj to a free table spot clear of the drawer of region (so the drawer can open)."""
        s = self.s
        olo, ohi = s.obj_box(obj)
        ctr = (olo + ohi) / 2
        r = max(ohi[0] - olo[0], ohi[1] - olo[1]) / 2
        boxes, pull, _, _ = self._drawer_parts(region)
        lo = np.min([b[0] for b in boxes], 0)[:2]
        hi = np.max([b[1] for b in boxes], 0)[:2]
        lo, hi = np.minimum(lo, lo + pull[:2] * 0.16), np.maximum(hi, hi + pull[:2] * 0.16)
        exclude = {int(s.m.body_rootid[s.body(obj)])}
        best = None
        for dx in np.arange(-0.25, 0.2501, 0.025):
            for dy in np.arange(-0.25, 0.2501, 0.025):
                c = ctr[:2] + np.array([dx, dy])
                gap = np.maximum(np.maximum(lo - c, c - hi), 0)  # distance to the drawer's swept box per axis
                if np.linalg.norm(gap) < r + 0.11 or c[0] < -0.35 or abs(c[1]) > 0.3:
                    continue
                if s.top_z_near(c, r + 0.03, exclude) > olo[2] + 0.01:
                    continue
                d = float(np.hypot(dx, dy)) + 0.3 * max(c[0] - ctr[0], 0)  # near; rather towards the robot
                if best is None or d < best[0]:
                    best = (d, c)
        if best is None:
            return
        ok = yield from self.pick(obj)
        if not ok:
            ok = yield from self.pick(obj)
        if ok:
            yield from self.place(obj, "table", at=(np.append(best[1], 0), float(olo[2])))

    def open_(self, name: str) -> Iterator[np.ndarray]:
        if "microwave" in name:
            yield from self._door(name, open_=True)
        else:
            yield from self._drawer(name, open_=True)

    def close_(self, name: str) -> Iterator[np.ndarray]:
        if "microwave" in name:
            yield from self._door(name, open_=False)
        else:
            yield from self._drawer(name, open_=False)

    def _drawer_geometry(self, region: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Handle centre, pull direction (unit, horizontal), handle half-length along its bar, face offset."""
        s = self.s
        _, _, body = s.site(region)
        j = s.joint_of(body)
        jb = int(s.m.jnt_bodyid[j])
        axis = s.d.xmat[jb].reshape(3, 3) @ s.m.jnt_axis[j]
        obj = s.env.env.get_object(self._fixture_of(region))
        rng = obj.object_properties["articulation"]["default_open_ranges"]
        sign = 1.0 if min(rng) >= 0 and max(rng) > 0 else -1.0  # open qpos sign
        pull = axis * sign
        pull[2] = 0
        pull /= np.linalg.norm(pull)
        geoms = s.geoms(jb, subtree=False)
        # handle: the geoms that stick out furthest along the pull direction
        lohi = [s.box([g]) for g in geoms]
        front = np.array([((lo + hi) / 2) @ pull for lo, hi in lohi])
        far = front.max()
        hs = [g for g, f in zip(geoms, front) if f > far - 0.012]
        lo, hi = s.box(hs)
        return (lo + hi) / 2, pull, (hi - lo), j

    def _drawer(self, region: str, open_: bool) -> Iterator[np.ndarray]:
        s = self.s
        self.stage = f"{'open' if open_ else 'close'} {region}"
        pred = "open" if open_ else "close"
        for _attempt in range(2):
            h, pull, size, _ = self._drawer_geometry(region)
            side = np.array([-pull[1], pull[0], 0])  # horizontal, along the face
            if open_:
                # gripper horizontal, pointing into the drawer face, fingers closing vertically on the bar
                R_h = self._frame_with(closing=np.array([0, 0, -1.0]), approach=-pull)
                grasp = h + self.jitter(0.3) * np.abs(side) + pull * 0.002
                self.grip = OPEN
                pre = grasp + pull * 0.13
                yield from self.move(pre + np.array([0, 0, 0.06]), R_h, tol=0.02, max_steps=140)
                yield from self.move(pre, R_h, tol=0.01, max_steps=60, speed=0.5)
                yield from self.move(grasp, R_h, tol=0.006, max_steps=80, speed=0.3)
                yield from self.gripper(CLOSE, 10)
                dest = s.eef() + pull * 0.2
                yield from self.move(dest, R_h, tol=0.01, max_steps=100, speed=0.4,
                                     until=lambda: s.pred(pred, region) and self._joint_margin(region))
                yield from self.gripper(OPEN, 8)
                yield from self.move(s.eef() + pull * 0.08, R_h, tol=0.02, max_steps=30)
                yield from self.move(s.eef() + np.array([0, 0, 0.12]), 0.0, tol=0.03, max_steps=60)
            else:  # push the handle with the closed fingertips, gripper pitched 25 deg towards the cabinet
                # (top-down, the wrist hits the cabinet top for low drawers; horizontal, the hand hits the table)
                R_t = self._frame_with(closing=-side, approach=-0.47 * pull + np.array([0, 0, -1.0]))
                self.grip = CLOSE
                start = h + pull * 0.05
                yield from self.move(start + pull * 0.04 + np.array([0, 0, 0.1]), R_t, tol=0.015, max_steps=120)
                yield from self.move(start, R_t, tol=0.01, max_steps=60, speed=0.5)
                dest = h - pull * 0.25
                yield from self.move(dest, R_t, tol=0.01, max_steps=100, speed=0.5,
                                     until=lambda: s.pred(pred, region))
                yield from self.move(s.eef() + pull * 0.05 + np.array([0, 0, 0.08]), R_t, tol=0.02, max_steps=30)
            if s.pred(pred, region):
                return
        self.failed = not s.pred(pred, region)

    def _fixture_of(self, region: str) -> str:
        _, _, body = self.s.site(region)
        root = int(self.s.m.body_rootid[body])
        for n, b in self.s.env.env.obj_body_id.items():
            if int(self.s.m.body_rootid[b]) == root:
                return n
        return region

    def _joint_margin(self, region: str) -> bool:
        """A little past the open threshold, so the drawer stays open after release."""
        s = self.s
        _, _, body = s.site(region)
        j = s.joint_of(body)
        obj = s.env.env.get_object(self._fixture_of(region))
        rng = obj.object_properties["articulation"]["default_open_ranges"]
        q = float(s.d.qpos[s.m.jnt_qposadr[j]])
        return q < min(rng) + 0.005 if max(rng) <= 0 else q > max(rng) - 0.005

    def _door(self, name: str, open_: bool) -> Iterator[np.ndarray]:
        """Swing a hinged door (microwave) by pushing its free edge."""
        s = self.s
        self.stage = f"{'open' if open_ else 'close'} {name}"
        pred = "open" if open_ else "close"
        body = s.body(name)
        j = None
        for b in s.subtree(body):
            for jj in range(s.m.body_jntadr[b], s.m.body_jntadr[b] + s.m.body_jntnum[b]):
                if s.m.jnt_type[jj] == 3:
                    j = jj
        if j is None:
            self.failed = True
            return
        jb = int(s.m.jnt_bodyid[j])
        for _attempt in range(3):
            if s.pred(pred, name):
                return
            closed = np.mean(s.env.env.get_object(name).object_properties["articulation"]["default_close_ranges"])
            if open_ and abs(float(s.d.qpos[s.m.jnt_qposadr[j]]) - closed) < 0.3:
                yield from self._pull_door(name, j)  # a closed door cannot be pushed open: pull its handle
                continue
            lo, hi = s.box(s.geoms(jb))
            hinge = s.d.xanchor[j]
            ctr = (lo + hi) / 2
            # free edge: the door-box corner farthest from the hinge line (horizontal)
            far = np.array([lo[0] if abs(lo[0] - hinge[0]) > abs(hi[0] - hinge[0]) else hi[0],
                            lo[1] if abs(lo[1] - hinge[1]) > abs(hi[1] - hinge[1]) else hi[1], ctr[2]])
            r = far - hinge
            r[2] = 0
            axis = s.d.xmat[jb].reshape(3, 3) @ s.m.jnt_axis[j]
            obj = s.env.env.get_object(name)
            rng = obj.object_properties["articulation"]["default_close_ranges" if not open_ else
                                                           "default_open_ranges"]
            q = float(s.d.qpos[s.m.jnt_qposadr[j]])
            dq = np.sign(np.mean(rng) - q) or 1.0
            tangent = np.cross(axis * dq, r)
            tangent[2] = 0
            tangent /= max(np.linalg.norm(tangent), 1e-9)
            self.grip = CLOSE
            contact = hinge + r * 0.8
            contact[2] = min(hi[2] - 0.03, ctr[2] + 0.03)
            yaw = self.yaw_for_axis(r)
            start = contact - tangent * 0.06
            yield from self.move(start + np.array([0, 0, 0.12]), yaw, tol=0.015, max_steps=120)
            yield from self.move(start, yaw, tol=0.01, max_steps=60, speed=0.5)
            for _k in range(6):  # sweep along the arc in short chords
                if s.pred(pred, name):
                    break
                r = s.eef() - hinge
                r[2] = 0
                t = np.cross(axis * dq, r)
                t[2] = 0
                t /= max(np.linalg.norm(t), 1e-9)
                yield from self.move(s.eef() + t * 0.06, yaw, tol=0.01, max_steps=20, speed=0.5,
                                     until=lambda: s.pred(pred, name))
            yield from self.move(s.eef() - tangent * 0.04 + np.array([0, 0, 0.1]), yaw, tol=0.02, max_steps=30)
        self.failed = not s.pred(pred, name)

    def _door_joint(self, name: str) -> int | None:
        s = self.s
        j = None
        for b in s.subtree(s.body(name)):
            for jj in range(s.m.body_jntadr[b], s.m.body_jntadr[b] + s.m.body_jntnum[b]):
                if s.m.jnt_type[jj] == 3:
                    j = jj
        return j

    def _opening(self, door: str) -> tuple[np.ndarray, float]:
        """Outward horizontal normal of the front opening of a hinged-door fixture and the opening plane (along it)."""
        s = self.s
        j = self._door_joint(door)
        jb = int(s.m.jnt_bodyid[j])
        hinge = s.d.xanchor[j].copy()
        axis = s.d.xmat[jb].reshape(3, 3) @ s.m.jnt_axis[j]
        lo, hi = s.box(s.geoms(jb))
        ctr = (lo + hi) / 2
        r = ctr - hinge
        r[2] = 0
        q = float(s.d.qpos[s.m.jnt_qposadr[j]])
        closed = float(np.mean(s.env.env.get_object(door).object_properties["articulation"]["default_close_ranges"]))
        ang = (closed - q) * np.sign(axis[2] or 1.0)
        rc = _rz(ang) @ r  # door panel direction when closed
        n = np.array([-rc[1], rc[0], 0.0])
        n /= max(np.linalg.norm(n), 1e-9)
        mlo, mhi = s.box([g for b in s.subtree(s.body(door)) if b != jb and b not in s.subtree(jb)
                          for g in s.geoms(b, subtree=False)])
        if ((mlo + mhi) / 2 - hinge) @ n > 0:
            n = -n
        return n, float(hinge @ n)

    def insert(self, obj: str, target: str) -> Iterator[np.ndarray]:
        """Pick obj (by its handle if it has one) with the gripper pitched back and slide it into the region of
        a fixture with a front opening (microwave), the hand staying outside the opening; True if released in."""
        s = self.s
        door = self._door_of(target)
        n, _ = self._opening(door)
        pos, size, _ = s.site(target)
        Rs = s.d.site_xmat[s.m.site(target).id].reshape(3, 3)
        i = max((0, 1), key=lambda k: abs(Rs[:, k] @ n))  # the region's axis closest to the opening's normal
        u = -Rs[:, i] * np.sign(Rs[:, i] @ n)  # inwards
        u[2] = 0
        u /= np.linalg.norm(u)
        h_in = float(size[i])  # region half depth along u
        # floor of the opening: the highest fixture top below the region centre inside the region
        root = int(s.m.body_rootid[s.body(door)])
        floor = pos[2] - size[2]
        for b, gs in s._geoms.items():
            if int(s.m.body_rootid[b]) != root:
                continue
            for g in gs:
                lo, hi = s.box([g])
                if hi[2] < pos[2] and np.all(pos[:2] >= lo[:2]) and np.all(pos[:2] <= hi[:2]):
                    floor = max(floor, float(hi[2]))
        # grasp with the hand pitched back 35 deg (fingers towards the opening): its front then stays behind the
        # fingertips at the height of the opening's top edge
        self.stage = f"pick {obj}"
        p, yaw = self._handle_grasp(obj) if any(k in obj for k in ("mug", "cup")) else self._grasp_pose(obj)
        p = p + self.jitter(0.5) * np.array([1, 1, 0.3])
        c = _rz(yaw) @ self.R0 @ self.c0
        tilt = u - c * (u @ c)
        tilt /= max(np.linalg.norm(tilt), 1e-9)
        appr = np.array([0, 0, -1.0]) + np.tan(np.radians(35)) * tilt
        appr /= np.linalg.norm(appr)
        R = self._frame_with(closing=c, approach=appr)
        self.grip = OPEN
        yield from self.move(p - appr * 0.10 + np.array([0, 0, 0.03]), R, tol=0.015, max_steps=120)
        yield from self.move(p, R, tol=0.006, max_steps=60, speed=0.4)
        yield from self.gripper(CLOSE, 10)
        b = s.body(obj)
        z0 = float(s.d.xpos[b][2])
        self.stage = f"place {obj} -> {target}"
        lift = max(floor + 0.03, s.obj_box(obj)[1][2] + 0.02) - s.obj_box(obj)[0][2]
        yield from self.move(s.eef() + np.array([0, 0, lift]), R, tol=0.015, max_steps=50, speed=0.5)
        if float(s.d.xpos[b][2]) < z0 + 0.02:
            yield from self.gripper(OPEN, 6)
            return False
        off = s.eef() - s.d.xpos[b]  # eef relative to the object's frame origin (what In tests)
        zb = float(s.d.xpos[b][2] - s.obj_box(obj)[0][2])  # origin height above the object's bottom
        depth = float(pos @ u) - h_in + 0.03  # origin past the region's outer boundary (the hand stays out)
        lat = pos - u * (pos @ u)
        lat[2] = 0
        goal = lat + u * depth + np.array([0, 0, floor + zb + 0.02])  # the held object sags on its handle
        goal[:2] += self.jitter(0.3)[:2] * np.abs(np.array([-u[1], u[0]]))
        stage = goal - u * 0.16
        stage[2] = max(stage[2], s.d.xpos[b][2])
        yield from self.move(stage + off, R, tol=0.015, max_steps=120, speed=0.6)
        stage[2] = goal[2]
        yield from self.move(stage + off, R, tol=0.01, max_steps=60, speed=0.4)
        yield from self.move(goal + off, R, tol=0.008, max_steps=100, speed=0.3)
        yield from self.move(goal + off - np.array([0, 0, 0.02]), R, tol=0.006, max_steps=25, speed=0.2)
        yield from self.gripper(OPEN, 10)
        yield from self.move(s.eef() - u * 0.12, R, tol=0.02, max_steps=50, speed=0.4)
        yield from self.move(s.eef() + np.array([0, 0, 0.08]), R, tol=0.02, max_steps=30)
        return bool(s.pred("in", obj, target))

    def _pull_door(self, name: str, j: int) -> Iterator[np.ndarray]:
        """Grasp the handle of a closed hinged door (fingers horizontal, closing across the handle bar) and pull
        it ajar along its arc, the gripper turning with the door; ``_door`` then pushes it open from inside."""
        s = self.s
        jb = int(s.m.jnt_bodyid[j])
        hinge = s.d.xanchor[j].copy()
        axis = s.d.xmat[jb].reshape(3, 3) @ s.m.jnt_axis[j]
        n, _ = self._opening(name)
        region = f"{name}_heating_region"
        if s.is_site(region):  # snap the normal to the fixture's axes
            Rs = s.d.site_xmat[s.m.site(region).id].reshape(3, 3)
            i = max((0, 1), key=lambda k: abs(Rs[:, k] @ n))
            n = Rs[:, i] * np.sign(Rs[:, i] @ n)
            n[2] = 0
            n /= np.linalg.norm(n)
        gs = s.geoms(jb)
        boxes = [s.box([g]) for g in gs]
        far = max(_proj_max(lo, hi, n) for lo, hi in boxes)
        hb = [(lo, hi) for lo, hi in boxes if _proj_max(lo, hi, n) > far - 0.012]  # the handle bar's front
        hlo = np.min([b[0] for b in hb], 0)
        hhi = np.max([b[1] for b in hb], 0)
        grasp = (hlo + hhi) / 2
        grasp = grasp - n * (grasp @ n - (far - 0.008))
        grasp[2] = float(np.clip(s.box(gs)[0][2] + 0.5 * (s.box(gs)[1][2] - s.box(gs)[0][2]), hlo[2] + 0.02,
                                 hhi[2] - 0.02)) + self.rng.normal(0, 0.004)
        side = np.cross(np.array([0, 0, 1.0]), n)
        R0 = self._frame_with(closing=side, approach=-n)
        obj = s.env.env.get_object(name)
        rng = obj.object_properties["articulation"]["default_open_ranges"]
        qa = s.m.jnt_qposadr[j]
        q0 = float(s.d.qpos[qa])
        dq = np.sign(np.mean(rng) - q0) or 1.0
        self.grip = OPEN
        pre = grasp + n * 0.12
        yield from self.move(pre + np.array([0, 0, 0.04]), R0, tol=0.015, max_steps=120)
        yield from self.move(pre, R0, tol=0.01, max_steps=40, speed=0.5)
        yield from self.move(grasp, R0, tol=0.006, max_steps=60, speed=0.3)
        yield from self.gripper(CLOSE, 10)
        g0 = s.eef() - hinge
        target_q = q0 + dq * 0.45  # ajar: wide enough to push it open from inside (the wrist gets stuck further)
        last = q0
        for _k in range(12):
            q = float(s.d.qpos[qa])
            if (q - target_q) * dq > 0 or (_k > 2 and abs(q - last) < 0.01):
                break
            last = q
            ang = (q - q0 + dq * 0.15) * np.sign(axis[2] or 1.0)  # door rotation about world z, one chord ahead
            tgt = hinge + _rz(ang) @ g0
            yield from self.move(tgt, _rz(ang) @ R0, tol=0.01, max_steps=12, speed=0.4)
        ang = (float(s.d.qpos[qa]) - q0) * np.sign(axis[2] or 1.0)
        yield from self.gripper(OPEN, 8)
        nk = _rz(ang) @ n
        yield from self.move(s.eef() + nk * 0.1, _rz(ang) @ R0, tol=0.02, max_steps=40)
        yield from self.move(s.eef() + np.array([0, 0, 0.1]), _rz(ang) @ R0, tol=0.03, max_steps=30)

    def turn(self, stove: str, on: bool) -> Iterator[np.ndarray]:
        """Grasp the stove knob and twist it about its (vertical) hinge until Turnon/Turnoff holds."""
        s = self.s
        pred = "turnon" if on else "turnoff"
        self.stage = f"{pred} {stove}"
        body = s.body(stove)
        j = None
        for b in s.subtree(body):
            for jj in range(s.m.body_jntadr[b], s.m.body_jntadr[b] + s.m.body_jntnum[b]):
                if s.m.jnt_type[jj] == 3:
                    j = jj
        jb = int(s.m.jnt_bodyid[j])
        obj = s.env.env.get_object(stove)
        rng = obj.object_properties["articulation"]["default_turnon_ranges" if on else "default_turnoff_ranges"]
        for _attempt in range(2):
            if s.pred(pred, stove):
                return
            q = float(s.d.qpos[s.m.jnt_qposadr[j]])
            dq = 1.0 if np.mean(rng) > q else -1.0
            axis = s.d.xmat[jb].reshape(3, 3) @ s.m.jnt_axis[j]
            gs = s.geoms(jb)
            tops = [(s.box([g])[1][2], g) for g in gs]
            g_top = max(tops)[1]
            lo, hi = s.box([g_top])
            Rg = s.d.geom_xmat[g_top].reshape(3, 3)
            half = s.m.geom_size[g_top]
            horiz = [(half[i], Rg[:, i]) for i in range(3) if abs(Rg[2, i]) < 0.7]
            short = min(horiz, key=lambda t: t[0])[1]
            yaw = self.yaw_for_axis(short)
            p = (lo + hi) / 2
            p[2] = hi[2] - 0.012
            self.grip = OPEN
            yield from self.move(p + np.array([0, 0, 0.1]), yaw, tol=0.012, max_steps=120)
            yield from self.move(p, yaw, tol=0.006, max_steps=60, speed=0.4)
            yield from self.gripper(CLOSE, 10)
            sgn = dq * np.sign(axis[2] or 1.0)
            for k in range(1, 9):
                if s.pred(pred, stove) and abs(float(s.d.qpos[s.m.jnt_qposadr[j]]) - q) > 0.6:
                    break
                yield from self.move(p, yaw + sgn * 0.15 * k, tol=0.02, max_steps=12, speed=0.3)
            yield from self.gripper(OPEN, 8)
            yield from self.move(s.eef() + np.array([0, 0, 0.1]), self.yaw_for_axis(s.finger_axis()),
                                 tol=0.02, max_steps=30)
        self.failed = not s.pred(pred, stove)


# -- measurement -------------------------------------------------------------------------------
def run_episode(env: Any, expert: LiberoExpert, init_state: int, seed: int,
                max_steps: int | None = None, record: list | None = None) -> tuple[bool, int]:
    """One expert episode; returns (success, steps). ``record`` collects (obs, action) if given."""
    obs = env.reset(init_state, seed=seed)
    expert.reset(obs, seed=seed)
    cap = max_steps or env.max_steps
    for t in range(cap):
        a = expert.act(obs)
        if record is not None:
            record.append((obs, a))
        obs, _, ok, _ = env.step(a)
        if ok:
            # a few steps more so the state is stable, then stop
            return True, t + 1
        if expert.failed:
            return bool(env.success()), t + 1
    return bool(env.success()), cap


def expert_table(suite: str, tasks: list[int] | None = None, attempts: int = 10, seed: int = 0,
                 out: str | None = None, command: str = "") -> list[dict[str, Any]]:
    """Success of the scripted expert per task (cameras off, init states 0..attempts-1)."""
    from tqdm import tqdm

    from mindvla.sims.libero import LiberoEnv, task_names

    names = task_names(suite)
    rows = []
    for i in tqdm(tasks if tasks is not None else range(len(names)), desc=suite, disable=None):
        t0 = time.time()
        env = LiberoEnv(suite, i, cameras=False)
        ex = LiberoExpert(env, seed=seed)
        succ, lens, stages = 0, [], []
        for k in range(attempts):
            ok, n = run_episode(env, ex, k, seed + 1000 * i + k)
            succ += ok
            if ok:
                lens.append(n)
            else:
                stages.append(ex.stage)
        env.close()
        rows.append(dict(suite=suite, task=i, name=names[i], attempts=attempts, successes=succ,
                         rate=succ / attempts, mean_len=float(np.mean(lens)) if lens else float("nan"),
                         seconds=time.time() - t0, fail_stage=max(set(stages), key=stages.count) if stages else ""))
        if out:
            write_table(rows, out, command)
    return rows


def write_table(rows: list[dict[str, Any]], path: str, command: str = "") -> None:
    from mindvla.runs import atomic_path

    lines = ["# Scripted LIBERO experts: success per task", "",
             "Cameras off; init states 0..N-1 of the benchmark; cap 600 steps.", ""]
    if command:
        lines += [f"Produced by: `{command}`", ""]
    lines += ["| suite | task | name | attempts | successes | rate | mean length | most common failing stage |",
              "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ml = "-" if np.isnan(r["mean_len"]) else f"{r['mean_len']:.0f}"
        lines.append(f"| {r['suite']} | {r['task']} | {r['name']} | {r['attempts']} | {r['successes']} | "
                     f"{r['rate']:.2f} | {ml} | {r['fail_stage']} |")
    tot_a = sum(r["attempts"] for r in rows)
    tot_s = sum(r["successes"] for r in rows)
    lines += ["", f"Total: {tot_s}/{tot_a} = {tot_s / max(tot_a, 1):.2f}", ""]
    with atomic_path(path) as tmp:
        with open(tmp, "w") as f:
            f.write("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    import sys

    p = argparse.ArgumentParser(prog="python -m mindvla.sims.experts", description=__doc__.split("\n")[0])
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--tasks", default="all", help="all or comma-separated indices")
    p.add_argument("--attempts", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="Markdown table path")
    a = p.parse_args(argv)
    tasks = None if a.tasks == "all" else [int(x) for x in a.tasks.split(",")]
    rows = expert_table(a.suite, tasks, a.attempts, a.seed, a.out,
                        command="python -m mindvla.sims.experts " + " ".join(argv or sys.argv[1:]))
    for r in rows:
        print(f"{r['suite']} {r['task']:2d} {r['successes']}/{r['attempts']} len {r['mean_len']:.0f} "
              f"{r['seconds']:.0f}s {r['name']} [{r['fail_stage']}]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
