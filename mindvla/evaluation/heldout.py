"""Held-out evaluation: a run is evaluated on starts it never trained on, rendered as it trained.

``check_held_out(run_dir, plan)`` compares the first simulator state of every training demo of the run
(``meta.json`` lists its demo files; each demo's ``init_fingerprint`` attribute, written by ``mindvla
demos``, or the first ``states`` row of an official LIBERO file) with the first simulator state of every
init state in the plan (``mindvla.sims.init_fingerprints``). Training also copies those first states into the
run (``demo_starts.json.gz``), so a run whose demos are gone (a shipped checkpoint) is still checked. Any pair
within ``TOLERANCE`` (max abs difference) is an overlap: ``mindvla eval`` refuses it with one line naming the
demo and the plan entry, unless ``--allow-train-init-states`` asks for a deliberate fitting check (the summary
records it).

``training_render(run_dir)`` is what the training demos' images were rendered with (``env_args.render``,
or ``image_size`` for older files; LIBERO: which meshes, whether collision geoms were drawn): evaluation
renders the same way and refuses a different size.
"""

from __future__ import annotations

import gzip
import json
from pathlib import Path
from typing import Any

import numpy as np

from mindvla.errors import UsageError, UserError
from mindvla.evaluation.protocols import VALIDATION_STREAM
from mindvla.formats.hdf5 import DemoFile
from mindvla.runs import atomic_write_bytes
from mindvla.sims import init_fingerprints
from mindvla.sims.lod import with_legacy_render
from mindvla.sims.suites import get_suite

TOLERANCE = 1e-6
STARTS = "demo_starts.json.gz"  # in a run dir: the first simulator state of every training demo


class HeldOutError(UserError):
    """Evaluation would run on an init state the policy trained on."""


def _meta(run_dir: Path) -> dict[str, Any]:
    path = run_dir / "meta.json"
    if not path.exists():
        return {}
    return json.loads(path.read_text())


def demo_files(run_dir: str | Path) -> list[Path]:
    """The HDF5 files the run trained on (from ``meta.json``), those that still exist."""
    return [Path(f) for f in _meta(Path(run_dir)).get("demo_files", []) if Path(f).exists()]


def training_render(run_dir: str | Path) -> dict[str, Any] | None:
    """Render settings of the run's training demos (``meta.json`` ``render``, else the demo files)."""
    meta = _meta(Path(run_dir))
    if meta.get("render") and "meshes" in meta["render"]:
        return dict(meta["render"])
    return files_render(demo_files(run_dir)) or (dict(meta["render"]) if meta.get("render") else None)


def files_render(files: list[Path]) -> dict[str, Any] | None:
    """Render settings the demo files were recorded with (the first file that says)."""

    for f in files:
        with DemoFile(f) as d:
            args = d.env_args
        if args.get("render"):
            return with_legacy_render(dict(args["render"]), args.get("suite"))
        if args.get("image_size"):
            return with_legacy_render({"image_size": int(args["image_size"])}, args.get("suite"))
        kw = args.get("env_kwargs", {})
        if kw.get("camera_heights"):  # an official LIBERO file: robosuite's renderer, full meshes
            return {"image_size": int(kw["camera_heights"]), "meshes": "full", "collision_geoms": False}
    return None


def resolve_image_size(run_dir: str | Path | None, asked: int | None, default: int = 128) -> int:
    """The image size to render at: the run's training size; a different ``asked`` size is refused."""
    trained = training_render(run_dir) if run_dir is not None else None
    if trained is None or "image_size" not in trained:
        return asked or default
    size = int(trained["image_size"])
    if asked is not None and int(asked) != size:
        raise UsageError(f"{run_dir}: trained on {size}x{size} demo images, --image-size {asked} differs; "
                         f"evaluate at --image-size {size} (the policy is not size-invariant)")
    return size


def check_render(expected: dict[str, Any] | None, have: dict[str, Any], where: str) -> None:
    """Refuse an env whose render settings differ from the training demos' (one line)."""
    if not expected:
        return
    diff = [f"{k} {have.get(k)!r} (trained: {v!r})" for k, v in expected.items() if k in have and have[k] != v]
    if diff:
        raise UsageError(f"{where}: rendering differs from the run's training demos: " + "; ".join(diff))


def _demo_fingerprints(path: Path) -> list[tuple[str, np.ndarray | None, int | None]]:
    """(demo name, fingerprint or None, legacy evaluation init-state index or None) per demo."""

    out = []
    with DemoFile(path) as f:
        for name in f.demo_names():
            g = f.data[name]
            fp = g.attrs.get("init_fingerprint")
            if fp is not None:
                out.append((name, np.asarray(fp, np.float64).reshape(-1), None))
                continue
            legacy = g.attrs.get("init_state") if "init_stream" not in g.attrs else None
            if legacy is not None:  # recorded before the streams split: it started on evaluation init state i
                out.append((name, None, int(legacy)))
            elif "states" in g and g["states"].ndim == 2 and g["states"].shape[1] > 1:
                out.append((name, np.asarray(g["states"][0], np.float64)[1:], None))  # official LIBERO file
            else:
                out.append((name, None, None))
    return out


