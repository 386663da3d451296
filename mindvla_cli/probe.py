"""mindvla probe layerwise: leave-one-object-out linear probes of every layer (the seed's §IV-D).

    mindvla probe layerwise --runs runs/A0 runs/A6 --suite libero_object \\
        --demos demos/libero_object --supervision supervision/libero_object --out results/probe
    mindvla probe layerwise --runs runs/A6 --suite metaworld_mt10 --demos ... --supervision ... --alpha 1

Output (default RUN/probe/<suite> for one run): layerwise.csv (run, condition, layer, decodability and
retrieval mean and s.e.m. over folds, chance, ceiling), <run>.csv, layerwise_folds.csv, layerwise.png.
"""

from __future__ import annotations

import argparse
import sys

from mindvla.errors import UsageError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=["layerwise"], help="the probe to run")
    p.add_argument("--runs", nargs="+", required=True, metavar="RUN", help="run directories (frozen)")
    p.add_argument("--suite", required=True, help="suite the demos belong to (labels the output)")
    p.add_argument("--demos", required=True, help="the suite's demo dir (samples are its frames)")
    p.add_argument("--supervision", required=True, help="the suite's supervision dir (targets, descriptors)")
    p.add_argument("--out", help="output dir (default RUN/probe/<suite> for one run)")
    p.add_argument("--target", default="first", choices=["first", "active"],
                   help="frames whose active target is the task's first target (default) or any target")
    p.add_argument("--stride", type=int, default=2, help="every k-th frame of a demo")
    p.add_argument("--demos-per-task", type=int, default=10, help="demos read per task (0 = all)")
    p.add_argument("--max-frames-per-object", type=int, default=400, help="frames kept per object (0 = all)")
    p.add_argument("--alpha", type=float, help="fixed ridge strength (x trace(G)/d); default: inner CV")
    p.add_argument("--batch-size", type=int, default=32, help="windows per forward pass")
    p.add_argument("--device", default="cpu", help="torch device")


def run(args: argparse.Namespace) -> int:
    from mindvla.experiments.probe import probe_layerwise

    if args.stride < 1 or args.batch_size < 1 or args.demos_per_task < 0 or args.max_frames_per_object < 0:
        raise UsageError("--stride and --batch-size must be >= 1, --demos-per-task and "
                         "--max-frames-per-object >= 0")
    if args.alpha is not None and args.alpha <= 0:
        raise UsageError(f"--alpha must be > 0, got {args.alpha}")
    paths = probe_layerwise(args.runs, args.suite, args.demos, args.supervision, args.out, device=args.device,
                            target=args.target, stride=args.stride, demos_per_task=args.demos_per_task or None,
                            max_frames_per_object=args.max_frames_per_object or None, alpha=args.alpha,
                            batch_size=args.batch_size)
    sys.stdout.write(paths["csv"].read_text())
    print(f"wrote {paths['csv']}, {paths['folds']}, {paths['png']}", file=sys.stderr)
    return 0
