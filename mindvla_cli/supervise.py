"""mindvla supervise: parse instructions; build the instruction-aware supervision cache.

    mindvla supervise parse "put both moka pots on the stove" "turn on the stove"
    mindvla supervise parse --parser qwen:/models/Qwen3-VL-2B "open the drawer"
    mindvla supervise parse --roles "put the potato and then the banana into the basket"  # + destinations
    mindvla supervise choose --demos demos/libero_goal --range 8:40   # the oracle on the target choice alone
    mindvla supervise build --demos demos/libero_10 --out supervision/libero_10 \\
        [--vggt PATH --vae PATH --clip PATH --sam3 PATH --parser qwen:PATH] \\
        [--reconstruct rgbd-fusion|sim-mesh] [--candidates rgbd|recorded] [--workers N] [--no-rrd]
"""

from __future__ import annotations

import argparse
import json

from mindvla.errors import UsageError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", parser_class=type(parser))
    p = sub.add_parser("parse", help="print the ordered target phrases of each instruction (one JSON array a line)")
    p.add_argument("text", nargs="+", help="instructions")
    p.add_argument("--parser", default="rules", help="'rules' (default, the embedded parser) or qwen:PATH")
    p.add_argument("--roles", action="store_true",
                   help='print {"targets": [...], "destinations": [...]}: destinations as a separate role')
    b = sub.add_parser("build", help="build supervision/<suite>/ from a directory of demo files")
    b.add_argument("--demos", required=True, help="directory of task HDF5 files (searched recursively)")
    b.add_argument("--out", required=True, help="output supervision directory")
    b.add_argument("--vggt", help="local VGGT checkpoint (default: the teachers' default backend)")
    b.add_argument("--vae", help="local VAE (diffusers AutoencoderKL) directory")
    b.add_argument("--clip", help="local CLIP directory (semantic ranking)")
    b.add_argument("--sam3", help="local SAM 3 directory (candidate backend instead of recorded segmentation)")
    b.add_argument("--parser", default="rules", help="'rules' (default) or qwen:PATH")
    b.add_argument("--reconstruct", choices=("rgbd-fusion", "sim-mesh"), default="rgbd-fusion",
                   help="'rgbd-fusion' (default): the chosen object's masked depth fused into a mesh; 'sim-mesh': "
                   "the simulator's own mesh (privileged)")
    b.add_argument("--candidates", choices=("rgbd", "recorded"), default="rgbd",
                   help="'rgbd' (default): class-agnostic objects from depth, calibration and the robot's own "
                   "body mask (demos recorded --with-depth-seg); 'recorded': the simulator's instance "
                   "segmentation and names (privileged)")
    b.add_argument("--workers", type=int, default=1, help="processes (one task per worker)")
    b.add_argument("--device", default="cpu", help="torch device for the teachers")
    b.add_argument("--no-rrd", action="store_true", help="do not write supervision.rrd")
    h = sub.add_parser("choose", help="per task, how many targets the demonstration-only ranking chose right (the "
                       "simulator's instance masks as the oracle; no reconstruction, nothing written)")
    h.add_argument("--demos", required=True, help="directory of task HDF5 files recorded --with-depth-seg")
    h.add_argument("--range", default=":", help="demos START:STOP of every file (default: all)")
    h.add_argument("--candidates", choices=("rgbd", "recorded"), default="rgbd", help="as for build")
    h.add_argument("--workers", type=int, default=1, help="processes (one task per worker)")
    c = sub.add_parser("compare", help="per task, how often two builds of the same demos agree on the active "
                       "target m_t (e.g. demonstration-only vs the privileged build)")
    c.add_argument("built", help="supervision directory to check")
    c.add_argument("reference", help="supervision directory of the same demos to compare with")


def _parser_path(spec: str) -> str | None:
    if spec in ("rules", "", None):
        return None
    if not spec.startswith("qwen:") or len(spec) <= 5:
        raise UsageError(f"--parser {spec!r}: expected 'rules' or qwen:PATH")
    return spec[5:]


def run(args: argparse.Namespace) -> int:
    if args.action is None:
        raise UsageError("supervise: choose an action: parse, choose, build or compare")
    if args.action == "parse":
        path = _parser_path(args.parser)
        if path is None:
            from mindvla.supervision.parse import RuleParser

            parser = RuleParser()
        else:
            from mindvla.teachers.registry import load_teachers

            parser = load_teachers(parser=path).parser
        for text in args.text:
            if args.roles:
                roles = parser.roles(text)
                print(json.dumps({"targets": roles.targets, "destinations": roles.destinations}), flush=True)
            else:
                print(json.dumps(parser.parse(text)), flush=True)
        return 0
    if args.action == "choose":
        from mindvla.supervision.build import choice_table

        try:
            a, b = (x.strip() for x in args.range.split(":"))
            start, stop = int(a or 0), (int(b) if b else None)
        except ValueError:
            raise UsageError(f"--range {args.range!r}: expected START:STOP (e.g. 8:40)") from None
        if args.workers < 1:
            raise UsageError(f"--workers {args.workers}: must be >= 1")
        print(choice_table(args.demos, start, stop, args.candidates, args.workers)[0], end="")
        return 0
    if args.action == "compare":
        from mindvla.supervision.oracle import assignment_agreement
        from mindvla.supervision.store import SupervisionStore

        rows = assignment_agreement(SupervisionStore(args.built), SupervisionStore(args.reference))
        print("| task | demos | steps | m_t agreement | targets (reference) |\n|---|---|---|---|---|")
        for task, r in rows.items():
            agree = "—" if r["agreement"] is None else f"{r['agreement']:.3f}"
            print(f"| {task} | {r['demos']} | {r['steps']} | {agree} | {r['targets']} ({r['reference_targets']}) |")
        steps = sum(r["steps"] for r in rows.values())
        same = sum((r["agreement"] or 0) * r["steps"] for r in rows.values())
        print(f"\nall tasks: {same / steps:.3f} of {steps} steps" if steps else "\nno demo supervised by both")
        return 0
    from mindvla.supervision.build import build_supervision

    if args.workers < 1:
        raise UsageError(f"--workers {args.workers}: must be >= 1")
    audit = build_supervision(
        args.demos, args.out, teachers=None, workers=args.workers, reconstruct=args.reconstruct,
        candidates=args.candidates,
        teacher_paths={"vggt": args.vggt, "vae": args.vae, "clip": args.clip, "sam3": args.sam3,
                       "parser": _parser_path(args.parser), "device": args.device},
        rrd=not args.no_rrd)
    s = audit["summary"]
    print(f"{s['tasks']} tasks, {s['targets']} targets; goal objects {s['bddl_match']}/{s['bddl_tasks']}; "
          f"phase consistency {s['phase_ok']}/{s['demos']} demos -> {args.out}")
    return 0
