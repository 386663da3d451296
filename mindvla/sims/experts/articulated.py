"""Articulated objects for the LIBERO expert: drawers, doors (microwave), stove knobs, insertion."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from mindvla.sims.experts.common import CLOSE, OPEN, proj_max, rz


class Articulated:
    """Drawers, doors and knobs; a mixin of ``LiberoExpert``."""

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
        ext = [proj_max(lo, hi, pull) for lo, hi in boxes]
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
        rc = rz(ang) @ r  # door panel direction when closed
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
        c = rz(yaw) @ self.R0 @ self.c0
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
        far = max(proj_max(lo, hi, n) for lo, hi in boxes)
        hb = [(lo, hi) for lo, hi in boxes if proj_max(lo, hi, n) > far - 0.012]  # the handle bar's front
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
            tgt = hinge + rz(ang) @ g0
            yield from self.move(tgt, rz(ang) @ R0, tol=0.01, max_steps=12, speed=0.4)
        ang = (float(s.d.qpos[qa]) - q0) * np.sign(axis[2] or 1.0)
        yield from self.gripper(OPEN, 8)
        nk = rz(ang) @ n
        yield from self.move(s.eef() + nk * 0.1, rz(ang) @ R0, tol=0.02, max_steps=40)
        yield from self.move(s.eef() + np.array([0, 0, 0.1]), rz(ang) @ R0, tol=0.03, max_steps=30)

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
