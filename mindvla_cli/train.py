"""mindvla train: train a Mind-VLA (or base) policy into a run directory.

    mindvla train --preset tiny --demos demos/libero_object --supervision supervision/libero_object \\
        --run-dir runs/tiny_a6 --variant A6 --set train.steps=3000
    mindvla train --demos demos/libero_object --run-dir runs/tiny_a6 --resume      # continue it
    torchrun --nproc-per-node 2 -m mindvla_cli train ...                            # DDP, same flags
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mindvla import config as C


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--demos", required=True, metavar="DIR", help="directory of LIBERO-layout *.hdf5 demos")
    p.add_argument("--supervision", metavar="DIR", help="supervision directory (mindvla supervise build); "
                   "needed for L_tri / L_geo")
    p.add_argument("--run-dir", required=True, metavar="DIR", help="run directory to create (or resume)")
    p.add_argument("--preset", choices=sorted(C.PRESETS), help="config preset (default tiny; on --resume "
                   "the run's config.json is used unless a config is given)")
    p.add_argument("--config", metavar="FILE", help="JSON config file (instead of --preset)")
    p.add_argument("--variant", choices=list(C.VARIANTS), help="ablation variant: " + "; ".join(
        f"{k} {v}" for k, v in C.VARIANT_DESCRIPTIONS.items()))
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override a config field, e.g. --set train.steps=500 (repeatable)")
    p.add_argument("--resume", action="store_true", help="continue the run in --run-dir from its last "
                   "checkpoint (the config must equal its config.json)")
    p.add_argument("--stop-at", type=int, metavar="STEP", help="stop (with a checkpoint) after this step, "
                   "e.g. to fit a time-limited job; continue with --resume")
    p.add_argument("--device", help="torch device (default: cuda if available, else cpu)")


def build_config(args: argparse.Namespace) -> C.Config:
    """The config the flags describe; on --resume with none of them, the run's own config.json."""
    if args.config and args.preset:
        raise C.ConfigError("give --preset or --config, not both")
    given = args.config or args.preset or args.variant or args.overrides
    if args.resume and not given:
        return C.load_config(Path(args.run_dir) / "config.json")
    if args.config:
        cfg = C.load_config(args.config)
        if args.variant:
            cfg.variant = args.variant
            for key, value in C.VARIANTS[args.variant].items():
                C.set_value(cfg, key, value)
        for item in args.overrides:
            C.apply_override(cfg, item)
        C.validate(cfg)
        return cfg
    return C.make_config(args.preset or "tiny", args.variant, args.overrides)


def run(args: argparse.Namespace) -> int:
    from mindvla.train import dist_env, train

    cfg = build_config(args)
    last = train(cfg, args.demos, args.run_dir, supervision=args.supervision, resume=args.resume,
                 stop_at=args.stop_at, device=args.device)
    if dist_env()[0] == 0:
        print(f"{last}")
    return 0
