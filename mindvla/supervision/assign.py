"""Temporal assignment m_t: which parsed target is active at each step, and the phase-consistency check.

1. **Grasp stages**: runs of commanded gripper-closed steps (action[-1] > 0) of at least ``MIN_STAGE``
   steps; runs separated by at most ``MAX_GAP`` open steps are one stage (re-grips).
2. **Push stages** (needed when the gripper does not close: pushes, drawers, buttons): runs of open-gripper
   steps where one of the chosen instances moves faster than ``PUSH_SPEED`` (world m/step, or image
   heights/step without depth) while the end effector is near it, and goes at least ``MIN_STAGE`` such steps
   far in all (jitter that goes back and forth is no push). The per-step motion is the instance's point
   tracks (``tracks.track_steps``) where they are known, its key-frame positions elsewhere. A push of the
   object just released (within ``SETTLE`` steps) is that grasp's object settling and extends the grasp stage.
3. Each stage's **mover** is the chosen instance that travelled farthest during it (None if none moved
   more than ``MOVE_MIN``). A stage right after one that moved the current target, whose farthest mover is that
   target again while the next target moved at least ``NEXT_SHARE`` as far, is the next target's (the
   microwave's door closed in front of the mug set inside: the mug's few visible pixels are then the moving
   door's; a bowl bumped 2 cm while its drawer is pulled 15 cm does not count).
4. Stages are **matched in order** to the targets: a stage whose mover is the current target's instance
   stays with it; one whose mover is a later target's instance advances to that target, unless the current
   target is still handled afterwards (the later one was moved out of its way first: the bowl before the
   drawer is opened for it), then it stays; a stage without a mover advances one target (after the first).
   Consecutive stages of the same target merge.
5. ``m_t = k`` from the step after target k-1's manipulation ends through the end of target k's; after the
   last manipulation the last target stays active; before any stage, target 0.

**Phase consistency** passes when every target got a stage, in order, and every stage with a mover was
assigned to the target whose chosen instance moved. Failing demos are kept out of L_tri/L_geo.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MIN_STAGE = 3  # steps
MAX_GAP = 2  # open steps bridged inside one grasp
PUSH_SPEED = 0.004  # m/step (~8 cm/s at 20 Hz)
MOVE_MIN = 0.02  # m: an instance "moved" during a stage
NEAR_M = 0.15
NEXT_SHARE = 0.5  # a stage right after target k's that moves target k + 1 this much as far as k is k + 1's
SETTLE = 10  # steps: an object still moving this soon after its release is settling, not a new stage


@dataclass
class Stage:
    start: int
    end: int  # inclusive
    kind: str  # "grasp" | "push"
    mover: int | None = None  # instance id
    target: int = -1  # matched target index


@dataclass
class Assignment:
    m: np.ndarray  # [T] int16
    stages: list[Stage] = field(default_factory=list)
    phase_ok: bool = False
    reasons: list[str] = field(default_factory=list)

    def summary(self) -> dict:
        return {"phase_ok": self.phase_ok, "reasons": self.reasons, "length": int(len(self.m)),
                "stages": [{"start": s.start, "end": s.end, "kind": s.kind, "mover": s.mover, "target": s.target}
                           for s in self.stages]}


def runs(mask: np.ndarray, min_len: int = 1, max_gap: int = 0) -> list[tuple[int, int]]:
    """Inclusive [start, end] runs of True, bridging gaps of at most ``max_gap``, at least ``min_len`` long."""
    mask = np.asarray(mask, bool)
    out: list[list[int]] = []
    t = 0
    T = len(mask)
    while t < T:
        if mask[t]:
            s = t
            while t + 1 < T and mask[t + 1]:
                t += 1
            if out and s - out[-1][1] - 1 <= max_gap:
                out[-1][1] = t
            else:
                out.append([s, t])
        t += 1
    return [(s, e) for s, e in out if e - s + 1 >= min_len]


def grasp_stages(closed: np.ndarray) -> list[Stage]:
    return [Stage(s, e, "grasp") for s, e in runs(closed, MIN_STAGE, MAX_GAP)]


def motion(pos: np.ndarray, tracked: np.ndarray | None = None) -> np.ndarray:
    """[T, D] per-step motion of one instance: point-track steps where known (``tracked`` [T, 3], NaN where
    not), the key-frame positions' differences elsewhere (step 0: none)."""
    vec = np.zeros_like(np.asarray(pos, float))
    vec[1:] = np.diff(pos, axis=0)
    if tracked is not None and tracked.shape == vec.shape:
        known = np.isfinite(tracked).all(1)
        vec[known] = tracked[known]
    return vec


def push_stages(closed: np.ndarray, positions: dict[int, np.ndarray], ee: np.ndarray | None,
                speed: float = PUSH_SPEED, tracks: dict[int, np.ndarray] | None = None) -> list[Stage]:
    """Open-gripper intervals where a chosen instance moves with the end effector near it."""
    out = []
    for inst, pos in positions.items():
        vec = motion(pos, (tracks or {}).get(inst))
        moving = (np.linalg.norm(vec, axis=1) > speed) & ~np.asarray(closed, bool)
        if ee is not None:
            moving &= np.linalg.norm(pos - ee, axis=1) < NEAR_M
        out += [Stage(s, e, "push", inst) for s, e in runs(moving, MIN_STAGE, MAX_GAP)
                if np.linalg.norm(vec[s:e + 1].sum(0)) >= MIN_STAGE * speed]
    return out


