"""LIBERO simulation speed, side by side in one process: how each rendering choice pays, on the same states.

    python -m benchmarks.libero_speed                        # libero_goal, 64², 60 steps per leg
    python -m benchmarks.libero_speed --image-size 128 --steps 100 --json

Legs (one env each, all built first, then stepped in lockstep with the same seeded random actions from
the same init state; each leg's time counts only its own steps):

    before    full meshes, collision geoms drawn, every geom sent to GL (mindvla's rendering before dcee226);
              recording: the agentview depth in its own pass (before the depth was read from the segmentation pass)
    full      full meshes, collision geoms hidden (robosuite's and the official datasets' look)
    lod-N     decimated visual meshes drawn from a render-only model (the default up to 128²)
    lod-N-2pass  recording only: lod-N with the depth in its own pass (what one-pass depth saves)
    lod-N-nocull  lod-N sending every geom to GL, also those outside the camera's view (what culling saves)
    lod-N-readK  evaluation only: lod-N rendering only every K-th step (``--read-every``, default 3: the
              quick preset's chunk of 3 runs open-loop with a one-step history, so the harness renders only the
              frames the policy reads); what one simulated evaluation step costs in the harness
    physics   no camera at all (the floor)

Each leg is measured for evaluation (two RGB views per step) and for demo recording (two RGB views
plus agentview depth and segmentation per step). The pixel error of ``lod-N`` against ``full`` is measured
on the same states (six snapshots of the rollout): mean absolute difference (0-255) and the share of pixels
differing by more than 16 in some channel, per camera. The simulated states of all legs are compared
bit for bit (rendering must not change physics).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

import numpy as np


class _Leg:
    """One env of one rendering choice, stepped in lockstep with the others."""

    def __init__(self, task: str, image_size: int, init_state: int, *, cameras: bool, depth_seg: bool,
                 meshes: str | None, collision_geoms: bool, depth_pass: bool = False, cull: bool = True):
        from mindvla.sims.libero import LiberoEnv

        self.env = LiberoEnv("libero_goal", task, image_size=image_size, cameras=cameras, depth_seg=depth_seg,
                             meshes=meshes, collision_geoms=collision_geoms)
        if self.env._renderer is not None:
            self.env._renderer.cull = cull
        self.cameras, self.seconds, self.frames = cameras, 0.0, []
        self.depth_pass = depth_pass  # one more render: the depth pass observe() no longer makes
        self.env.reset(init_state)

    def step(self, action: np.ndarray, keep_frame: bool, render: bool = True) -> None:
        t = time.perf_counter()
        self.env.cameras = self.cameras and render  # as the harness skips a frame no policy reads
        obs, *_ = self.env.step(action)
        self.env.cameras = self.cameras
        if self.depth_pass:
            self.env._renderer.depth(self.env.sim.data._data, "agentview")
        self.seconds += time.perf_counter() - t
        if self.cameras and render and keep_frame:
            self.frames.append((obs["agentview_rgb"].copy(), obs["eye_in_hand_rgb"].copy()))


def _pixel_error(a: list[tuple[np.ndarray, np.ndarray]], b: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, float]:
    out = {}
    for i, cam in enumerate(("agentview", "eye_in_hand")):
        d = np.stack([np.abs(x[i].astype(int) - y[i].astype(int)) for x, y in zip(a, b)])
        out[f"{cam}_mean_abs"] = float(d.mean())
        out[f"{cam}_pct_px_over_16"] = float(100 * (d.max(-1) > 16).mean())
    return out


def run(task: str = "open_the_middle_drawer_of_the_cabinet", image_size: int = 64, steps: int = 60,
        faces: list[int] | None = None, seed: int = 0, init_state: int = 0, snapshots: int = 6,
        read_every: int = 3) -> dict[str, Any]:
    """Every leg's env is built first, then all are stepped in lockstep (one action, every leg), so a
    change of machine load hits every leg alike; per-leg time counts only its own ``env.step``."""
    from mindvla.sims.lod import DEFAULT_FACES, meshes_label

    lods = [meshes_label(f) for f in (faces or [DEFAULT_FACES])]
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, 7))
    kinds = {"before": ("full", True), "full": ("full", False), **{n: (n, False) for n in lods}}
    legs = {f"{mode}/{name}": _Leg(task, image_size, init_state, cameras=True, depth_seg=depth_seg, meshes=m,
                                   collision_geoms=c, depth_pass=depth_seg and name == "before",
                                   cull=name != "before")
            for mode, depth_seg in (("eval", False), ("record", True)) for name, (m, c) in kinds.items()}
    for mode, depth_seg in (("eval", False), ("record", True)):
        legs[f"{mode}/{lods[0]}-nocull"] = _Leg(task, image_size, init_state, cameras=True, depth_seg=depth_seg,
                                                meshes=lods[0], collision_geoms=False, cull=False)
    legs[f"record/{lods[0]}-2pass"] = _Leg(task, image_size, init_state, cameras=True, depth_seg=True,
                                           meshes=lods[0], collision_geoms=False, depth_pass=True)
    read = f"{lods[0]}-read{read_every}"
    legs[f"eval/{read}"] = _Leg(task, image_size, init_state, cameras=True, depth_seg=False, meshes=lods[0],
                                collision_geoms=False)
    legs["physics"] = _Leg(task, image_size, init_state, cameras=False, depth_seg=False, meshes=None,
                           collision_geoms=False)
    every = max(1, steps // snapshots)
    for k, a in enumerate(actions):
        for name, leg in legs.items():
            leg.step(a, keep_frame=(k + 1) % every == 0, render=name != f"eval/{read}" or k % read_every == 0)
    out: dict[str, Any] = {"task": task, "image_size": image_size, "steps": steps, "init_state": init_state,
                           "cpus": os.cpu_count(), "load_average_1min": os.getloadavg()[0], "legs": {}}
    for name, leg in legs.items():
        out["legs"][name] = {"steps_per_s": round(steps / leg.seconds, 2),
                             "ms_per_step": round(1000 * leg.seconds / steps, 1)}
    states = [leg.env.get_state() for leg in legs.values()]
    out["physics_identical"] = all(np.array_equal(states[0], s) for s in states)
    for mode in ("eval", "record"):
        base = legs[f"{mode}/before"].seconds
        names = ("full", *lods, f"{lods[0]}-nocull", *([f"{lods[0]}-2pass"] if mode == "record" else [read]))
        out[f"{mode}_speedup_vs_before"] = {n: round(base / legs[f"{mode}/{n}"].seconds, 2) for n in names}
    out["pixel_error_vs_full"] = {n: {k: round(v, 3) for k, v in _pixel_error(legs[f"eval/{n}"].frames,
                                                                            legs["eval/full"].frames).items()}
                                  for n in ("before", *lods)}
    for leg in legs.values():
        leg.env.close()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="open_the_middle_drawer_of_the_cabinet", help="libero_goal task")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--steps", type=int, default=60, help="steps per leg")
    p.add_argument("--faces", type=int, nargs="+", help="triangles per decimated mesh, one leg each "
                   "(default: the library's)")
    p.add_argument("--init-state", type=int, default=0)
    p.add_argument("--read-every", type=int, default=3, help="the read leg renders every K-th step (default 3: "
                   "the quick preset's open-loop chunk)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    res = run(args.task, args.image_size, args.steps, args.faces, init_state=args.init_state,
              read_every=args.read_every)
    if args.json:
        print(json.dumps(res, indent=1))
        return 0
    print(f"libero_goal {res['task']}, {res['image_size']}², {res['steps']} steps per leg, "
          f"{res['cpus']} CPUs, load {res['load_average_1min']:.2f}")
    for name, r in res["legs"].items():
        print(f"  {name:16s} {r['steps_per_s']:7.2f} steps/s  {r['ms_per_step']:6.1f} ms/step")
    print(f"  speed-up vs before: eval {res['eval_speedup_vs_before']}, record {res['record_speedup_vs_before']}")
    print(f"  physics identical across legs: {res['physics_identical']}")
    for name, err in res["pixel_error_vs_full"].items():
        print(f"  pixel error {name} vs full: {err}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
