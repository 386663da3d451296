"""Grasping primitives of the LIBERO expert: grasp poses, pick, place, push and drag."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from mindvla.sims.experts.common import CLOSE, OPEN, proj_max


class Grasping:
    """Pick-and-place and pushing; a mixin of ``LiberoExpert``."""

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
            bmax = max(proj_max(a, b, ax) for _, a, b in body)
            bmin = -max(proj_max(a, b, -ax) for _, a, b in body)
            for sgn, edge in ((1.0, bmax), (-1.0, -bmin)):
                out = [(a, b) for _, a, b in parts if proj_max(a, b, sgn * ax) > edge + 0.02 and a[2] > lo[2] + 0.01]
                if out:
                    reach = max(proj_max(a, b, sgn * ax) for a, b in out) - edge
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
