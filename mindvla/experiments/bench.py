"""The whole chain at a named scale: demos → supervision → train → eval → tables (``mindvla bench``).

    mindvla bench --scale quick --out results/quick               # CPU, embedded teachers: results/quick/seed0
    mindvla bench --scale quick --seeds 0,1,2 --out results/quick # three seeds (seed 0 resumed) + seeds.md
    mindvla bench --scale paper --out results/paper --demos-root /data/libero   # many GPUs (docs/paper_scale.md)

``quick`` records scripted metaworld demos from the demo stream of fresh placements (never an evaluation
init state), builds their supervision with the embedded teacher defaults, trains the tiny Mind-VLA (A6)
and the tiny base (A0) with the same budget, and evaluates both and an open-loop baseline (a training
demo's actions replayed blind) on the identical seeded episodes of the held-out evaluation init states.
Heavy artefacts (demos, supervision, run dirs) go to ``--work`` (default ``<out>/work``); ``<out>`` gets
the tables, the per-stage timings and a README stating scale, seeds, hardware, teachers and wall time.
Every stage is resumable: rerunning the command skips what is finished.
"""

from __future__ import annotations

import gzip
import json
import os
import platform
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from mindvla.demos import record_demos
from mindvla.errors import UsageError
from mindvla.evaluation import protocols
from mindvla.evaluation.runner import evaluate
from mindvla.evaluation.tables import compare, failure_table, mcnemar_exact, one_sample_t_p, render, summarize, wilson
from mindvla.experiments.ablate import eval_dir_for, grid_pairs, run_ablation, train_cell, variant_config
from mindvla.policies import ReplayPolicy
from mindvla.runs import atomic_write_bytes, atomic_write_json, atomic_write_text, git_sha, package_versions
from mindvla.supervision.build import build_supervision, candidates_label, reconstruction_label
from mindvla.supervision.store import SupervisionStore
from mindvla.teachers.registry import teacher_labels


@dataclass
class Scale:
    """What one scale runs. Fields a user most likely changes: train_steps, rollouts, demos_per_task."""

    name: str
    preset: str  # model preset of every run
    metaworld_tasks: list[str]  # metaworld_mt10 tasks (the learning check); empty = none
    demos_per_task: int  # scripted demos per metaworld task
    image_size: int  # rendered camera size for demos and evaluation
    train_steps: int  # optimiser steps of each variant (same budget for A0 and A6)
    batch_size: int  # training batch
    variants: list[str]  # trained and evaluated on the identical plan
    rollouts: int  # seeded rollouts per metaworld task
    max_steps: int | None  # step cap of a metaworld episode (None: the protocol's 500)
    libero_suite: str | None  # the short LIBERO leg (None: skipped)
    libero_tasks: list[str]  # its tasks (names or indices)
    libero_demos: int  # scripted demos per LIBERO task
    libero_train_steps: int  # steps of the LIBERO policy
    libero_rollouts: int  # rollouts per LIBERO task
    libero_max_steps: int | None  # step cap of a LIBERO episode (None: the protocol's)
    chains: int  # CALVIN-style chains evaluated (first N of the fixed 1000); 0 = none
    chain_max_steps: int | None  # step cap per chain subtask (None: the protocol's 360)
    overrides: list[str] = field(default_factory=list)  # --set applied to every training run
    jobs: int = 2  # variants trained in parallel processes
    workers: int = 2  # simulator worker processes in evaluation
    record_workers: int = 0  # processes recording demos and building supervision, one task each (0 = workers)
    runner: str = "quick"  # which chain runs it: "quick" (metaworld), "libero" (experiments/libero.py), "paper"
    candidates: str = "recorded"  # supervision candidates: "recorded" (simulator masks, privileged) or "rgbd"
    reconstruct: str = "sim-mesh"  # supervision reconstruction method (supervision/build.py METHODS)
    seeds: list[int] = field(default_factory=lambda: [0])  # training seeds of the main variants (first: the grid's)
    grid_variants: list[str] = field(default_factory=list)  # the rest of the ablation grid, at the first seed
    occlusion: float | None = None  # occluded fraction of the target in the occlusion stage (None: no stage)
    probe_variants: list[str] = field(default_factory=list)  # runs of the first seed the layer-wise probe reads
    libero_continuations: float = 0.0  # share of LIBERO-Goal demos recorded after another task's expert (demos.py)
    validation_rollouts: int = 0  # episodes per task on validation placements (validation stage; 0: no stage)
    task_demos: list[str] = field(default_factory=list)  # "TASK=N": that metaworld task's count, not demos_per_task
    eval_stream: str = "benchmark"  # quick job's episodes: the benchmark's init states, or "validation" placements
    # (to choose a scale without looking at the benchmark plan)

    def demo_counts(self) -> dict[str, int]:
        """Each metaworld task's demo count: ``demos_per_task`` unless ``task_demos`` names the task."""
        counts = {t: self.demos_per_task for t in self.metaworld_tasks}
        for item in self.task_demos:
            task, sep, n = item.partition("=")
            if not sep or task.strip() not in counts or not n.strip().isdigit() or int(n) < 1:
                raise UsageError(f"task_demos {item!r}: want TASK=N with TASK one of {', '.join(counts) or '(none)'}"
                                 " and N >= 1")
            counts[task.strip()] = int(n)
        return counts


def same_scale(recorded: dict[str, Any] | None, scale: Scale) -> bool:
    """Whether a manifest's recorded scale is ``scale``, a field it predates counting as its default."""
    if recorded is None:
        return False
    try:
        return asdict(Scale(**recorded)) == asdict(scale)
    except TypeError:  # a field this version no longer has
        return False


def scale_changes(scale: Scale) -> list[str]:
    """``FIELD=VALUE`` items (``--scale-set``) that make the named scale ``scale.name`` into ``scale``."""
    named = asdict(SCALES[scale.name]) if scale.name in SCALES else {}
    items = []
    for key, value in asdict(scale).items():
        if key in named and named[key] != value:
            text = ("none" if value is None else ",".join(str(x) for x in value) if isinstance(value, list)
                    else str(value))
            items.append(f"{key}={text}")
    return items


