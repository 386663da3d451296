"""``mindvla demos``: record scripted expert demonstrations (LIBERO-layout HDF5) and the expert table.

    mindvla demos --suite metaworld_mt10 --tasks all --per-task 50 --out demos/metaworld_mt10 --workers 2
    mindvla demos --suite libero_object --tasks 0,3 --per-task 20 --out demos/libero_object --with-depth-seg
    mindvla demos --suite metaworld_mt10 --tasks all --per-task 10 --out results/mt10 --table-only
"""

from __future__ import annotations

import argparse
import shlex
import sys

from mindvla.errors import UsageError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--suite", required=True, help="metaworld_mt10, metaworld, libero_spatial, libero_object, "
                   "libero_goal, libero_10 or libero_90")
    p.add_argument("--tasks", default="all", help="'all', indices (0,3) or task names (comma separated)")
    p.add_argument("--per-task", type=int, default=50, help="successful demos to keep per task "
                   "(with --table-only: attempts per task)")
    p.add_argument("--out", required=True, help="output directory: <task>.hdf5, experts.md, experts.csv")
    p.add_argument("--seed", type=int, default=0, help="base seed (episode a uses init state a, seed*1000003+a)")
    p.add_argument("--workers", type=int, default=1, help="worker processes (one task per worker)")
    p.add_argument("--with-depth-seg", action="store_true",
                   help="also record agentview depth, instance segmentation and object poses")
    p.add_argument("--image-size", type=int, default=128, help="square image size (pixels)")
    p.add_argument("--occlusion", type=float, default=None, metavar="F",
                   help="add a static occluder hiding fraction F of the target's agentview pixels")
    p.add_argument("--noise", type=float, default=None,
                   help="expert action noise std (default: metaworld 0.1, LIBERO the expert's own)")
    p.add_argument("--max-attempts", type=int, default=None, help="attempts cap per task (default 3N+5)")
    p.add_argument("--max-steps", type=int, default=None, help="episode step cap (default: the suite's)")
    p.add_argument("--table-only", "--no-cameras", dest="table_only", action="store_true",
                   help="render nothing, write no HDF5: N attempts per task, expert table only")


def _command(args: argparse.Namespace) -> str:
    """The command line that reproduces this run (for the report)."""
    parts = ["mindvla", "demos", "--suite", args.suite, "--tasks", args.tasks, "--per-task", str(args.per_task),
             "--out", args.out, "--seed", str(args.seed)]
    if args.workers != 1:
        parts += ["--workers", str(args.workers)]
    if args.image_size != 128:
        parts += ["--image-size", str(args.image_size)]
    for flag, v in (("--occlusion", args.occlusion), ("--noise", args.noise), ("--max-attempts", args.max_attempts),
                    ("--max-steps", args.max_steps)):
        if v is not None:
            parts += [flag, str(v)]
    parts += ["--with-depth-seg"] if args.with_depth_seg else []
    parts += ["--table-only"] if args.table_only else []
    return " ".join(shlex.quote(p) for p in parts)


def run(args: argparse.Namespace) -> int:
    from mindvla.demos import record_demos

    if args.occlusion is not None and not 0.0 < args.occlusion < 1.0:
        raise UsageError(f"--occlusion must be in (0, 1), got {args.occlusion}")
    if args.image_size < 8:
        raise UsageError(f"--image-size must be at least 8, got {args.image_size}")
    command = _command(args)
    report = record_demos(
        args.suite, args.tasks, args.per_task, args.out, seed=args.seed, workers=args.workers,
        with_depth_seg=args.with_depth_seg, image_size=args.image_size, cameras=not args.table_only,
        noise=args.noise, occlusion=args.occlusion, max_attempts=args.max_attempts, max_steps=args.max_steps,
        command=command)
    print(report.to_markdown(), end="")
    print(f"wrote {report.table_path}")
    short = [r.task for r in report.rows if not args.table_only and r.kept < args.per_task]
    if short:
        print(f"warning: fewer than {args.per_task} demos for: {', '.join(short)}", file=sys.stderr)
    return 0
