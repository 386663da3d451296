"""``mindvla demos``: record scripted expert demonstrations (LIBERO-layout HDF5) and the expert table.

    mindvla demos --suite metaworld_mt10 --tasks all --per-task 50 --out demos/metaworld_mt10 --workers 2
    mindvla demos --suite libero_object --tasks 0,3 --per-task 20 --out demos/libero_object --with-depth-seg
    mindvla demos --suite metaworld_mt10 --tasks all --per-task 10 --out results/mt10 --table-only
    mindvla demos export-lerobot demos/libero_goal --out lerobot/libero_goal     # LeRobot v3 dataset
    mindvla demos import-lerobot /data/lerobot/libero --out demos/lerobot_libero # one HDF5 per task string
    mindvla demos add-depth /data/libero/libero_goal --out demos/libero_goal_rgbd  # depth from the states
"""

from __future__ import annotations

import argparse
import shlex
import sys

from mindvla.errors import UsageError

ACTIONS = ("import-lerobot", "export-lerobot", "add-depth")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", nargs="*", metavar="import-lerobot|export-lerobot|add-depth DIR",
                   help="convert: 'import-lerobot DATASET' (LeRobot v3 -> <out>/<task>.hdf5), "
                        "'export-lerobot DEMO_DIR' (-> a LeRobot v3 dataset in <out>) or 'add-depth DEMO_DIR' "
                        "(depth, robot mask and camera matrices rendered from each demo's recorded states, e.g. "
                        "for the official LIBERO files; -> <out>/<file>); omit to record demos")
    p.add_argument("--suite", help="metaworld_mt10, metaworld, libero_spatial, libero_object, "
                   "libero_goal, libero_10 or libero_90 (import: the suite name recorded in the files)")
    p.add_argument("--tasks", default="all", help="'all', indices (0,3) or task names (comma separated)")
    p.add_argument("--per-task", type=int, default=50, help="successful demos to keep per task "
                   "(with --table-only: attempts per task)")
    p.add_argument("--out", required=True, help="output directory: <task>.hdf5, experts.md, experts.csv")
    p.add_argument("--seed", type=int, default=0, help="base seed (episode a uses init state a, seed*1000003+a)")
    p.add_argument("--workers", type=int, default=1, help="worker processes (one task per worker)")
    p.add_argument("--with-depth-seg", action="store_true",
                   help="also record agentview depth, instance segmentation and object poses")
    p.add_argument("--image-size", type=int, default=128, help="square image size (pixels)")
    p.add_argument("--meshes", help="visual meshes: 'lod-N' (at most N triangles each, drawn from a "
                   "render-only model; default lod-500 up to 128², physics unchanged) or 'full'")
    p.add_argument("--occlusion", type=float, default=None, metavar="F",
                   help="add a static occluder hiding fraction F of the target's agentview pixels")
    p.add_argument("--noise", type=float, default=None,
                   help="expert action noise std (default: metaworld 0.1, LIBERO the expert's own)")
    p.add_argument("--continuations", type=float, default=0.0, metavar="SHARE",
                   help="libero_goal: share of attempts recorded after another task's expert left the scene "
                        "(the states CALVIN-style chains reach; default 0)")
    p.add_argument("--max-attempts", type=int, default=None, help="attempts cap per task (default 3N+5)")
    p.add_argument("--max-steps", type=int, default=None, help="episode step cap (default: the suite's)")
    p.add_argument("--table-only", "--no-cameras", dest="table_only", action="store_true",
                   help="render nothing, write no HDF5: N attempts per task, expert table only")
    p.add_argument("--wrist", action="store_true", help="add-depth: also the wrist camera's depth, robot mask and "
                   "per-frame pose (reconstruction fuses it with the agentview's)")
    lr = p.add_argument_group("LeRobot conversion")
    lr.add_argument("--images", choices=["libero", "upright"], help="stored image orientation (default: "
                    "export 'libero' for LIBERO suites, else 'upright'; import: the dataset's own record, else "
                    "'libero', how the LIBERO LeRobot ports store frames)")
    lr.add_argument("--fps", type=int, help="export: frames per second (default: the suite's control rate)")
    lr.add_argument("--gripper-dims", type=int, help="import: trailing observation.state columns that are the "
                    "gripper (default 2 for an 8-D state, LIBERO's layout, else 1)")


