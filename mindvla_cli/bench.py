"""mindvla bench: the whole chain at a named scale, or one performance benchmark.

    mindvla bench --scale quick --out results/quick              # demos -> supervision -> train -> eval -> tables
    mindvla bench --scale paper --out results/paper --demos-root /data/libero
    mindvla bench latency [--presets tiny,paper] [--json]          # base vs Mind-VLA action-chunk latency
    mindvla bench train-overhead [--json]                          # base, A0 (queries), Mind-VLA, online VGGT
    mindvla bench eval-throughput [--json]                         # harness vs serial loop
    mindvla bench libero-speed [--json]                            # LIBERO steps/s per rendering choice
    mindvla bench metaworld-speed [--json]                         # metaworld steps/s: full vs decimated meshes
    mindvla bench gpu-throughput [--json]                          # paper preset bf16 step throughput and MFU (GPU)
    mindvla bench server-throughput [--run R] [--json]             # one batched policy server vs a copy per worker
"""

from __future__ import annotations

import argparse
import importlib

BENCHMARKS = {
    "latency": "benchmarks.latency",
    "train-overhead": "benchmarks.train_overhead",
    "eval-throughput": "benchmarks.eval_throughput",
    "libero-speed": "benchmarks.libero_speed",
    "metaworld-speed": "benchmarks.metaworld_speed",
    "gpu-throughput": "benchmarks.gpu_throughput",
    "server-throughput": "benchmarks.server_throughput",
}


# the names of mindvla.experiments.bench.SCALES (kept here so that --help does not import torch; a test compares)
SCALE_NAMES = ["quick", "libero-goal", "paper"]
# mindvla.experiments.libero.STAGES and DEFAULT_STAGES, likewise
LIBERO_STAGES = ["demos", "supervision", "main", "chains", "validation", "grid", "occlusion", "probe"]
LIBERO_DEFAULT_STAGES = ["demos", "supervision", "main"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("benchmark", nargs="?", choices=sorted(BENCHMARKS), help="a performance benchmark to run "
                   "(its own --help lists its options); omit it to run --scale")
    p.add_argument("args", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    p.add_argument("--scale", choices=SCALE_NAMES, help="run the whole chain at this scale")
    p.add_argument("--out", default=None, help="results folder (default results/<scale>)")
    p.add_argument("--work", default=None, help="folder for demos, supervision and runs (default <out>/work)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seeds", help="comma-separated seeds: quick, each into <out>/seed<k>, then <out>/seeds.md "
                   "over every seed there (rates, mean, pooled paired test); libero-goal, the training seeds "
                   "--only main runs (default: the first of the scale's)")
    p.add_argument("--only", help=f"libero-goal: comma-separated stages to run ({', '.join(LIBERO_STAGES)}; "
                   f"default {','.join(LIBERO_DEFAULT_STAGES)}); the tables are rewritten after any")
    p.add_argument("--grid-variants", help="libero-goal, --only grid: only these of the grid's variants "
                   "(comma-separated, in this order; e.g. A1,A3); a later invocation adds the rest to the same grid")
    p.add_argument("--demos-root", default=None, help="paper scale: folder with <suite>/*.hdf5 demos")
    for name, what in (("vggt", "VGGT checkpoint"), ("vae", "VAE (diffusers AutoencoderKL) directory"),
                       ("sam3", "SAM 3 directory (candidates)"), ("clip", "CLIP directory (ranking, text encoder)"),
                       ("qwen", "Qwen directory (instruction parser)")):
        p.add_argument(f"--{name}", help=f"paper scale: local {what}, recorded in every run (default: embedded "
                       "stand-ins, labelled as such)")
    p.add_argument("--dry-run", action="store_true", help="paper scale: print the plan and its cost estimated "
                   "from training and simulator step times measured on this machine; run nothing")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override applied to every training run")
    p.add_argument("--scale-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="change one field of the scale (e.g. libero_demos=80; recorded in the results' manifest); "
                        "use another --out and --work for a changed scale")


def run(args: argparse.Namespace) -> int:
    from mindvla.errors import UsageError

    if args.benchmark:
        mod = importlib.import_module(BENCHMARKS[args.benchmark])
        return int(mod.main(args.args) or 0)
    if not args.scale:
        raise UsageError(f"give --scale {'|'.join(SCALE_NAMES)} or a benchmark name ({', '.join(sorted(BENCHMARKS))})")
    from mindvla.experiments.bench import run_bench

    out = args.out or f"results/{args.scale}"
    seeds = None
    if args.seeds:
        try:
            seeds = [int(x) for x in args.seeds.split(",")]
        except ValueError:
            raise UsageError(f"--seeds must be comma-separated integers, got {args.seeds!r}") from None
    res = run_bench(args.scale, out, work=args.work, seed=args.seed, demos_root=args.demos_root,
                    overrides=args.overrides, seeds=seeds, only=args.only,
                    teachers={k: getattr(args, k) for k in ("vggt", "vae", "sam3", "clip", "qwen")},
                    dry_run=args.dry_run, scale_set=args.scale_set,
                    grid_variants=args.grid_variants.split(",") if args.grid_variants else None)
    if args.dry_run:
        return 0
    print(f"wrote {res['out']}/" + ("seeds.md" if args.scale == "quick" else "README.md"))
    return 0