def scale_command(scale: Scale) -> str:
    """``mindvla bench --scale NAME`` with the ``--scale-set`` flags that give ``scale``."""
    return " ".join([f"mindvla bench --scale {scale.name}", *(f"--scale-set {x}" for x in scale_changes(scale))])


def scale_with(scale: Scale, items: list[str]) -> Scale:
    """``scale`` with ``FIELD=VALUE`` items applied (``--scale-set``), each parsed as its field's current type:
    ints, floats, strings, ``none`` for optional fields, comma-separated lists."""
    fields = asdict(scale)
    changed: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or key not in fields or key == "name":
            raise UsageError(f"--scale-set {item!r}: want FIELD=VALUE with FIELD one of "
                             f"{', '.join(k for k in fields if k != 'name')}")
        cur = fields[key]
        try:
            if isinstance(cur, list):
                parts = [x.strip() for x in text.split(",") if x.strip()]
                value: Any = [int(x) for x in parts] if cur and isinstance(cur[0], int) else parts
            elif text.strip().lower() == "none" and (cur is None or key.endswith(("max_steps", "occlusion"))):
                value = None
            elif isinstance(cur, bool):
                value = {"true": True, "false": False}[text.strip().lower()]
            elif isinstance(cur, int):
                value = int(text)
            elif isinstance(cur, float) or cur is None:
                value = float(text) if "." in text else int(text)
            else:
                value = text
        except (ValueError, KeyError):
            raise UsageError(f"--scale-set {item!r}: {text!r} is not a valid {key} "
                             f"(now {cur!r})") from None
        changed[key] = value
    return Scale(**{**fields, **changed})


SCALES: dict[str, Scale] = {
    "quick": Scale(
        name="quick", preset="quick",
        metaworld_tasks=["drawer-close-v3", "button-press-topdown-v3", "window-close-v3", "reach-v3",
                         "pick-place-v3"],
        # demo counts chosen on validation placements, never on the benchmark plan (seed 0): 40 a task A0 76/100,
        # A6 67/100, 100 a task A0 79, A6 88 (results/validation_probe); the same 500 demos as 50 per easy task
        # and 175 each for reach and pick-place (the two below the floor) A0 162/200, A6 173/200 against 152, 160
        # with 100 each (results/validation_task_demos: A6 pick-place 27 vs 18 of 40)
        demos_per_task=50, task_demos=["reach-v3=175", "pick-place-v3=175"],
        # 96² images (demos, model and evaluation: run_quick sets model.image_size from it; the preset stays 64²,
        # as the LIBERO-Goal scale uses it): reach's goal marker is 1-2 px at 64²; on the same 200 validation
        # placements A0 reach 31 vs 21 of 40 (p = 0.006), A6 32 vs 26, totals 179 vs 162 and 176 vs 173
        # (results/validation_task_demos/i96)
        image_size=96, train_steps=6500, batch_size=16, variants=["A0", "A6"], rollouts=20,
        # 300 steps: 3x the longest scripted demo (97 steps); a failing episode cost 500 steps, most of the
        # evaluation time. The LIBERO legs are path checks with short caps (a 100-step policy succeeds nowhere).
        max_steps=300,
        # no LIBERO leg: a 100-step LIBERO policy succeeded nowhere (0/2, "path check" rows); the LIBERO
        # paths are covered by the sim tests and by the LIBERO-Goal scale
        libero_suite=None, libero_tasks=[], libero_demos=0, libero_train_steps=0,
        libero_rollouts=0, libero_max_steps=None, chains=0, chain_max_steps=None, workers=4,
        record_workers=5,  # one process per task (measured: demos 245 s vs 247 s with 4, supervision 65 vs 75 s)
        overrides=[],  # the quick preset (config.py) holds the model and training settings and why
        # supervision from the demonstration alone (results/supervision/metaworld/: 9 of 12 targets on 3 demos a task)
        candidates="rgbd", reconstruct="rgbd-fusion",
    ),
    # The seed's experiment on LIBERO-Goal on two cores (experiments/libero.py); sizes fitted to the machine
    # (results/libero_goal/README.md has the stage times), the protocol's step cap and rollouts kept
    "libero-goal": Scale(
        name="libero-goal", preset="quick", runner="libero", metaworld_tasks=[], demos_per_task=0,
        image_size=64, train_steps=0, batch_size=16, variants=["A0", "A6"], rollouts=0, max_steps=None,
        # 80 demos a task, half after another task's expert, 60000 steps: chosen on validation chains (results/
        # NOTES.md, session 35; 40 demos, none continued, 20000 steps was the scale of results/libero_goal/)
        libero_suite="libero_goal", libero_tasks=[], libero_demos=80, libero_train_steps=60000,
        libero_rollouts=20, libero_max_steps=None, chains=100, chain_max_steps=None, jobs=2, workers=2,
        record_workers=2, candidates="rgbd", reconstruct="rgbd-fusion", seeds=[0, 1, 2],
        grid_variants=["A1", "A2", "A3", "A4", "A5", "TC"], occlusion=0.25, probe_variants=["A0", "A5", "A6"],
        libero_continuations=0.5,
        validation_rollouts=10,  # 100 fresh placements: where the demo count and steps are chosen
    ),
    "paper": Scale(
        name="paper", runner="paper", preset="paper", metaworld_tasks=[], demos_per_task=50, image_size=128,
        train_steps=100_000, batch_size=8, variants=["A0", "A1", "A2", "A3", "A4", "A5", "A6"], rollouts=20,
        max_steps=None, libero_suite=None, libero_tasks=[], libero_demos=50, libero_train_steps=30_000,
        libero_rollouts=20, libero_max_steps=None, chains=1000, chain_max_steps=None, jobs=1, workers=8,
        # supervision from the demonstration alone: SAM 3 candidates when --sam3 is given, else depth (needs
        # demos recorded with depth, `mindvla demos --with-depth-seg`; the official files have none)
        candidates="rgbd", reconstruct="rgbd-fusion",
    ),
}

PAPER_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")


