"""metaworld simulation speed, side by side in one process: full vs decimated meshes on the same states.

    python -m benchmarks.metaworld_speed                      # reach-v3 and pick-place-v3, 64², 80 steps a leg
    python -m benchmarks.metaworld_speed --tasks pick-place-v3 --image-size 128 --json

Legs per task (one env each, all built first, then stepped in lockstep with the scripted expert's actions of
the full-mesh evaluation leg from the same init state; each leg's time counts only its own steps):

    full      metaworld's meshes (mindvla's rendering before the render-only model)
    lod-N     every drawn mesh decimated to at most N triangles, drawn from a render-only model (the default)
    physics   no camera at all (the floor)

Each is measured for evaluation (two RGB views per step) and demo recording (two RGB views plus agentview
depth and segmentation). The pixel error of ``lod-N`` against ``full`` is taken on the same states (every
``steps // snapshots`` steps): mean absolute difference (0-255), the share of pixels differing by more than 16
in some channel per camera, and the share of agentview pixels whose instance differs. The simulated states of
all legs are compared bit for bit (rendering must not change physics).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

import numpy as np


def _task(task: str, image_size: int, steps: int, faces: int, init_state: int, snapshots: int) -> dict[str, Any]:
    from mindvla.sims import make_env, make_expert
    from mindvla.sims.lod import meshes_label

    lod = meshes_label(faces)
    spec = {f"{mode}/{m}": dict(cameras=True, depth_seg=mode == "record", meshes=m)
            for mode in ("eval", "record") for m in ("full", lod)}
    spec["physics"] = dict(cameras=False, depth_seg=False, meshes=None)
    envs = {k: make_env("metaworld_mt10", task, image_size=image_size, **kw) for k, kw in spec.items()}
    obs = {k: e.reset(init_state) for k, e in envs.items()}
    expert = make_expert(envs["eval/full"])
    seconds = dict.fromkeys(envs, 0.0)
    frames: dict[str, list[dict[str, np.ndarray]]] = {k: [] for k in envs}
    every = max(1, steps // snapshots)
    for k in range(steps):
        a = expert.act(obs["eval/full"])
        for name, env in envs.items():
            t = time.perf_counter()
            obs[name], *_ = env.step(a)
            seconds[name] += time.perf_counter() - t
            if (k + 1) % every == 0 and name.startswith("record/"):
                frames[name].append(obs[name])
    out: dict[str, Any] = {"legs": {n: {"steps_per_s": round(steps / s, 2), "ms_per_step": round(1000 * s / steps, 1)}
                                    for n, s in seconds.items()}}
    states = [o["sim_state"] for o in obs.values()]
    out["physics_identical"] = all(np.array_equal(states[0], s) for s in states)
    out["speedup"] = {mode: round(seconds[f"{mode}/full"] / seconds[f"{mode}/{lod}"], 2) for mode in ("eval", "record")}
    err: dict[str, float] = {}
    for cam in ("agentview_rgb", "eye_in_hand_rgb"):
        d = np.stack([np.abs(x[cam].astype(int) - y[cam].astype(int))
                      for x, y in zip(frames[f"record/{lod}"], frames["record/full"])])
        err[f"{cam}_mean_abs"] = round(float(d.mean()), 3)
        err[f"{cam}_pct_px_over_16"] = round(float(100 * (d.max(-1) > 16).mean()), 2)
    err["agentview_pct_seg_differs"] = round(float(100 * np.mean(
        [(x["agentview_seg"] != y["agentview_seg"]).mean() for x, y in zip(frames[f"record/{lod}"],
                                                                           frames["record/full"])])), 2)
    out[f"pixel_error_{lod}_vs_full"] = err
    for env in envs.values():
        env.close()
    return out


def run(tasks: list[str], image_size: int = 64, steps: int = 80, faces: int | None = None, init_state: int = 0,
        snapshots: int = 8) -> dict[str, Any]:
    from mindvla.sims.lod import DEFAULT_FACES

    res: dict[str, Any] = {"image_size": image_size, "steps": steps, "init_state": init_state,
                           "cpus": os.cpu_count(), "load_average_1min": os.getloadavg()[0], "tasks": {}}
    for task in tasks:
        res["tasks"][task] = _task(task, image_size, steps, faces or DEFAULT_FACES, init_state, snapshots)
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["reach-v3", "pick-place-v3"])
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--steps", type=int, default=80, help="steps per leg")
    p.add_argument("--faces", type=int, help="triangles per decimated mesh (default: the library's)")
    p.add_argument("--init-state", type=int, default=0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    res = run(args.tasks, args.image_size, args.steps, args.faces, args.init_state)
    if args.json:
        print(json.dumps(res, indent=1))
        return 0
    print(f"metaworld, {res['image_size']}², {res['steps']} steps per leg, {res['cpus']} CPUs, "
          f"load {res['load_average_1min']:.2f}")
    for task, r in res["tasks"].items():
        print(f"{task}: speed-up {r['speedup']}, physics identical {r['physics_identical']}")
        for name, leg in r["legs"].items():
            print(f"  {name:16s} {leg['steps_per_s']:7.2f} steps/s  {leg['ms_per_step']:6.1f} ms/step")
        for key, err in r.items():
            if key.startswith("pixel_error"):
                print(f"  {key}: {err}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
