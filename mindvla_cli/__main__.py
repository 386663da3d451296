"""mindvla: one command over the library.

    mindvla demos      record scripted expert demonstrations (LIBERO layout HDF5)
    mindvla supervise  parse instructions, build the instruction-aware supervision cache
    mindvla train      train a (Mind-)VLA run directory
    mindvla eval       seeded evaluation (LIBERO protocol, CALVIN-style chains, metaworld), tables
    mindvla ablate     the A0-A6 ablation grid
    mindvla probe      layer-wise linear probes
    mindvla bench      the quick / paper pipeline and performance benchmarks
    mindvla serve      a run's policy behind openpi's websocket protocol
    mindvla doctor     check this machine: versions, GL backend, suites, teacher weights, disk
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# transformers' per-tensor "Loading weights" / "Writing model shards" bars (tens of thousands of items a second) are
# read at its import: off for the command, whose own long steps show progress; a notebook keeps them
os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")

# name -> (module, one-line help). Each module has add_arguments(parser) and run(args) -> int.
COMMANDS: dict[str, tuple[str, str]] = {
    "demos": ("mindvla_cli.demos", "record scripted expert demonstrations as LIBERO-layout HDF5"),
    "supervise": ("mindvla_cli.supervise", "parse instructions; build the instruction-aware supervision cache"),
    "train": ("mindvla_cli.train", "train a Mind-VLA (or base) policy into a run directory"),
    "eval": ("mindvla_cli.eval", "seeded evaluation: LIBERO protocol, CALVIN-style chains, metaworld; tables"),
    "ablate": ("mindvla_cli.ablate", "run the A0-A6 ablation grid (train + identical evaluation plan)"),
    "probe": ("mindvla_cli.probe", "layer-wise linear probes of geometry and target association"),
    "bench": ("mindvla_cli.bench", "the quick/paper pipeline and performance benchmarks"),
    "serve": ("mindvla_cli.serve", "serve a run's policy over openpi's websocket protocol (batched)"),
    "doctor": ("mindvla_cli.doctor", "check versions, GL backend, suites, teacher weights and disk"),
}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="mindvla", description="Mind-VLA: reproduce and extend instruction-aware "
                     "spatial representation alignment for VLA models.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name != module:
                raise
            p.set_defaults(_missing=module)
            continue
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    from mindvla.errors import UserError

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if getattr(args, "_missing", None):
        print(f"mindvla {args.command}: not available in this build ({args._missing} missing)", file=sys.stderr)
        return 2
    try:
        return int(args._run(args) or 0)
    except UserError as e:
        print(f"mindvla {args.command}: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print(f"mindvla {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