class Stopwatch:
    """Wall time per stage, written to ``timings.json`` every ``beat_s`` seconds while a stage runs and when it
    ends, also when it fails: a stage killed or crashed and then resumed counts all its invocations (less
    than ``beat_s`` lost to a kill).

    The running totals live in the work folder (``work/timings.json``: a resumed run adds to the time its
    work folder has already cost, a fresh work folder starts at zero) and are copied to ``copy_to``. With
    ``keep``, the stages ``copy_to`` already lists (shipped from another work folder) stay there; a stage run
    again replaces its time (``run``: its work is redone) or adds to it (``resume``: its work is restored). Two
    invocations timing different stages of one work folder at once keep both.
    """

    def __init__(self, path: Path, copy_to: Path | None = None, beat_s: float = 60.0, keep: bool = False):
        self.path, self.copy_to, self.beat_s = path, copy_to, beat_s
        path.parent.mkdir(parents=True, exist_ok=True)
        self.stages: dict[str, float] = json.loads(path.read_text()) if path.exists() else {}
        self._shipped: dict[str, float] = (json.loads(copy_to.read_text())
                                           if keep and copy_to is not None and copy_to.exists() else {})
        self._keep = keep
        self._mine: set[str] = set()  # the stages this stopwatch timed
        self._lock = threading.Lock()

    def _save(self, name: str, seconds: float) -> None:
        with self._lock:
            self.stages[name] = round(seconds, 1)
            self._mine.add(name)
            # another invocation on the same work folder may have saved its stages since: keep them
            on_disk = json.loads(self.path.read_text()) if self.path.exists() else {}
            self.stages = {**on_disk, **{k: self.stages[k] for k in self._mine}}
            atomic_write_json(self.path, self.stages)
            if self.copy_to is not None:
                shipped = json.loads(self.copy_to.read_text()) if self._keep and self.copy_to.exists() else {}
                atomic_write_json(self.copy_to, {**self._shipped, **shipped, **self.stages})

    def run(self, name: str, fn: Any, *args: Any, **kwargs: Any) -> Any:
        """Time ``fn(*args, **kwargs)`` as stage ``name`` (added to what this work folder spent on it before)."""
        return self._time(name, self.stages.get(name, 0.0), fn, *args, **kwargs)

    def resume(self, name: str, fn: Any, *args: Any, **kwargs: Any) -> Any:
        """As ``run``, for a stage whose finished work comes back from ``copy_to``'s folder (shipped runs and their
        episodes): a fresh work folder goes on from the time shipped there, so a stage that finds everything done
        keeps its time instead of taking the seconds it spent finding out."""
        return self._time(name, self.stages.get(name, self._shipped.get(name, 0.0)), fn, *args, **kwargs)

    def _time(self, name: str, prior: float, fn: Any, *args: Any, **kwargs: Any) -> Any:
        t = time.perf_counter()
        stop = threading.Event()

        def beat() -> None:
            while not stop.wait(self.beat_s):
                self._save(name, prior + time.perf_counter() - t)

        print(f"[bench] {name} ...", flush=True)
        clock = threading.Thread(target=beat, daemon=True)
        clock.start()
        try:
            out = fn(*args, **kwargs)
        finally:
            stop.set()
            clock.join()
            self._save(name, prior + time.perf_counter() - t)
        print(f"[bench] {name} done in {time.perf_counter() - t:.0f} s", flush=True)
        return out


def hardware() -> dict[str, Any]:
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    return {"cpu": cpu, "cores": os.cpu_count(), "gpu": gpu, "platform": platform.platform()}


# ---------------------------------------------------------------- stages


def _demos(suite: str, tasks: list[str] | str, per_task: int | dict[str, int], out: Path, image_size: int,
           seed: int, workers: int, command: str = "", continuations: float = 0.0) -> Path:
    """Scripted demos with depth, segmentation and the robot mask (what supervision from the demo needs)."""
    record_demos(suite, tasks, per_task, out, seed=seed, workers=workers, with_depth_seg=True,
                 image_size=image_size, command=command or f"mindvla bench ({suite})", continuations=continuations)
    return out


def _supervise(demos: Path, out: Path, workers: int, candidates: str, reconstruct: str) -> dict[str, Any]:

    return build_supervision(demos, out, workers=workers, rrd=False, candidates=candidates, reconstruct=reconstruct)


def _replay(demos: Path, suite: str, plan: list[dict[str, Any]], out: Path, workers: int, image_size: int) -> Path:

    evaluate(ReplayPolicy(demos), suite, plan, out, label="replay", workers=workers, image_size=image_size)
    return out


# ---------------------------------------------------------------- tables


def learning_table(rows: list[tuple[str, dict[str, Any]]]) -> tuple[str, str]:
    """Success of each policy (rows) per task (columns) on the identical episodes: CSV and Markdown.

    Markdown cells read ``k/n (rate %)``; the last column pools every task with its Wilson 95% interval.
    """

    tasks = list(dict.fromkeys(t for _, summ in rows for s in summ["suites"].values() for t in s.get("tasks", {})))
    csv_rows, md = [], []
    for label, summ in rows:
        per = {t: v for s in summ["suites"].values() for t, v in s.get("tasks", {}).items()}
        k = sum(per[t]["k"] for t in per)
        n = sum(per[t]["n"] for t in per)
        lo, hi = wilson(k, n)
        row: dict[str, Any] = {"policy": label}
        for t in tasks:
            row[f"{t}_k"], row[f"{t}_n"] = (per[t]["k"], per[t]["n"]) if t in per else ("", "")
        csv_rows.append({**row, "all_k": k, "all_n": n, "all_lo": f"{lo:.4f}", "all_hi": f"{hi:.4f}"})
        cells = [f"{per[t]['k']}/{per[t]['n']} ({100 * per[t]['k'] / max(per[t]['n'], 1):.0f}%)" if t in per else ""
                 for t in tasks]
        md.append([label, *cells, f"{k}/{n} ({100 * k / max(n, 1):.0f}%, {100 * lo:.0f}–{100 * hi:.0f})"])
    return render((csv_rows, md, ["policy", *tasks, "all (Wilson 95%)"]))