def _command(args: argparse.Namespace) -> str:
    """The command line that reproduces this run (for the report)."""
    parts = ["mindvla", "demos", "--suite", args.suite, "--tasks", args.tasks, "--per-task", str(args.per_task),
             "--out", args.out, "--seed", str(args.seed)]
    if args.workers != 1:
        parts += ["--workers", str(args.workers)]
    if args.image_size != 128:
        parts += ["--image-size", str(args.image_size)]
    for flag, v in (("--meshes", args.meshes), ("--occlusion", args.occlusion),
                     ("--noise", args.noise), ("--max-attempts", args.max_attempts),
                    ("--max-steps", args.max_steps)):
        if v is not None:
            parts += [flag, str(v)]
    parts += ["--with-depth-seg"] if args.with_depth_seg else []
    parts += ["--table-only"] if args.table_only else []
    return " ".join(shlex.quote(p) for p in parts)


def _convert(args: argparse.Namespace) -> int:
    if args.action[0] not in ACTIONS or len(args.action) != 2:
        raise UsageError(f"unknown demos action {' '.join(args.action)!r}; valid: import-lerobot DATASET, "
                         f"export-lerobot DEMO_DIR, add-depth DEMO_DIR")
    what, src = args.action
    if what == "add-depth":
        from mindvla.sims.rgbd import add_depth

        rows = add_depth(src, args.out, meshes=args.meshes, workers=args.workers, wrist=args.wrist)
        for r in rows:
            c = r.get("rgb_check") or {}
            diff = "" if c.get("mean_abs_diff") is None else (
                f", RGB re-rendered vs recorded: mean |diff| {c['mean_abs_diff']:.1f}/255 on {c['frames']} frames")
            print(f"{'kept' if r.get('skipped') else 'wrote'} {r['file']}{diff}")
        return 0
    from mindvla.formats import lerobot

    if what == "export-lerobot":
        out = lerobot.export_lerobot(src, args.out, images=args.images, fps=args.fps)
        info = lerobot.read_info(out)
        print(f"wrote {out}: {info['total_episodes']} episodes, {info['total_frames']} frames, "
              f"{info['total_tasks']} tasks (LeRobot {info['codebase_version']})")
    else:
        files = lerobot.import_lerobot(src, args.out, images=args.images, gripper_dims=args.gripper_dims,
                                       suite=args.suite or "")
        print(f"wrote {len(files)} task files to {args.out}")
    return 0


def run(args: argparse.Namespace) -> int:
    from mindvla.demos import record_demos

    if args.action:
        return _convert(args)
    if not args.suite:
        raise UsageError("--suite is required to record demos")
    if args.occlusion is not None and not 0.0 < args.occlusion < 1.0:
        raise UsageError(f"--occlusion must be in (0, 1), got {args.occlusion}")
    if args.image_size < 8:
        raise UsageError(f"--image-size must be at least 8, got {args.image_size}")
    command = _command(args)
    report = record_demos(
        args.suite, args.tasks, args.per_task, args.out, seed=args.seed, workers=args.workers,
        with_depth_seg=args.with_depth_seg, image_size=args.image_size, cameras=not args.table_only,
        noise=args.noise, occlusion=args.occlusion, max_attempts=args.max_attempts, max_steps=args.max_steps,
        command=command, meshes=args.meshes, continuations=args.continuations)
    print(report.to_markdown(), end="")
    print(f"wrote {report.table_path}")
    short = [r.task for r in report.rows if not args.table_only and r.kept < args.per_task]
    if short:
        print(f"warning: fewer than {args.per_task} demos for: {', '.join(short)}", file=sys.stderr)
    return 0
