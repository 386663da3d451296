"""Evaluation throughput: the harness (workers, envs kept per task, batched policy) vs a serial loop.

    python -m benchmarks.eval_throughput                                  # metaworld, expert, 2 workers
    python -m benchmarks.eval_throughput --tasks drawer-close-v3 reach-v3 --episodes 4 --workers 4 --json
    python -m benchmarks.eval_throughput --run runs/tiny --suite libero_goal --episodes 2

The serial loop is how the public LIBERO evaluation scripts do it: one env, rebuilt for every episode,
one policy call per step with batch 1, rendering every step with full meshes (the harness draws as the
run's training demos were drawn, by default decimated meshes: LIBERO demos since dcee226, metaworld since
830b8f7; the two legs' images differ by the pixel error ``benchmarks/libero_speed.py`` / ``metaworld_speed.py``
report). Both run the same plan
entries (same init states and seeds) in one invocation, so the ratio is measured on the same machine at the same time.
Cameras are rendered in both even for the expert (``needs_images``), so the simulator work is the same.
With ``--run`` the serial loop runs again drawing as the run's demos were drawn (``serial_run_render``: the same
pixels, so the same outcomes where the policy is seeded per episode, as both legs seed it), and a leg runs the
harness rendering every frame (``skip_unread_frames=False``): the
ratio to the default harness is what skipping the frames a one-step-history policy never reads buys.
The speed-up is per simulated step (a stochastic policy samples differently in batch 1 and batched,
so episodes may end at other steps); the wall-time ratio is reported too. "Policy share" is the
fraction of wall time spent inside ``policy.act`` (for the expert: the expert's
action; in the harness the expert runs inside the workers, so its share there is the main-process side).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from typing import Any

import numpy as np


class Timed:
    """A policy proxy that sums the wall time of ``act`` and always asks for camera images."""

    needs_images = True

    def __init__(self, policy: Any):
        self.policy = policy
        self.seconds = 0.0
        self.calls = 0
        for k in ("action_dim", "state_dim", "checkpoint_hash", "config", "needs_expert"):
            if hasattr(policy, k):
                setattr(self, k, getattr(policy, k))
        for k in ("reset_env", "needs_frame"):
            if hasattr(policy, k):
                setattr(self, k, getattr(policy, k))

    def reset(self, batch_size: int) -> None:
        self.policy.reset(batch_size)

    def act(self, obs_batch: list[dict[str, Any]]) -> np.ndarray:
        t = time.perf_counter()
        out = self.policy.act(obs_batch)
        self.seconds += time.perf_counter() - t
        self.calls += 1
        return out


def serial_loop(policy: Any, suite: str, entries: list[dict[str, Any]], image_size: int,
                render: dict[str, Any] | None = None) -> dict[str, Any]:
    """One env rebuilt per episode, one policy call per step (batch 1), the policy seeded per episode as the
    harness seeds it; ``render``: draw as these settings say (the run's demos) instead of full meshes."""
    from mindvla.seeding import stable_seed
    from mindvla.sims.chains import GoalView, goal_of
    from mindvla.sims.suites import get_suite

    spec = get_suite(suite)

    needs_expert = getattr(policy, "needs_expert", False)
    policy_s, steps, results = 0.0, 0, []
    t0 = time.perf_counter()
    for e in entries:
        kw = {"meshes": "full"}  # the public scripts draw the simulator's full meshes
        if render is not None:
            kw = {k: render[k] for k in ("meshes", "collision_geoms") if k in render}
        env = spec.make_env(e.get("task"), image_size=image_size, occlusion=e.get("occlusion"), **kw)
        obs = env.reset(e["init_state"], e["seed"])
        for _ in range(e["wait_steps"]):
            obs, *_ = env.step(spec.noop_action())
        expert = None
        if needs_expert:  # seeded from the plan entry, as in the harness
            expert = spec.make_expert(GoalView(env, goal_of(e["subtasks"][0])) if spec.chained else env)
            expert.reset(obs, seed=int(e["seed"]))
        policy.reset(1)
        if hasattr(policy, "reset_env"):  # the episode's own seed, as the harness gives it
            policy.reset_env(0, seed=stable_seed("policy", e["seed"], 0))
        ok, t = False, 0
        sub = 0
        while t < e["max_steps"]:
            tp = time.perf_counter()
            if expert is not None:
                obs["expert_action"] = expert.act(obs)
            obs["eval_task"], obs["eval_episode"] = e.get("task"), e.get("episode")
            a = policy.act([obs])[0]
            policy_s += time.perf_counter() - tp
            obs, _, ok, info = env.step(a)
            t += 1
            steps += 1
            if spec.chained:  # serial chains: first subtask only is enough for a throughput figure
                ok = env.check_predicates(goal_of(e["subtasks"][sub]))
            if ok:
                break
        results.append((e.get("task"), e.get("episode"), bool(ok), t))
        env.close()
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "policy_s": policy_s, "steps": steps, "results": results}