def _teachers(sup: Path) -> dict[str, str]:

    try:
        return SupervisionStore(sup).teachers
    except Exception:  # noqa: BLE001 - the README says "unknown" rather than failing at the end
        return {}


UNRECORDED = "not recorded"  # episodes written before the evaluation recorded its code's SHA


def _trained_at(out: Path) -> list[str]:
    """The README lines naming the git SHA each shipped policy was trained at and the SHAs its episodes were
    evaluated at (none without a manifest)."""
    if not (out / MANIFEST).exists():
        return []
    pols = json.loads((out / MANIFEST).read_text())["policies"].items()
    lines = ["- trained at: " + ", ".join(f"{k} `{p['trained_at_git_sha']}`" for k, p in pols
                                          if p.get("trained_at_git_sha"))]
    evaluated = [f"{k} " + " + ".join(f"`{s}`" for s in p["evaluated_at_git_shas"]) for k, p in pols
                 if p.get("evaluated_at_git_shas")]
    if evaluated:
        lines.append("- evaluated at: " + ", ".join(evaluated))
    return lines


def _readme(scale: Scale, out: Path, stages: dict[str, float], teachers: dict[str, str], seed: int,
            sections: list[tuple[str, str]], wall: float, sha: str, command: str) -> str:
    hw = hardware()
    lines = [
        f"# mindvla bench — scale `{scale.name}`", "",
        f"Produced by `{command}` (every figure below comes from the episodes shipped in `episodes/`, listed "
        "in `manifest.json`; rerun the command to reproduce).", "",
        f"- git SHA: `{sha}` (when this invocation started); seed: {seed}; preset: `{scale.preset}`",
        *_trained_at(out),
        f"- hardware: {hw['cpu']}, {hw['cores']} cores" + (f", GPU {hw['gpu']}" if hw["gpu"] else ", no GPU"),
        f"- versions: {', '.join(f'{k} {v}' for k, v in package_versions().items() if v)}",
        f"- teachers: {teacher_labels(teachers)}",
        f"- wall time: {wall / 60:.1f} min in all; per stage: "
        + ", ".join(f"{k} {v / 60:.1f} min" for k, v in stages.items()),
        f"- scale: {json.dumps(asdict(scale))}", "",
    ]
    for title, body in sections:
        lines += [f"## {title}", "", body, ""]
    return "\n".join(lines)


def supervision_table(sup: Path) -> str:
    """Which tasks had target supervision (L_tri, L_geo) and from what, read from the supervision audit: a task
    without a target, or a demo whose phase check failed, trains with the base objectives only."""
    audit = json.loads((sup / "audit.json").read_text())
    s = audit["summary"]
    lines = ["| task | instruction | targets | chosen instances | demos with target supervision |",
             "|---|---|---|---|---|"]
    for task, a in audit["tasks"].items():
        targets = ", ".join(a.get("phrases") or []) or "none"
        chosen = ", ".join(str(x) for x in a.get("instances") or [] if x) or "none"
        lines.append(f"| {task} | {a.get('language', '')} | {targets} | {chosen} | "
                     f"{a.get('phase_ok', 0)}/{a.get('demos', 0)} |")
    cands = s.get("candidates") or candidates_label(s.get("teachers") or {})  # audits before the field: derived
    recon = reconstruction_label(s.get("reconstruct"))
    lines += ["", f"Teachers: {teacher_labels(s.get('teachers'))}. Candidates: {cands}; reconstruction: {recon}."]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- shipped episodes and re-derivable tables

MANIFEST = "manifest.json"


def _command(scale: Scale, out: Path, work: Path, seed: int) -> str:
    return f"{scale_command(scale)} --out {out} --work {work} --seed {seed}"


def ship_episodes(out: Path, sources: dict[str, Path], *, command: str, bench_sha: str,
                  labels: dict[str, str], scale: Scale | None = None, keep: bool = False) -> Path:
    """Copy each policy's ``episodes.jsonl`` to ``out/episodes/<key>.jsonl.gz`` (reproducible gzip) and its
    ``heldout.json`` to ``out/heldout/<key>.json``, and write ``out/manifest.json``: the command, git SHAs,
    each policy's label, checkpoint hash and training SHA (and ``scale``, the scale that wrote it, when given).

    ``keep``: policies already in the manifest (shipped by an earlier invocation of the same scale, perhaps from
    another work folder) stay listed unless ``sources`` ships them again; each entry names the SHA that shipped it.
    """
    policies: dict[str, Any] = {}
    if keep and (out / MANIFEST).exists():
        old = json.loads((out / MANIFEST).read_text())
        if scale is None or same_scale(old.get("scale"), scale):
            policies = {k: {"shipped_at_git_sha": old.get("bench_git_sha"), **p}
                        for k, p in old.get("policies", {}).items() if (out / p["episodes"]).exists()}
    for key, eval_dir in sources.items():
        raw = (eval_dir / "episodes.jsonl").read_bytes()
        rel = f"episodes/{key}.jsonl.gz"
        (out / "episodes").mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(out / rel, gzip.compress(raw, mtime=0))
        run_meta = eval_dir.parent.parent / "meta.json"
        recs = [json.loads(line) for line in raw.decode().splitlines() if line.strip()]
        held = None
        if (eval_dir / "heldout.json").exists():  # the evidence that no planned start was a training start
            held = f"heldout/{key}.json"
            (out / "heldout").mkdir(exist_ok=True)
            atomic_write_bytes(out / held, (eval_dir / "heldout.json").read_bytes())
        policies[key] = {"label": labels.get(key, key), "episodes": rel, "n_episodes": len(recs), "heldout": held,
                         "checkpoint_hashes": sorted({str(r.get("checkpoint_hash")) for r in recs}),
                         "plan_hashes": sorted({str(r.get("plan_hash")) for r in recs}),
                         "evaluated_at_git_shas": sorted({str(r.get("git_sha") or UNRECORDED) for r in recs}),
                         "trained_at_git_sha": json.loads(run_meta.read_text()).get("git_sha")
                         if run_meta.exists() else None, "shipped_at_git_sha": bench_sha}
    path = out / MANIFEST
    recorded = {"scale": asdict(scale)} if scale else {}
    atomic_write_json(path, {"command": command, "bench_git_sha": bench_sha, **recorded, "policies": policies})
    return path


