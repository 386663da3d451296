"""Open-loop action fit of a trained run on demo windows, per task and action dimension (no simulator).

    python -m mindvla.evaluation.openloop --run RUN_DIR --demos DIR [--windows 400] [--json]

For ``windows`` demo steps drawn with a fixed seed, the policy's sampled chunk (DDIM + guidance, as at
evaluation) is compared with the demo's chunk in normalised units. Each task gets the mean squared error of
the first action per dimension next to the variance of that dimension over the same windows: an MSE at or
above the variance means the policy does no better than always predicting the mean, i.e. it has not learned
to read that dimension off the observation. This is how the quick scale's settings were chosen
(``mindvla/experiments/bench.py``).
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

import numpy as np
import torch

from mindvla.data.dataset import build_dataset
from mindvla.errors import UserError
from mindvla.policies.learned import load_policy


def open_loop_fit(run_dir: str | Path, demos: str | Path, windows: int = 400, seed: int = 0,
                  checkpoint: str | None = None, cfg_scale: float | None = None,
                  batch: int = 50) -> dict[str, dict[str, list[float]]]:
    """task -> {"mse": [A], "var": [A], "n": [count]} for the first action of each sampled chunk."""

    policy = load_policy(run_dir, checkpoint=checkpoint, seed=seed)
    # the model's inputs only (no supervision targets, no augmentation), normalised and tokenised as in training
    cfg = copy.deepcopy(policy.config)
    cfg.objective.use_tri = cfg.objective.use_geo = False
    cfg.train.augment = False
    data = build_dataset(cfg, demos, None, stats=policy.stats, tokenizer=policy.tokenizer)
    idx = np.random.default_rng(seed).choice(len(data), size=min(windows, len(data)), replace=False)
    b = data.sample(idx)
    keys = ("images", "state", "text", "text_mask", "valid")
    g = torch.Generator().manual_seed(seed)
    preds = []
    for s in range(0, len(idx), batch):
        sub = {k: b[k][s:s + batch] for k in keys}
        preds.append(policy.model.sample_actions(sub, generator=g, cfg_scale=cfg_scale)[:, 0].clamp(-1, 1))
    pred = torch.cat(preds).float()
    target = b["actions"][:, -1, 0].float()  # the last window step's chunk, first action
    tasks = np.array([data.episodes[data.index[int(i)][0]].task for i in idx])
    out: dict[str, dict[str, list[float]]] = {}
    for t in sorted(set(tasks)):
        m = torch.from_numpy(tasks == t)
        out[t] = {"mse": ((pred[m] - target[m]) ** 2).mean(0).tolist(),
                  "var": target[m].var(0, unbiased=False).tolist(), "n": [int(m.sum())]}
    return out


def format_fit(fit: dict[str, dict[str, list[float]]]) -> str:
    lines = ["| task | n | MSE per action dim | variance per dim | MSE / variance |", "|---|---|---|---|---|"]
    for t, r in fit.items():
        ratio = [m / v if v > 1e-8 else float("nan") for m, v in zip(r["mse"], r["var"])]
        lines.append(f"| {t} | {r['n'][0]} | {' '.join(f'{x:.3f}' for x in r['mse'])} | "
                     f"{' '.join(f'{x:.3f}' for x in r['var'])} | {' '.join(f'{x:.2f}' for x in ratio)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:

    p = argparse.ArgumentParser(prog="python -m mindvla.evaluation.openloop", description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, help="run directory")
    p.add_argument("--demos", required=True, help="folder of the demos' *.hdf5 (e.g. the training demos)")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--windows", type=int, default=400)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cfg-scale", type=float, default=None, help="guidance scale (default: the run's)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    try:
        fit = open_loop_fit(a.run, a.demos, a.windows, a.seed, a.checkpoint, a.cfg_scale)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(json.dumps(fit) if a.json else format_fit(fit))
    return 0


if __name__ == "__main__":
    sys.exit(main())
