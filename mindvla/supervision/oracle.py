"""The simulator's ground truth, read only to audit supervision built without it.

``target_iou``: for a candidate chosen from the demonstration alone (RGB-D objects, SAM 3), the median over
the key frames where both show (``MIN_PIXELS``) of its mask's IoU with the simulator's instance mask of the
target's oracle object (``target_objects``: the goal object its phrase names, else the scene object it names
- "top drawer" -> the cabinet, which LIBERO's goal "(In bowl cabinet_top_region)" does not list -, else the
task's goal objects, BDDL or the suite's declared object ``sims.goal_objects``, the best of them), and its
coverage: the share of the key frames showing the goal object in which the candidate shows too (a track
that breaks covers less). A target counts as chosen correctly at IoU >= ``IOU_OK``. Files without a recorded
segmentation have no oracle (None).

``chamfer_mm``: the reconstruction's error, the symmetric Chamfer distance (mean of the two mean
nearest-neighbour distances from ``CHAMFER_POINTS`` points sampled on one surface to ten times as many on
the other, which keeps the sampling's own gap under a millimetre at object sizes; mm) between the
reconstructed mesh and the simulator's mesh of the oracle object, posed in the demo's state at the
reconstruction's first frame. A wrong choice is measured against the right object too. Its two directions are
kept apart as well (multi-view stereo's accuracy and completeness): ``accuracy`` = reconstruction -> simulator
mesh (is what was rebuilt on the object's surface), ``completeness`` = simulator mesh -> reconstruction (how much
of the object it covers: the unseen back, a bowl's inside or a cabinet's inner drawer walls count here).

``contact_phases`` / ``oracle_m``: the simulator's own answer to "which target is active": the demo's recorded
states replayed in the rebuilt scene, each step's contacts between the gripper's bodies and each target's
oracle object, and m_t from them as ``assign`` defines it (target k from the step after target k-1's last
contact through its own last one). The audit reports the share of steps where the built m_t equals it. A
target whose phrase names several objects equally well is audited against the one its chosen masks match
(``resolve_objects``): with both moka pots owning both targets, every contact counted as the second's.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mindvla.formats.hdf5 import DemoFile
from mindvla.supervision.candidates import MIN_PIXELS, instance_names_from_env_args, is_object_name
from mindvla.supervision.objects3d import mask_iou
from mindvla.supervision.rank import lexical_similarity

IOU_OK = 0.5
CHAMFER_POINTS = 2000


def target_objects(phrases: list[str], env_args: dict, goal: list[str] | None) -> list[list[str]]:
    """Per target phrase, the simulator objects its choice is audited against (see the module docstring): every
    object the phrase names equally well ("moka pot": moka_pot_1 and moka_pot_2, either is right; two targets
    never share a candidate, and two disjoint masks cannot both reach IoU 0.5 with one object)."""
    scene = [n for n in instance_names_from_env_args(env_args).values() if is_object_name(n)]
    out = []
    for phrase in phrases:
        pick = None
        for pool in (goal or [], scene):
            sims = [lexical_similarity(phrase, n) for n in pool]
            if sims and max(sims) > 0:
                pick = [n for n, v in zip(pool, sims, strict=True) if v >= max(sims) - 1e-9]
                break
        out.append(pick or list(goal or []))
    return out


def target_iou(f: DemoFile, demo: str, frames: np.ndarray, masks: np.ndarray | None,
               goal: list[str] | None) -> tuple[float, float] | None:
    """(median IoU, coverage) of ``masks`` [F, H, W] (key frames ``frames``) against the goal objects'
    recorded masks (the goal object with the best IoU)."""
    if masks is None or not goal or "agentview_seg" not in f.data[demo]["obs"]:
        return None
    names = instance_names_from_env_args(f.env_args)
    ids = [i for i, n in names.items() if n in goal]
    if not ids:
        return None
    seg = f.frames(demo, "agentview_seg", frames)
    best = (0.0, 0.0)
    for i in ids:
        gt = seg == i
        shown = [k for k in range(len(frames)) if gt[k].sum() >= MIN_PIXELS]
        both = [k for k in shown if masks[k].sum() >= MIN_PIXELS]
        if both:
            iou = float(np.median([mask_iou(masks[k], gt[k]) for k in both]))
            best = max(best, (iou, len(both) / len(shown)))
    return best


def assignment_agreement(built: Any, reference: Any) -> dict[str, dict[str, Any]]:
    """Per task, how often the active target m_t of ``built`` (a ``SupervisionStore``) equals ``reference``'s
    (e.g. the privileged build of the same demos): the step-weighted share of equal m_t over the demos both
    supervise (phase check passed in both), and whether the two chose the same number of targets.
    Target indices follow the instruction's phrase order in both builds, so equal indices name the same phrase."""
    out: dict[str, dict[str, Any]] = {}
    for task in built.tasks():
        if not reference.has(task):
            continue
        demos = [d for d in built.task(task).get("demos", {})
                 if built.phase_ok(task, d) and reference.phase_ok(task, d)]
        same = steps = 0
        for d in demos:
            a, b = built.assignment(task, d), reference.assignment(task, d)
            n = min(len(a), len(b))
            same += int((a[:n] == b[:n]).sum())
            steps += n
        out[task] = {"demos": len(demos), "steps": steps, "agreement": same / steps if steps else None,
                     "targets": len(built.targets(task)), "reference_targets": len(reference.targets(task))}
    return out