def read_shipped(out: Path) -> tuple[dict[str, Any], dict[str, list[dict[str, Any]]]]:
    """(manifest, policy key -> its episode records) of a results folder."""

    manifest = json.loads((out / MANIFEST).read_text())
    recs = {k: [json.loads(line) for line in gzip.decompress((out / p["episodes"]).read_bytes()).decode().splitlines()
                if line.strip()] for k, p in manifest["policies"].items()}
    return manifest, recs


def paired_table(recs: dict[str, list[dict[str, Any]]], labels: dict[str, str], base: str = "A0",
                 floor: str | None = None) -> tuple[str, str]:
    """Exact McNemar of every policy against ``base`` (and the seed's A3-A2, A5-A4, A6-A5 pairs where both
    are present), and of every policy against ``floor`` (blind replay) where given, per task and over all tasks:
    CSV and Markdown."""

    pairs = [(k, base) for k in recs if k not in (base, floor)] if base in recs else []
    learned = [k for k in recs if k != floor]
    pairs += [p for p in grid_pairs(learned) if p not in pairs and p[0] in recs and p[1] in recs]
    if floor is not None and floor in recs:
        pairs += [(k, floor) for k in recs if k != floor]
    csv_rows, md = [], []
    for a, b in pairs:
        tasks = list(dict.fromkeys(r.get("task", "chains") for r in recs[a]))
        for t in [*tasks, "all"]:
            ra = [r for r in recs[a] if t == "all" or r.get("task") == t]
            rb = [r for r in recs[b] if t == "all" or r.get("task") == t]
            res = compare(ra, rb)
            csv_rows.append({"policy": a, "reference": b, "task": t, "n_paired": res["pairs"],
                             "k_policy": res["a"]["k"], "k_reference": res["b"]["k"], "only_policy": res["a_only"],
                             "only_reference": res["b_only"], "p_mcnemar_exact": f"{res['p_value']:.4g}"})
            md.append([f"{labels.get(a, a)} vs {labels.get(b, b)}", t if t != "all" else "**all**", str(res["pairs"]),
                       f"{res['a']['k']} vs {res['b']['k']}", str(res["a_only"]), str(res["b_only"]),
                       f"{res['p_value']:.3g}"])
    return render((csv_rows, md, ["pair", "task", "n", "successes", "only policy", "only reference", "p"]))


def quick_tables(out: Path) -> dict[str, str]:
    """Every table of a quick results folder, computed from its shipped episodes alone."""

    manifest, recs = read_shipped(out)
    labels = {k: p["label"] for k, p in manifest["policies"].items()}
    csv_text, md = learning_table([(labels[k], summarize(rs)) for k, rs in recs.items()])
    p_csv, p_md = paired_table(recs, labels)
    tables = {"metaworld.csv": csv_text, "metaworld.md": md, "paired.csv": p_csv, "paired.md": p_md}
    fails = failure_table([(labels[k], rs) for k, rs in recs.items()])
    if fails is not None:  # episodes that record progress (evaluated since it was recorded)
        tables["failures.csv"], tables["failures.md"] = render(fails)
    return tables


def results_tables(out: Path) -> dict[str, str]:
    """Every table of a shipped results folder, by the scale its manifest names (folders without: quick)."""
    recorded = json.loads((out / MANIFEST).read_text()).get("scale")
    scale = Scale(**recorded) if recorded else SCALES["quick"]
    if scale.runner == "libero":
        from mindvla.experiments.libero import libero_tables

        return libero_tables(out, scale)
    return quick_tables(out)


def write_quick_tables(out: Path) -> dict[str, str]:
    tables = quick_tables(out)
    for name, text in tables.items():
        atomic_write_text(out / name, text)
    return tables


def seeds_table(dirs: list[Path], policies: tuple[str, ...] = ("A0", "A6"), base: str = "A0") -> tuple[str, str]:
    """Per seed (one results folder each) every policy's success, the mean over seeds, and a pooled paired test
    against ``base``: the exact McNemar test on the discordant pairs summed over seeds (under the null each
    discordant pair is equally likely either way in every seed, so the pooled count is Binomial(b + c, 1/2)).
    That test is about these trained policies; the seed as the unit (what another training run would give) is
    the mean ± s.e.m. of the per-seed differences and their two-sided one-sample t test (n - 1 df)."""

    return seeds_table_from([read_shipped(d)[1] for d in dirs], [d.name for d in dirs], policies, base)


