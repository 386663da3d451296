"""Evaluation throughput: N simulator workers sharing one batched policy server vs one policy copy per worker.

    mindvla bench server-throughput --run runs/a6 --workers 4 [--json]
    mindvla bench server-throughput --workers 4          # no --run: a tiny random-weight run (labelled so)

Both legs run the same plan entries in one invocation. ``shared``: one ``PolicyServer`` (batched forward
passes) in this process, ``run_plan`` with N spawned simulator workers talking to it through ``RemotePolicy``.
``per_worker``: N processes, each evaluating its shard of the plan with its own in-process copy of the policy
and its simulator inline. Reported: wall seconds, simulated steps per second, the policy's share of wall
time (shared: the server's forward-pass seconds; per worker: the mean share over the N processes), the
mean batch size the server saw, and the ratio of the two legs' steps per second.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def _tiny_run(root: Path, suite: str, tasks: list[str], image_size: int) -> Path:
    """Random weights after one training step on one scripted demo per task (shape-correct, not trained)."""
    from mindvla.config import make_config
    from mindvla.demos import record_demos
    from mindvla.train import train

    record_demos(suite, tasks, per_task=1, out_dir=root / "demos", image_size=image_size, progress=False)
    cfg = make_config("tiny", "A0", [f"model.image_size={image_size}", "model.history=1", "train.steps=1",
                                     "train.batch_size=2", "train.log_every=1"])
    train(cfg, root / "demos", root / "run")
    return root / "run"


def _timed(fn: Any, spent: list[float]) -> Any:
    """``fn`` that adds its wall seconds to ``spent[0]``."""
    def wrapper(*args: Any) -> Any:
        t = time.perf_counter()
        try:
            return fn(*args)
        finally:
            spent[0] += time.perf_counter() - t

    return wrapper


def _shard(args: argparse.Namespace) -> None:
    """One per-worker process: its shard with its own policy copy, simulator in process; prints JSON."""
    import torch

    torch.set_num_threads(1)
    from mindvla.evaluation.protocols import build_plan, plan_hash, shard
    from mindvla.evaluation.rollout import run_plan
    from mindvla.policies.learned import load_policy

    i, n = (int(x) for x in args.shard_of.split("/"))
    plan = build_plan(args.suite, tasks=args.tasks, rollouts_per_task=args.episodes, max_steps=args.max_steps)
    policy = load_policy(args.run)
    spent = [0.0]
    policy.act = _timed(policy.act, spent)  # type: ignore[method-assign]
    with tempfile.TemporaryDirectory(prefix="mindvla-bench-") as d:
        t0 = time.perf_counter()
        recs = run_plan(policy, args.suite, shard(plan, i, n), d, plan_hash=plan_hash(plan), full_plan=plan,
                        shard=(i, n), workers=0, progress=False)
        wall = time.perf_counter() - t0
    print(json.dumps({"wall_s": wall, "policy_s": spent[0], "steps": sum(int(r["steps"]) for r in recs)}))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", help="run directory (default: a tiny random-weight run built here)")
    ap.add_argument("--suite", default="metaworld_mt10")
    ap.add_argument("--tasks", nargs="+", default=["drawer-close-v3", "button-press-topdown-v3"])
    ap.add_argument("--episodes", type=int, default=4, help="episodes per task")
    ap.add_argument("--max-steps", type=int, default=60)
    ap.add_argument("--workers", type=int, default=4)
    ap.add_argument("--shard-of", help=argparse.SUPPRESS)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.shard_of:
        _shard(args)
        return 0

    import torch

    torch.set_num_threads(1)
    from mindvla.evaluation.heldout import training_render
    from mindvla.evaluation.protocols import build_plan, plan_hash
    from mindvla.evaluation.rollout import run_plan
    from mindvla.policies.learned import load_policy
    from mindvla.policies.remote import PolicyServer, RemotePolicy

    with tempfile.TemporaryDirectory(prefix="mindvla-bench-") as tmp:
        label = args.run or "tiny random-weight run (1 training step; shapes only, not a trained policy)"
        run = Path(args.run) if args.run else _tiny_run(Path(tmp), args.suite, args.tasks, 64)
        size = int((training_render(run) or {}).get("image_size", 128))
        plan = build_plan(args.suite, tasks=args.tasks, rollouts_per_task=args.episodes, max_steps=args.max_steps)

        server = PolicyServer(load_policy(run), "127.0.0.1", 0, images="upright")
        server.start_in_thread()
        infer = [0.0]
        server._serve_batch = _timed(server._serve_batch, infer)  # type: ignore[method-assign]
        try:
            with tempfile.TemporaryDirectory(prefix="mindvla-bench-") as d:
                t0 = time.perf_counter()
                recs = run_plan(RemotePolicy(f"ws://127.0.0.1:{server.port}"), args.suite, plan, d,
                                plan_hash=plan_hash(plan), workers=args.workers, image_size=size, progress=False)
                shared_wall = time.perf_counter() - t0
        finally:
            server.stop()
        shared = {"wall_s": round(shared_wall, 2), "steps": sum(int(r["steps"]) for r in recs),
                  "policy_share": round(infer[0] / shared_wall, 4),
                  "mean_batch": round(sum(server.batch_sizes) / max(len(server.batch_sizes), 1), 2)}

        cmd = [sys.executable, "-m", "benchmarks.server_throughput", "--run", str(run), "--suite", args.suite,
               "--tasks", *args.tasks, "--episodes", str(args.episodes), "--max-steps", str(args.max_steps)]
        t0 = time.perf_counter()
        procs = [subprocess.Popen([*cmd, "--shard-of", f"{i}/{args.workers}"], stdout=subprocess.PIPE, text=True,
                                  env=dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl")))
                 for i in range(args.workers)]
        parts = [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in procs]
        per_wall = time.perf_counter() - t0
        per = {"wall_s": round(per_wall, 2), "steps": sum(p["steps"] for p in parts),
               "policy_share": round(sum(p["policy_s"] / p["wall_s"] for p in parts) / len(parts), 4)}

    out = {"suite": args.suite, "tasks": args.tasks, "episodes": len(plan), "workers": args.workers,
           "policy": label, "image_size": size, "shared_server": shared, "per_worker": per,
           "speedup_shared_vs_per_worker": round((shared["steps"] / shared_wall) / (per["steps"] / per_wall), 2),
           "cpus": os.cpu_count()}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"{out['episodes']} episodes of {args.suite}, {args.workers} simulator workers, policy: {label}")
        for k in ("shared_server", "per_worker"):
            r = out[k]
            print(f"  {k:14s} {r['wall_s']:8.2f} s  {r['steps'] / r['wall_s']:7.1f} steps/s  "
                  f"policy {100 * r['policy_share']:.1f}% of wall" + (f", mean batch {r['mean_batch']}"
                                                                      if "mean_batch" in r else ""))
        print(f"  shared server / per-worker copies: {out['speedup_shared_vs_per_worker']:.2f}x steps per second")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
