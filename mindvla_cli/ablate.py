"""mindvla ablate: the A0-A6 (+TC) ablation grid - train every variant alike, evaluate all on one plan.

    mindvla ablate --suite libero_object --demos demos/libero_object --supervision supervision/libero_object \\
        --out results/ablation                                   # all eight variants, tiny preset
    mindvla ablate --suite metaworld_mt10 --variants A0,A6 --set train.steps=500 --jobs 2 \\
        --demos demos/metaworld_mt10 --supervision supervision/metaworld_mt10 --out /tmp/grid
    mindvla ablate --suite libero_spatial,libero_object,libero_goal,libero_10 --demos demos \\
        --supervision supervision --out results/ablation         # several suites: <dir>/<suite>/
    mindvla ablate --out results/ablation --table-only           # rebuild the tables only

Output: OUT/runs/<variant>/ (run dirs, eval/<suite>/episodes.jsonl), OUT/ablation.csv, ablation.md,
ablation_paired.csv. Re-running resumes: trained variants and finished episodes are skipped.
"""

from __future__ import annotations

import argparse
import sys

from mindvla.errors import UsageError

ALL_VARIANTS = "A0,A1,A2,A3,A4,A5,A6,TC"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from mindvla.config import PRESETS

    p.add_argument("--suite", help="suite, or comma-separated suites (e.g. libero_object or "
                   "libero_spatial,libero_object)")
    p.add_argument("--variants", default=ALL_VARIANTS, help=f"comma-separated variants (default {ALL_VARIANTS})")
    p.add_argument("--preset", default="tiny", choices=sorted(PRESETS), help="config preset of every variant")
    p.add_argument("--init", metavar="CKPT", help="checkpoint every variant starts from (default: the "
                   "identical seeded initialisation)")
    p.add_argument("--demos", help="demo dir (several suites: the dir holding <suite>/)")
    p.add_argument("--supervision", help="supervision dir (several suites: the dir holding <suite>/)")
    p.add_argument("--out", required=True, help="grid directory")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override applied to every variant (repeatable)")
    p.add_argument("--jobs", type=int, default=1, help="variants trained/evaluated at once (capped by free memory)")
    ev = p.add_argument_group("evaluation (the identical plan of every variant)")
    ev.add_argument("--tasks", nargs="+", help="only these tasks")
    ev.add_argument("--protocol", default="dreamvla", help="LIBERO protocol: dreamvla or openvla")
    ev.add_argument("--rollouts-per-task", type=int, help="episodes per task (overrides the protocol)")
    ev.add_argument("--max-steps", type=int, help="step cap per episode (overrides the protocol)")
    ev.add_argument("--chains", type=int, help="chains suite: the first N of the fixed 1000 chains")
    ev.add_argument("--workers", type=int, default=1, help="simulator worker processes per evaluation")
    ev.add_argument("--image-size", type=int, help="rendered image size (square; default: the training demos')")
    ev.add_argument("--seed", type=int, default=0, help="evaluation plan seed")
    ev.add_argument("--init-stream", choices=["benchmark", "validation"], default="benchmark",
                    help="evaluate on the benchmark's init states (default) or on validation placements")
    p.add_argument("--table-only", action="store_true", help="only rebuild the tables from finished episodes")


def run(args: argparse.Namespace) -> int:
    from mindvla.experiments.ablate import parse_variants, run_ablation, tables_only

    if args.table_only:
        paths = tables_only(args.out)
        sys.stdout.write(paths["md"].read_text())
        return 0
    for name in ("suite", "demos"):
        if not getattr(args, name):
            raise UsageError(f"--{name} is required")
    if args.jobs < 1 or args.workers < 0:
        raise UsageError("--jobs must be >= 1 and --workers >= 0")
    suites = [s.strip() for s in args.suite.split(",") if s.strip()]
    paths = run_ablation(
        suites, parse_variants(args.variants), args.demos, args.out, supervision=args.supervision,
        preset=args.preset, overrides=args.overrides, init=args.init, tasks=args.tasks, protocol=args.protocol,
        rollouts_per_task=args.rollouts_per_task, chains=args.chains, max_steps=args.max_steps, seed=args.seed,
        jobs=args.jobs, workers=args.workers, image_size=args.image_size, init_stream=args.init_stream)
    sys.stdout.write(paths["md"].read_text())
    print(f"tables: {paths['csv']}, {paths['md']}, {paths['paired']}", file=sys.stderr)
    return 0