def seeds_table_from(shipped: list[dict[str, list[dict[str, Any]]]], names: list[str],
                     policies: tuple[str, ...] = ("A0", "A6"), base: str = "A0") -> tuple[str, str]:
    """``seeds_table`` from one policy -> episode records dict per seed (``names``: the seeds' column names)."""
    csv_rows, md = [], []
    base_rates = [sum(bool(r["success"]) for r in recs.get(base, [])) / max(len(recs.get(base, [])), 1)
                  for recs in shipped]
    for key in policies:
        rates, cells = [], []
        b_sum = c_sum = 0
        for recs in shipped:
            rs = recs.get(key, [])
            k, n = sum(bool(r["success"]) for r in rs), len(rs)
            rates.append(k / n if n else float("nan"))
            cells.append(f"{k}/{n} ({100 * k / max(n, 1):.0f}%)")
            if key != base and base in recs:
                res = compare(rs, recs[base])
                b_sum += res["a_only"]
                c_sum += res["b_only"]
        mean = sum(rates) / len(rates)
        p = mcnemar_exact(b_sum, c_sum) if key != base else None
        # the training seed as the unit: per-seed differences, their mean and standard error
        diffs = [100 * (r - b) for r, b in zip(rates, base_rates, strict=True)]
        d_mean = sum(diffs) / len(diffs)
        d_sem = (sum((d - d_mean) ** 2 for d in diffs) / (len(diffs) - 1) / len(diffs)) ** 0.5 if len(diffs) > 1 \
            else float("nan")
        t_p = one_sample_t_p(diffs) if key != base and len(diffs) > 1 else None
        csv_rows.append({"policy": key, **{f"seed_{i}": f"{r:.4f}" for i, r in enumerate(rates)},
                         "mean": f"{mean:.4f}", "pooled_only_policy": b_sum if key != base else "",
                         "pooled_only_base": c_sum if key != base else "",
                         "pooled_p_mcnemar_exact": f"{p:.4g}" if p is not None else "",
                         "diff_mean_pp": f"{d_mean:.2f}" if key != base else "",
                         "diff_sem_pp": f"{d_sem:.2f}" if key != base and len(diffs) > 1 else "",
                         "diff_t_p": f"{t_p:.4g}" if t_p is not None else ""})
        over = (f"{d_mean:+.1f} ± {d_sem:.1f}" if len(diffs) > 1 else f"{d_mean:+.1f} (one seed)") + \
            f" ({', '.join(f'{d:+.1f}' for d in diffs)})"
        md.append([key, *cells, f"{100 * mean:.1f}%",
                   f"{b_sum} vs {c_sum}, p = {p:.3g}" if p is not None else "(reference)",
                   over if key != base else "(reference)",
                   "(reference)" if key == base else f"p = {t_p:.3g}" if t_p is not None else "(one seed)"])
    return render((csv_rows, md, ["policy", *names, "mean", f"pooled vs {base}: only policy vs only {base}, exact p",
                                  f"vs {base} per seed (points): mean ± s.e.m. over seeds (each seed)",
                                  "seed as the unit: one-sample t, p"]))


# ---------------------------------------------------------------- the quick scale


def run_quick(scale: Scale, out: Path, work: Path, seed: int = 0, command: str | None = None) -> dict[str, Any]:

    t0 = time.perf_counter()
    sha = git_sha()  # before this run writes its results (into the work tree, when --out is results/)
    out.mkdir(parents=True, exist_ok=True)
    clock = Stopwatch(work / "timings.json", out / "timings.json")
    sections: list[tuple[str, str]] = []
    suite = "metaworld_mt10"
    rec = scale.record_workers or scale.workers
    demos = work / "demos" / suite
    sup = work / "supervision" / suite
    teachers: dict[str, str] = {}
    if scale.metaworld_tasks:
        clock.run("demos (metaworld)", _demos, suite, scale.metaworld_tasks, scale.demo_counts(), demos,
                  scale.image_size, seed, rec)
        clock.run("supervision (metaworld)", _supervise, demos, sup, rec, scale.candidates, scale.reconstruct)
        teachers = _teachers(sup)
        # the model sees the demos' size (a --set model.image_size=... in scale.overrides still wins)
        overrides = [f"model.image_size={scale.image_size}"] + scale.overrides + [
            f"train.steps={scale.train_steps}", f"train.batch_size={scale.batch_size}", f"train.seed={seed}"]
        grid = work / "grid"
        clock.run("train + eval A0, A6 (metaworld)", run_ablation, [suite], scale.variants, demos, grid,
                  supervision=sup, preset=scale.preset, overrides=overrides, tasks=scale.metaworld_tasks,
                  rollouts_per_task=scale.rollouts, max_steps=scale.max_steps, seed=seed, image_size=scale.image_size,
                  jobs=scale.jobs, workers=scale.workers, init_stream=scale.eval_stream)
        plan = protocols.build_plan(suite, tasks=scale.metaworld_tasks, rollouts_per_task=scale.rollouts,
                                    max_steps=scale.max_steps, seed=seed, init_stream=scale.eval_stream)
        replay_dir = eval_dir_for(work / "replay", suite, scale.eval_stream)
        clock.run("open-loop replay baseline", _replay, demos, suite, plan, replay_dir, scale.workers,
                  scale.image_size)
        sources = {"replay": replay_dir,
                   **{v: eval_dir_for(work / "grid" / "runs" / v, suite, scale.eval_stream) for v in scale.variants}}
        ship_episodes(out, sources, command=command or _command(scale, out, work, seed), bench_sha=sha,
                      labels={"replay": "open-loop replay (blind)",
                              **{v: f"{v} ({scale.preset}, {scale.train_steps} steps)" for v in scale.variants}})
        tables = write_quick_tables(out)
        where = ("validation placements, not the benchmark's init states" if scale.eval_stream == "validation"
                 else "held-out init states")
        sections.append((f"metaworld: success rate ({scale.rollouts} seeded rollouts per task on {where}, "
                         f"{plan[0]['max_steps']}-step cap; n, Wilson 95%)", tables["metaworld.md"]))
        sections.append(("Paired tests (identical episodes, exact McNemar)", tables["paired.md"]))
        if "failures.md" in tables:
            sections.append(("Where the failed episodes stopped (metaworld's step info: the object held above its "
                             "start; its distance from the goal, reach: the hand's)", tables["failures.md"]))
        atomic_write_text(out / "supervision.md", supervision_table(sup))
        sections.append(("Target supervision per task (from the supervision audit)", supervision_table(sup)))

    wall = sum(clock.stages.values())
    readme = _readme(scale, out, clock.stages, teachers, seed, sections, wall, sha,
                     command or _command(scale, out, work, seed))
    atomic_write_text(out / "README.md", readme)
    return {"out": str(out), "stages": clock.stages, "wall_s": round(time.perf_counter() - t0, 1)}


TEACHER_FLAGS = ("vggt", "vae", "sam3", "clip", "qwen")  # --vggt ... --qwen: local teacher paths of the paper scale


def _paper_overrides(scale: Scale, teachers: dict[str, str | None], seed: int) -> list[str]:
    """Training overrides of every paper run: the scale's, the seed, CLIP as the text encoder when given."""
    extra = [f"model.text_path={teachers['clip']}"] if teachers.get("clip") else []
    return scale.overrides + extra + [f"train.seed={seed}"]