def chamfer_parts_mm(a: Any, b: Any, n: int = CHAMFER_POINTS, seed: int = 0) -> tuple[float, float]:
    """(a -> b, b -> a) mean nearest-neighbour distances (mm) between two trimesh surfaces in one metric frame."""
    import trimesh
    from scipy.spatial import cKDTree

    def pts(m: Any, k: int, s: int) -> np.ndarray:
        return np.asarray(trimesh.sample.sample_surface(m, k, seed=s)[0])

    d_ab = cKDTree(pts(b, 10 * n, seed + 1)).query(pts(a, n, seed))[0].mean()
    d_ba = cKDTree(pts(a, 10 * n, seed + 2)).query(pts(b, n, seed + 3))[0].mean()
    return float(1000.0 * d_ab), float(1000.0 * d_ba)


def chamfer_mm(a: Any, b: Any, n: int = CHAMFER_POINTS, seed: int = 0) -> float:
    """Symmetric Chamfer distance (mm) between two trimesh surfaces in the same (metric) frame."""
    return float(np.mean(chamfer_parts_mm(a, b, n, seed)))  # mean of the two directions


def resolve_objects(f: DemoFile, demo: str, frames: np.ndarray, masks: list[np.ndarray | None],
                    objects: list[list[str]]) -> list[list[str]]:
    """Per target, the one oracle object its chosen masks match best (IoU, ``target_iou``) where its phrase names
    several equally well ("moka pot" of two moka pots), so that two targets are not audited against the same
    object's contacts; a later target whose best match an earlier one took gets the next best still free."""
    out: list[list[str]] = []
    taken: set[str] = set()
    for m, objs in zip(masks, objects, strict=True):
        if len(objs) < 2:
            out.append(list(objs))
            continue
        scores = [(target_iou(f, demo, frames, m, [o]) or (0.0, 0.0))[0] if m is not None else 0.0 for o in objs]
        order = [o for _, o in sorted(zip(scores, objs, strict=True), key=lambda x: -x[0])]
        pick = next((o for o in order if o not in taken), order[0])
        taken.add(pick)
        out.append([pick])
    return out


def reconstruction_chamfer(scenes: Any, f: DemoFile, demo: str, step: int, mesh: Any,
                           objects: list[str]) -> tuple[float, str, float, float] | None:
    """(Chamfer mm, object, accuracy mm, completeness mm) of a world-frame reconstruction ``mesh`` against the
    nearest of the simulator's ``objects`` in demo ``demo``'s recorded state at ``step``; None where the scene
    cannot be rebuilt."""
    from mindvla.supervision.reconstruct import ReconstructError, demo_layout, sim_mesh

    states = f.data[demo].get("states") if demo in f.data else None
    if states is None or not objects:
        return None
    try:
        layout = demo_layout(scenes, f, demo)
    except ReconstructError:
        return None
    best = None
    for name in objects:
        try:
            tm = sim_mesh(scenes, f.path, f.env_args, f.bddl, np.asarray(states[min(step, len(states) - 1)]), name,
                          layout)
        except ReconstructError:
            continue
        acc, comp = chamfer_parts_mm(mesh, tm.trimesh().apply_transform(tm.to_world))
        d = (acc + comp) / 2
        best = min(best, (d, name, acc, comp)) if best else (d, name, acc, comp)
    return best


def contact_phases(scenes: Any, f: DemoFile, demo: str, objects: list[list[str]]) -> np.ndarray | None:
    """[T] per recorded state: the index of the target whose oracle object (any of ``objects[j]``) a gripper
    body touches (-1: none; the later target where both are touched); None where the scene cannot be rebuilt."""
    import mujoco

    from mindvla.supervision.reconstruct import ReconstructError, _set_state, demo_layout, instance_geoms

    states = f.data[demo].get("states") if demo in f.data else None
    if states is None:
        return None
    try:
        env = scenes.env(f.path, f.env_args, f.bddl)
    except ReconstructError:
        return None
    model, _ = _set_state(env, np.asarray(states[0]), demo_layout(scenes, f, demo))
    grip = {b for b in range(model.nbody)
            if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or "").startswith("gripper0")}
    grip_geoms = {g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in grip}
    owner = {}
    for j, names in enumerate(objects):
        for n in names:
            for g in instance_geoms(env, n)[0]:
                owner[g] = j
    if not grip_geoms or not owner:
        return None
    touch = np.full(len(states), -1, np.int16)
    for t in range(len(states)):
        _, d = _set_state(env, np.asarray(states[t]))
        for c in d.contact[:d.ncon]:
            a, b = int(c.geom1), int(c.geom2)
            j = owner.get(b, -1) if a in grip_geoms else owner.get(a, -1) if b in grip_geoms else -1
            touch[t] = max(touch[t], j)
    return touch


def oracle_m(touch: np.ndarray, n: int) -> np.ndarray:
    """m_t [T] from ``contact_phases``: target k from the step after target k-1's last contact through its own."""
    m = np.zeros(len(touch), np.int16)
    t0, last = 0, 0
    for j in range(n):
        hit = np.nonzero(touch == j)[0]
        if not len(hit) or hit[-1] < t0:
            continue
        m[t0:hit[-1] + 1] = j
        t0, last = hit[-1] + 1, j
    m[t0:] = last
    return m

