"""The simulator's ground truth, read only to audit supervision built without it.

``target_iou``: for a candidate chosen from the demonstration alone (RGB-D objects, SAM 3), the median over
the key frames where both show (``MIN_PIXELS``) of its mask's IoU with the simulator's instance mask of the
task's BDDL goal objects (the best of them), and its coverage: the share of the key frames showing the goal
object in which the candidate shows too (a track that breaks covers less). A target counts as chosen
correctly at IoU >= ``IOU_OK``. Files without a recorded segmentation have no oracle (None).
"""

from __future__ import annotations

import numpy as np

from mindvla.formats.hdf5 import DemoFile
from mindvla.supervision.candidates import MIN_PIXELS, instance_names_from_env_args
from mindvla.supervision.objects3d import mask_iou

IOU_OK = 0.5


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