def paper_plan(scale: Scale, demos_root: Path | None, teachers: dict[str, str | None]) -> list[dict[str, Any]]:
    """The paper scale's stages in run order: what each trains or evaluates and how many steps or episodes."""
    stages: list[dict[str, Any]] = [{"stage": f"supervision ({s})", "kind": "supervision", "suite": s,
                                     "demos": str(demos_root / s) if demos_root else None}
                                    for s in ("libero_90", *PAPER_SUITES)]
    for v in scale.variants:  # each variant its own pretraining: A0 never starts from an A6 run
        stages.append({"stage": f"pretrain {v} (libero_90)", "kind": "train", "variant": v,
                       "steps": scale.train_steps})
    for s in PAPER_SUITES:
        n = scale.rollouts * len(protocols.task_names(s))
        for v in scale.variants:
            stages.append({"stage": f"finetune {v} ({s})", "kind": "train", "variant": v, "suite": s,
                           "steps": scale.libero_train_steps})
            stages.append({"stage": f"eval {v} ({s})", "kind": "eval", "variant": v, "suite": s, "episodes": n,
                           "max_steps": protocols.protocol_for(s).max_steps})
    for v in [x for x in ("A0", "A6") if x in scale.variants] if scale.chains else []:
        stages.append({"stage": f"chains {v} ({scale.chains})", "kind": "eval", "variant": v, "suite": "chains",
                       "episodes": scale.chains, "max_steps": 5 * protocols.protocol_for("chains").max_steps})
    for st in stages:
        st["teachers"] = {k: v for k, v in teachers.items() if v}
    return stages


def measure_costs(scale: Scale, device: str) -> dict[str, Any]:
    """Seconds per training step of Mind-VLA (the scale's preset, random weights of the official sizes, this device
    and batch; every variant is costed at it, an upper bound for those with fewer losses) and per LIBERO control
    step (physics + rendering at the scale's image size, this machine; the policy's time is not included)."""
    from benchmarks.train_overhead import time_row
    from mindvla.sims import make_env

    train_ms = time_row(scale.preset, "mindvla", batch=scale.batch_size, device=device)  # one model in memory
    env = make_env("libero_goal", 0, image_size=scale.image_size)
    env.reset(init_state=0)
    t = time.perf_counter()
    n = 20
    for _ in range(n):
        env.step([0.0] * 7)
    env_s = (time.perf_counter() - t) / n
    env.close()
    return {"train_step_s": train_ms / 1000, "env_step_s": env_s, "device": device}


def estimate(plan: list[dict[str, Any]], costs: dict[str, Any]) -> list[dict[str, Any]]:
    """Each stage's estimated seconds: training steps x step time; episodes x step cap x simulator step (every
    episode to its cap, the policy's time left out); supervision is not estimated (None)."""
    out = []
    for st in plan:
        sec = None
        if st["kind"] == "train":
            sec = st["steps"] * costs["train_step_s"]
        elif st["kind"] == "eval":
            sec = st["episodes"] * st["max_steps"] * costs["env_step_s"]
        out.append({**st, "estimated_s": sec})
    return out


def run_paper(scale: Scale, out: Path, work: Path, demos_root: Path | None, seed: int = 0,
              teachers: dict[str, str | None] | None = None, dry_run: bool = False,
              device: str | None = None) -> dict[str, Any]:
    """The seed's protocol: per variant, LIBERO-90 pretraining and per-suite finetuning from that variant's own
    pretraining; 20 rollouts per task on the four suites; the first ``scale.chains`` chains for A0 and A6 (their
    LIBERO-Goal runs). Meant for GPUs: ``torchrun --nproc-per-node N -m mindvla_cli bench --scale paper ...``;
    every stage resumes. ``teachers``: local paths (vggt, vae, sam3, clip, qwen), recorded in every run;
    ``dry_run``: print the plan and its cost estimated from step times measured here, run nothing."""

    teachers = {k: (teachers or {}).get(k) for k in TEACHER_FLAGS}
    plan = paper_plan(scale, demos_root, teachers)
    if dry_run:
        dev = device or ("cuda" if torch.cuda.is_available() else "cpu")
        rows = estimate(plan, measure_costs(scale, dev))
        total = sum(r["estimated_s"] or 0 for r in rows)
        for r in rows:
            est = "not estimated" if r["estimated_s"] is None else f"{r['estimated_s'] / 3600:.1f} h"
            what = f"{r['steps']} steps" if r["kind"] == "train" else (
                f"{r['episodes']} episodes x <= {r['max_steps']} steps" if r["kind"] == "eval" else
                r["demos"] or "--demos-root/" + r["suite"])
            print(f"{r['stage']:<34} {what:<32} {est}")
        print(f"total (training, and simulation with every episode to its cap; policy inference not included; one "
              f"{dev} process): {total / 3600:.1f} h; teachers: "
              + (", ".join(f"{k}={v}" for k, v in teachers.items() if v) or "embedded stand-ins"))
        return {"out": str(out), "plan": rows, "estimated_s": total}
    if demos_root is None:
        raise UsageError("--scale paper needs --demos-root DIR holding <suite>/*.hdf5 "
                         "(official LIBERO files or `mindvla demos` output) for libero_90 and the four suites")
    for s in ("libero_90", *PAPER_SUITES):
        if not (demos_root / s).is_dir():
            raise UsageError(f"{demos_root / s}: no such folder (--demos-root needs <suite>/*.hdf5 for libero_90 "
                             "and the four suites)")
    sha = git_sha()
    clock = Stopwatch(work / "timings.json", out / "timings.json")
    overrides = _paper_overrides(scale, teachers, seed)
    paths = {"vggt": teachers["vggt"], "vae": teachers["vae"], "clip": teachers["clip"], "sam3": teachers["sam3"],
             "parser": teachers["qwen"], "device": device or ("cuda" if torch.cuda.is_available() else "cpu")}
    for s in ("libero_90", *PAPER_SUITES):
        clock.run(f"supervision ({s})", build_supervision, demos_root / s, work / "supervision" / s,
                  workers=scale.workers, rrd=False, teacher_paths=paths, candidates=scale.candidates,
                  reconstruct=scale.reconstruct)
    for v in scale.variants:
        cfg = variant_config(v, scale.preset, overrides + [f"train.steps={scale.train_steps}"])
        clock.run(f"pretrain {v} (libero_90)", train_cell, cfg, demos_root / "libero_90",
                  work / "supervision" / "libero_90", work / "pretrain" / v)
    grid = work / "grid"
    clock.run("A0-A6 grid (finetune + eval, four suites)", run_ablation, list(PAPER_SUITES), scale.variants,
              demos_root, grid, supervision=work / "supervision", preset=scale.preset,
              overrides=overrides + [f"train.steps={scale.libero_train_steps}"],
              init=str(work / "pretrain" / "{variant}"),
              rollouts_per_task=scale.rollouts, seed=seed, image_size=scale.image_size, jobs=scale.jobs,
              workers=scale.workers)
    sections = []
    if scale.chains:
        from mindvla.experiments.ablate import evaluate_cell, run_dir_for

        cplan = protocols.build_plan("chains", chains=scale.chains, seed=seed)
        for v in [x for x in ("A0", "A6") if x in scale.variants]:
            clock.run(f"chains {v}", evaluate_cell, run_dir_for(grid, "libero_goal", v, len(PAPER_SUITES)), "chains",
                      cplan, workers=scale.workers, image_size=scale.image_size)
    if (grid / "ablation.md").exists():
        sections.append(("Ablation (Table III layout)", (grid / "ablation.md").read_text()))
    wall = sum(clock.stages.values())
    atomic_write_text(out / "README.md", _readme(scale, out, clock.stages, {}, seed, sections, wall, sha,
                                                 f"mindvla bench --scale {scale.name} --out {out}"))
    return {"out": str(out), "stages": clock.stages}