def write_demo_starts(run_dir: str | Path, files: list[Path]) -> None:
    """Copy the first simulator state of every demo in ``files`` into ``run_dir/demo_starts.json.gz``."""
    rows = [{"file": str(f), "demo": name, "fingerprint": None if fp is None else fp.tolist(), "legacy": legacy}
            for f in files for name, fp, legacy in _demo_fingerprints(Path(f))]
    atomic_write_bytes(Path(run_dir) / STARTS, gzip.compress(json.dumps(rows).encode(), mtime=0))


def read_demo_starts(run_dir: str | Path) -> list[tuple[Path, str, np.ndarray | None, int | None]]:
    """(demo file, demo name, fingerprint or None, legacy init-state index or None) from ``demo_starts.json.gz``."""
    path = Path(run_dir) / STARTS
    try:
        rows = json.loads(gzip.decompress(path.read_bytes()))
        return [(Path(r["file"]), str(r["demo"]),
                 None if r["fingerprint"] is None else np.asarray(r["fingerprint"], np.float64), r["legacy"])
                for r in rows]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise UserError(f"{path}: not a record of demo first states ({e})") from None


def _plan_starts(plan: list[dict[str, Any]]) -> dict[tuple[str, str, str], list[int]]:
    """(suite, task, init stream) -> the init-state indices the plan starts from (chains: the LIBERO-Goal scene)."""

    starts: dict[tuple[str, str, str], list[int]] = {}
    for e in plan:
        stream = e.get("init_stream", "benchmark")
        key = (*get_suite(e["suite"]).scene_task(e.get("task")), stream)
        lst = starts.setdefault(key, [])
        if int(e["init_state"]) not in lst:
            lst.append(int(e["init_state"]))
    return starts


def check_held_out(run_dir: str | Path, plan: list[dict[str, Any]], allow: bool = False) -> dict[str, Any]:
    """Refuse (HeldOutError) a plan that starts where a training demo started; returns the check's record.

    With ``allow`` the overlaps are counted and returned instead (a deliberate fitting check)."""

    files = demo_files(run_dir)
    record: dict[str, Any] = {"demos_checked": 0, "plan_starts": 0, "overlaps": 0, "allowed": bool(allow),
                              "tolerance": TOLERANCE}
    if files:
        demos = [(f, name, fp, legacy) for f in files for name, fp, legacy in _demo_fingerprints(f)]
    elif (Path(run_dir) / STARTS).exists():
        demos = read_demo_starts(run_dir)
        record["source"] = STARTS
    else:
        record["note"] = f"the run's meta.json lists no demo files that exist here and it has no {STARTS}; " \
                         f"nothing compared"
        return record
    record["demos_checked"] = len(demos)
    unknown = [(f, n) for f, n, fp, legacy in demos if fp is None and legacy is None]
    if unknown and not allow:
        f, n = unknown[0]
        raise HeldOutError(f"{f}: data/{n} records no first simulator state (init_fingerprint or states); "
                           f"cannot show the plan is held out (--allow-train-init-states skips this check)")
    first_overlap = None
    with_fp = [(f, n, fp) for f, n, fp, _ in demos if fp is not None]
    for (suite, task, stream), indices in _plan_starts(plan).items():
        record["plan_starts"] += len(indices)
        legacy = stream == "benchmark"  # legacy demos started on benchmark init states
        legacy_hits = [(f, n, i) for f, n, fp, i in demos
                       if legacy and i is not None and f.stem == task and i in indices]
        for f, n, i in legacy_hits:
            record["overlaps"] += 1
            first_overlap = first_overlap or f"{f}: data/{n} was recorded on {suite}/{task} init state {i}"
        if not with_fp:
            continue
        plan_fp = init_fingerprints(suite, task, indices, VALIDATION_STREAM if stream == "validation" else None)
        for f, n, fp in with_fp:
            if fp.shape[0] != plan_fp.shape[1]:
                continue
            close = np.flatnonzero(np.abs(plan_fp - fp[None]).max(1) <= TOLERANCE)
            record["overlaps"] += len(close)
            if len(close) and first_overlap is None:
                what = "validation placement" if stream == "validation" else "init state"
                first_overlap = f"{f}: data/{n} starts on {suite}/{task} {what} {indices[close[0]]}"
    if first_overlap and not allow:
        raise HeldOutError(f"{first_overlap}, which the plan evaluates ({record['overlaps']} overlaps): "
                           f"the policy trained on it; record demos with `mindvla demos` (fresh placements) or "
                           f"pass --allow-train-init-states for a deliberate fitting check")
    return record
