"""mindvla eval: seeded evaluation (LIBERO protocol, CALVIN-style chains, metaworld) and its tables.

    mindvla eval --run runs/tiny --suite libero_goal                 # DreamVLA protocol, 20 x 10 episodes
    mindvla eval --run runs/tiny --suite libero_goal --protocol openvla
    mindvla eval --run runs/tiny --suite chains --chains 100 --workers 4
    mindvla eval --policy expert --suite metaworld_mt10 --rollouts-per-task 2 --out /tmp/ev
    mindvla eval --policy replay:demos/metaworld_mt10 --suite metaworld_mt10
    mindvla eval --suite chains --plan --shard 0/4                  # print the plan, run nothing
    torchrun --nproc-per-node 4 -m mindvla_cli eval --run runs/tiny --suite libero_10
    mindvla eval table runs/a0 runs/a6 --layout libero
    mindvla eval table --compare runs/a0/eval/libero_goal runs/a6/eval/libero_goal

Output (default RUN_DIR/eval/<suite>[-occ<F>]/): episodes.jsonl, summary.json, table.csv, table.md,
videos/, rrd/. Re-running the same command resumes: finished episodes are skipped.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from mindvla.errors import UsageError


def add_arguments(p: argparse.ArgumentParser) -> None:
    from mindvla.evaluation.protocols import PROTOCOLS, SUITES
    from mindvla.evaluation.tables import LAYOUTS

    p.add_argument("action", nargs="*", metavar="table RUN_DIR",
                   help="'table RUN_DIR...' rebuilds tables from episodes.jsonl (no simulation)")
    src = p.add_argument_group("policy (one of)")
    src.add_argument("--run", help="run directory whose last checkpoint is evaluated")
    src.add_argument("--checkpoint", help="checkpoint of --run to use instead of 'last' (name or path)")
    src.add_argument("--policy", help="'expert' (the suite's scripted expert), 'replay:DEMO_HDF5' "
                     "(open-loop replay of demo actions; a file or a folder of <task>.hdf5) or "
                     "'ws://HOST:PORT[?replan=N]' (a policy server speaking openpi's protocol)")
    p.add_argument("--suite", help=f"one of: {', '.join(SUITES)}")
    p.add_argument("--tasks", nargs="+", help="only these tasks (chains: chains starting with them)")
    p.add_argument("--protocol", default="dreamvla", help=f"LIBERO protocol: {', '.join(PROTOCOLS)}")
    p.add_argument("--rollouts-per-task", type=int, help="episodes per task (overrides the protocol)")
    p.add_argument("--max-steps", type=int, help="step cap per episode, per chain subtask (overrides the protocol)")
    p.add_argument("--chains", type=int, help="evaluate the first N of the fixed 1000 chains")
    p.add_argument("--occlusion", type=float, help="occluded fraction F of the target (sims' occlusion variant)")
    p.add_argument("--workers", type=int, default=1, help="simulator worker processes (0 = in this process)")
    p.add_argument("--shard", help="i/n: evaluate the i-th of n disjoint parts of the plan")
    p.add_argument("--plan", action="store_true", help="print the plan as JSON lines and run nothing")
    p.add_argument("--videos", type=int, default=0, metavar="K", help="MP4 of the first K episodes")
    p.add_argument("--rrd", action="store_true", help="also rerun recordings of those K episodes")
    p.add_argument("--image-size", type=int, help="rendered image size (square; default: the run's training "
                   "demos' size, which is the only size a run accepts; 128 for expert / replay)")
    p.add_argument("--allow-train-init-states", action="store_true",
                   help="evaluate even where a training demo started on a planned init state (a deliberate "
                        "fitting check; recorded in heldout.json and summary.json)")
    p.add_argument("--device", default="cpu", help="torch device of the policy")
    p.add_argument("--out", help="output folder (default RUN_DIR/eval/<suite>)")
    p.add_argument("--seed", type=int, default=0, help="global seed the per-episode seeds derive from")
    p.add_argument("--init-stream", choices=["benchmark", "validation"], default="benchmark",
                   help="where episodes start: the benchmark's init states (the protocol, default) or fresh "
                        "validation placements (choose scales and settings there, never on the protocol's plan)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    tab = p.add_argument_group("tables (eval table ...)")
    tab.add_argument("--layout", help=f"table layout: {', '.join(LAYOUTS)} (default: from the suites)")
    tab.add_argument("--compare", nargs=2, metavar=("A", "B"), help="exact McNemar test between two runs")
    tab.add_argument("--json", action="store_true", help="print the summaries / comparison as JSON")


def run(args: argparse.Namespace) -> int:
    if args.action:
        if args.action[0] != "table":
            raise UsageError(f"unknown eval action {args.action[0]!r}; valid: table")
        return _table(args, args.action[1:])
    if args.compare:
        return _table(args, [])
    return _evaluate(args)


def _table(args: argparse.Namespace, paths: list[str]) -> int:
    from mindvla.evaluation import tables

    if args.compare:
        a, b = args.compare
        res = tables.compare(tables.load_records(a), tables.load_records(b))
        out = tables.dump_json(res) if args.json else tables.compare_text(tables.run_label(a), tables.run_label(b), res)
        sys.stdout.write(out)
        if not paths:
            return 0
    if not paths:
        raise UsageError("eval table needs at least one RUN_DIR (or evaluation folder)")
    csv_text, md, summaries = tables.build_tables(paths, args.layout)
    if args.out:
        from mindvla.runs import atomic_write_text

        atomic_write_text(Path(args.out) / "table.csv", csv_text)
        atomic_write_text(Path(args.out) / "table.md", md)
    sys.stdout.write(tables.dump_json(summaries) if args.json else md)
    return 0


def _default_out(args: argparse.Namespace) -> Path:
    name = args.suite + (f"-occ{args.occlusion:g}" if args.occlusion is not None else "")
    name += "-validation" if args.init_stream == "validation" else ""
    if args.run:
        return Path(args.run) / "eval" / name
    if args.policy.startswith(("ws://", "wss://")):
        from urllib.parse import urlparse

        u = urlparse(args.policy)
        who = f"remote_{u.hostname}_{u.port or 8000}"
    else:
        who = "expert" if args.policy == "expert" else "replay_" + Path(args.policy.split(":", 1)[-1]).stem
    return Path("runs") / who / "eval" / name


def _evaluate(args: argparse.Namespace) -> int:
    from mindvla.evaluation import protocols as P

    if not args.suite:
        raise UsageError(f"--suite is required; valid: {', '.join(P.SUITES)}")
    P.check_suite(args.suite)
    if args.protocol not in P.PROTOCOLS:
        raise UsageError(f"unknown protocol {args.protocol!r}; valid: {', '.join(P.PROTOCOLS)}")
    if args.workers < 0 or args.videos < 0:
        raise UsageError("--workers and --videos must be >= 0")
    if args.occlusion is not None and not 0.0 < args.occlusion < 1.0:
        raise UsageError(f"--occlusion must be in (0, 1), got {args.occlusion}")
    plan = P.build_plan(args.suite, tasks=args.tasks, protocol=args.protocol,
                        rollouts_per_task=args.rollouts_per_task, chains=args.chains, max_steps=args.max_steps,
                        occlusion=args.occlusion, seed=args.seed, init_stream=args.init_stream)
    i, n = P.parse_shard(args.shard)
    part = P.shard(plan, i, n)
    phash = P.plan_hash(plan)
    if args.plan:
        for line in P.plan_lines(part):
            print(line)
        print(f"# plan {phash}: {len(plan)} entries, shard {i}/{n} has {len(part)}", file=sys.stderr)
        return 0

    from mindvla.evaluation.runner import evaluate
    from mindvla.policies import make_policy

    if args.checkpoint and not args.run:
        raise UsageError("--checkpoint needs --run")
    policy = make_policy(args.run, args.policy, device=args.device, checkpoint=args.checkpoint, seed=args.seed)
    out = Path(args.out) if args.out else _default_out(args)
    records = evaluate(policy, args.suite, plan, out, part=(i, n), protocol=args.protocol,
                       label=args.policy or "run", workers=args.workers, videos=args.videos, rrd=args.rrd,
                       image_size=args.image_size, progress=False if args.no_progress else None,
                       allow_train_init_states=args.allow_train_init_states)
    if int(os.environ.get("RANK", "0")) != 0:
        return 0
    sys.stdout.write((out / "table.md").read_text())
    print(f"{len(records)} episodes in {out / 'episodes.jsonl'}", file=sys.stderr)
    return 0