def run_seeds(scale: Scale, out: Path, work: Path, seeds: list[int]) -> dict[str, Any]:
    """The quick scale once per seed (``out/seed<k>``, work in ``work/seed<k>``; a seed already finished is
    only re-tabulated), then ``out/seeds.md`` / ``.csv`` over every ``out/seed*`` folder: each seed's rates,
    their mean and the pooled paired test (``seeds_table``)."""
    res = {}
    for k in seeds:
        res[k] = run_quick(scale, out / f"seed{k}", work / f"seed{k}", k,
                           command=f"mindvla bench --scale {scale.name} --seeds {k} --out {out}")
    dirs = seed_dirs(out)
    md = write_seeds_table(out, dirs)
    walls = {d.name: sum(json.loads((d / "timings.json").read_text()).values()) / 60 for d in dirs
             if (d / "timings.json").exists()}
    hw = hardware()
    atomic_write_text(out / "README.md", "\n".join([
        f"# mindvla bench — scale `{scale.name}`, {len(dirs)} seed(s)", "",
        f"Produced by `mindvla bench --scale {scale.name} --seeds {','.join(d.name[4:] for d in dirs)} --out {out}`; "
        "each `seed<k>/` holds its tables, README (scale, versions, stage times), `manifest.json` and the "
        "episodes every figure comes from. Evaluation runs on "
        + ("validation placements (choosing a scale; not the benchmark)" if scale.eval_stream == "validation"
           else "the benchmark's init states") + "; every demo was recorded "
        "from the separate stream of fresh placements (held out by construction, checked in each "
        "`heldout.json`).", "",
        f"- hardware: {hw['cpu']}, {hw['cores']} cores" + (f", GPU {hw['gpu']}" if hw["gpu"] else ", no GPU"),
        "- wall time per seed: " + ", ".join(f"{k} {v:.1f} min" for k, v in walls.items()), "",
        "## Success over all tasks per seed (n per cell in the cell), mean over seeds, pooled paired test, the seed "
        "as the unit (mean ± s.e.m. of the per-seed differences, one-sample t)", "",
        md, "Per-task tables and per-task paired tests: `seed<k>/metaworld.md`, `seed<k>/paired.md`.", ""]))
    return {"out": str(out), "seeds": res}


def seed_dirs(out: Path) -> list[Path]:
    """``out/seed<k>`` folders that hold shipped results, in seed order."""
    return sorted((d for d in out.glob("seed*") if d.name[4:].isdigit() and (d / MANIFEST).exists()),
                  key=lambda d: int(d.name[4:]))


def write_seeds_table(out: Path, dirs: list[Path]) -> str:
    csv_text, md = seeds_table(dirs)
    atomic_write_text(out / "seeds.csv", csv_text)
    atomic_write_text(out / "seeds.md", md)
    return md


def run_bench(scale_name: str, out: str | Path, work: str | Path | None = None, seed: int = 0,
              demos_root: str | Path | None = None, overrides: list[str] | None = None,
              seeds: list[int] | None = None, only: str | None = None,
              teachers: dict[str, str | None] | None = None, dry_run: bool = False,
              scale_set: list[str] | None = None, grid_variants: list[str] | None = None) -> dict[str, Any]:
    if scale_name not in SCALES:
        raise UsageError(f"unknown scale {scale_name!r}; valid: {', '.join(SCALES)}")
    scale = scale_with(SCALES[scale_name], scale_set or [])
    if overrides:
        scale = Scale(**{**asdict(scale), "overrides": scale.overrides + list(overrides)})
    out = Path(out)
    work = Path(work) if work else out / "work"
    if scale.runner == "libero":
        from mindvla.experiments.libero import parse_stages, run_libero

        return run_libero(scale, out, work, seeds, parse_stages(only), grid_variants)
    if only or grid_variants:
        raise UsageError(f"--only and --grid-variants apply to the libero scales, not --scale {scale_name}")
    if scale.runner == "quick":
        scale.demo_counts()  # a bad task_demos item refused before anything runs
        if scale.eval_stream not in protocols.INIT_STREAMS:
            raise UsageError(f"--scale-set eval_stream={scale.eval_stream}: want one of "
                             f"{', '.join(protocols.INIT_STREAMS)}")
        return run_seeds(scale, out, work, seeds or [seed])
    return run_paper(scale, out, work, Path(demos_root) if demos_root else None, seed, teachers=teachers,
                     dry_run=dry_run)