def _travel(stage: Stage, positions: dict[int, np.ndarray]) -> dict[int, float]:
    """How far each chosen instance travelled during ``stage`` (m, farthest from where it started)."""
    out = {}
    for inst, pos in positions.items():
        seg = pos[stage.start:stage.end + 2]
        out[inst] = float(np.linalg.norm(seg - seg[0], axis=1).max()) if len(seg) else 0.0
    return out


def _mover(stage: Stage, positions: dict[int, np.ndarray], move_min: float) -> int | None:
    best, far = None, move_min
    for inst, pos in positions.items():
        seg = pos[stage.start:stage.end + 2]
        d = float(np.linalg.norm(seg - seg[0], axis=1).max()) if len(seg) else 0.0
        if d > far:
            best, far = inst, d
    return best


def assign(T: int, target_instances: list[int | None], closed: np.ndarray,
           positions: dict[int, np.ndarray] | None = None, ee: np.ndarray | None = None,
           move_min: float = MOVE_MIN, push_speed: float = PUSH_SPEED,
           tracks: dict[int, np.ndarray] | None = None) -> Assignment:
    """m_t and the phase check of one demo.

    target_instances: chosen instance id per parsed target (None: no instance found); closed [T];
    positions: instance id -> [T, 3] per-step position of the chosen instances (None: no motion cues);
    tracks: instance id -> [T, 3] point-track steps (``tracks.track_steps``; NaN where unknown) for push stages.
    """
    n = len(target_instances)
    positions = positions or {}
    if n == 0:
        return Assignment(np.full(T, -1, np.int16), [], False, ["no targets"])
    stages = grasp_stages(closed)
    for s in stages:
        s.mover = _mover(s, positions, move_min)
    grasped = np.zeros(T, bool)
    for s in stages:
        grasped[s.start:s.end + 1] = True
    for p in push_stages(closed, positions, ee, push_speed, tracks):
        if not grasped[p.start:p.end + 1].any():
            stages.append(p)
    stages.sort(key=lambda s: s.start)
    # merge adjacent push stages of one mover, and a push right after a release of the same object
    # (it settles, e.g. falls into the basket) into that stage
    merged: list[Stage] = []
    for s in stages:
        if merged and s.kind == "push" and s.mover == merged[-1].mover and (
                (merged[-1].kind == "push" and s.start <= merged[-1].end + MAX_GAP + 1)
                or (merged[-1].kind == "grasp" and s.start <= merged[-1].end + SETTLE)):
            merged[-1].end = max(merged[-1].end, s.end)
        else:
            merged.append(s)
    stages = merged
    reasons: list[str] = []
    k = 0
    for i, s in enumerate(stages):
        advance = i > 0 and k + 1 < n and stages[i - 1].target == k
        if advance and s.mover is not None and s.mover == target_instances[k] == stages[i - 1].mover:
            d = _travel(s, positions)
            if d.get(target_instances[k + 1], 0.0) >= max(move_min, NEXT_SHARE * d[s.mover]):
                s.mover = target_instances[k + 1]  # the next target moved as much: it is what the hand moved
        if s.mover is not None:
            later = [j for j in range(k, n) if target_instances[j] == s.mover]
            if (later and later[0] > k and target_instances[k] not in target_instances[later[0]:]
                    and any(t.mover == target_instances[k] for t in stages[i + 1:])):
                pass  # a later target moved out of the way before target k's turn: preparation, k stays
            elif later:
                k = later[0]
            else:
                if s.mover not in target_instances and advance:
                    k += 1
                reasons.append(f"stage {i} ({s.kind} {s.start}-{s.end}) moved instance {s.mover}, "
                               f"not target {k}'s instance {target_instances[k]}")
        elif advance:
            k += 1
        s.target = k
    # m_t: target k from the step after target k-1's last stage ends
    m = np.zeros(T, np.int16)
    ends = {}
    for s in stages:
        ends[s.target] = max(ends.get(s.target, -1), s.end)
    t0 = 0
    for j in range(n):
        if j not in ends:
            continue
        m[t0:ends[j] + 1] = j
        t0 = ends[j] + 1
    if t0 < T:
        m[t0:] = max(ends) if ends else 0
    covered = sorted(ends)
    if covered != list(range(n)):
        missing = [j for j in range(n) if j not in ends]
        reasons.append(f"{len(stages)} stages for {n} targets; no stage for target(s) {missing}")
    if any(t is None for t in target_instances):
        reasons.append("a target has no chosen instance")
    return Assignment(m, stages, not reasons, reasons)


def interpolate_positions(frames: np.ndarray, pos: np.ndarray, valid: np.ndarray, T: int) -> np.ndarray:
    """Key-frame positions [F, 3] → per-step [T, 3] (linear; invalid key frames skipped, held at the ends)."""
    out = np.zeros((T, pos.shape[1]))
    ok = np.asarray(valid, bool)
    if not ok.any():
        return out
    t = np.arange(T)
    for d in range(pos.shape[1]):
        out[:, d] = np.interp(t, np.asarray(frames)[ok], pos[ok, d])
    return out
