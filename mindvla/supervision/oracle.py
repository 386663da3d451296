"""The simulator's ground truth, read only to audit supervision built without it.

``target_iou``: for a candidate chosen from the demonstration alone (RGB-D objects, SAM 3), the median over
the key frames where both show (``MIN_PIXELS``) of its mask's IoU with the simulator's instance mask of the
target's oracle object (``target_objects``: the goal object its phrase names, else the scene object it names
- "top drawer" -> the cabinet, which LIBERO's goal "(In bowl cabinet_top_region)" does not list -, else the
task's goal objects, BDDL or the suite's declared object ``sims.goal_objects``, the best of them), and its
coverage: the share of the key frames showing the goal object in which the candidate shows too (a track
that breaks covers less). A target counts as chosen correctly at IoU >= ``IOU_OK``. Files without a recorded
segmentation have no oracle (None).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mindvla.formats.hdf5 import DemoFile
from mindvla.supervision.candidates import MIN_PIXELS, instance_names_from_env_args, is_object_name
from mindvla.supervision.objects3d import mask_iou
from mindvla.supervision.rank import lexical_similarity

IOU_OK = 0.5


def target_objects(phrases: list[str], env_args: dict, goal: list[str] | None) -> list[list[str]]:
    """Per target phrase, the simulator objects its choice is audited against (see the module docstring)."""
    scene = [n for n in instance_names_from_env_args(env_args).values() if is_object_name(n)]
    out = []
    for phrase in phrases:
        pick = None
        for pool in (goal or [], scene):
            sims = [lexical_similarity(phrase, n) for n in pool]
            if sims and max(sims) > 0:
                pick = [pool[int(np.argmax(sims))]]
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