def harness(policy: Any, suite: str, entries: list[dict[str, Any]], workers: int, image_size: int,
            skip_unread_frames: bool = True) -> dict[str, Any]:
    from mindvla.evaluation.protocols import plan_hash
    from mindvla.evaluation.rollout import run_plan

    timed = Timed(policy)
    with tempfile.TemporaryDirectory(prefix="mindvla-bench-") as d:
        t0 = time.perf_counter()
        recs = run_plan(timed, suite, entries, d, plan_hash=plan_hash(entries), workers=workers,
                        image_size=image_size, progress=False, skip_unread_frames=skip_unread_frames)
        wall = time.perf_counter() - t0
    order = {(e.get("task"), e.get("episode")): i for i, e in enumerate(entries)}
    results = sorted(((r.get("task"), r.get("episode"), bool(r["success"]), int(r["steps"])) for r in recs),
                     key=lambda x: order[(x[0], x[1])])
    return {"wall_s": wall, "policy_s": timed.seconds, "steps": sum(r[3] for r in results), "results": results}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="metaworld_mt10")
    ap.add_argument("--tasks", nargs="+", help="default: drawer-close and button-press-topdown on metaworld "
                    "(short expert episodes), else the suite's first two tasks")
    ap.add_argument("--episodes", type=int, default=3, help="episodes per task")
    ap.add_argument("--max-steps", type=int, help="step cap per episode (default: the protocol's)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--run", help="run directory (default: the suite's scripted expert)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from mindvla.evaluation.protocols import build_plan, task_names
    from mindvla.policies import make_policy
    from mindvla.sims.suites import get_suite

    if not args.tasks:
        args.tasks = (["drawer-close-v3", "button-press-topdown-v3"] if get_suite(args.suite).simulator == "metaworld"
                      else task_names(args.suite)[:2])
    entries = build_plan(args.suite, tasks=args.tasks, rollouts_per_task=args.episodes, max_steps=args.max_steps)
    policy = make_policy(run=args.run, policy=None if args.run else "expert")
    serial_policy = Timed(policy)
    s = serial_loop(serial_policy, args.suite, entries, args.image_size)
    h = harness(policy, args.suite, entries, args.workers, args.image_size)
    s_run = None
    if args.run:  # the same serial loop drawing as the run's demos: what the harness alone buys, same pixels
        from mindvla.evaluation.heldout import training_render

        serial_policy.seconds = 0.0
        s_run = serial_loop(serial_policy, args.suite, entries, args.image_size, render=training_render(args.run))
    # a learned policy reads one frame per chunk (one-step history): the same harness rendering every frame
    h_all = harness(policy, args.suite, entries, args.workers, args.image_size, skip_unread_frames=False) \
        if args.run else None
    def figures(r: dict[str, Any]) -> dict[str, Any]:
        return {"wall_s": round(r["wall_s"], 2), "steps": r["steps"],
                "steps_per_s": round(r["steps"] / r["wall_s"], 1),
                "policy_share": round(r["policy_s"] / r["wall_s"], 4)}

    out = {
        "suite": args.suite, "tasks": args.tasks, "episodes": len(entries), "workers": args.workers,
        "policy": args.run or "expert", "image_size": args.image_size,
        "serial": figures(s), "harness": figures(h),
        # per simulated step: a stochastic policy may end episodes at other steps in the two runs
        "speedup": round((h["steps"] / h["wall_s"]) / (s["steps"] / s["wall_s"]), 2),
        "wall_ratio": round(s["wall_s"] / h["wall_s"], 2),
        "same_outcomes": s["results"] == h["results"],
    }
    if s_run is not None:
        out["serial_run_render"] = figures(s_run)
        out["speedup_vs_serial_run_render"] = round((h["steps"] / h["wall_s"]) / (s_run["steps"] / s_run["wall_s"]), 2)
        out["same_outcomes_vs_serial_run_render"] = s_run["results"] == h["results"]
    if h_all is not None:
        out["harness_every_frame"] = figures(h_all)
        out["frame_skip_speedup"] = round((h["steps"] / h["wall_s"]) / (h_all["steps"] / h_all["wall_s"]), 2)
        out["frame_skip_same_outcomes"] = h["results"] == h_all["results"]
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"{out['episodes']} episodes of {args.suite} ({out['policy']}), {args.workers} workers")
        for k in ("serial", "harness"):
            r = out[k]
            print(f"  {k:8s} {r['wall_s']:8.2f} s  {r['steps_per_s']:7.1f} steps/s  "
                  f"policy {100 * r['policy_share']:.1f}%")
        print(f"  speed-up {out['speedup']:.2f}x per step ({out['wall_ratio']:.2f}x wall); "
              f"same outcomes: {out['same_outcomes']}")
        if s_run is not None:
            r = out["serial_run_render"]
            print(f"  serial drawing as the run's demos {r['wall_s']:.2f} s, {r['steps_per_s']:.1f} steps/s: harness "
                  f"{out['speedup_vs_serial_run_render']:.2f}x; same outcomes: "
                  f"{out['same_outcomes_vs_serial_run_render']}")
        if h_all is not None:
            r = out["harness_every_frame"]
            print(f"  harness rendering every frame {r['wall_s']:.2f} s, {r['steps_per_s']:.1f} steps/s: skipping "
                  f"unread frames {out['frame_skip_speedup']:.2f}x; same outcomes: {out['frame_skip_same_outcomes']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
