"""Record scripted-expert demonstrations of any suite as LIBERO-layout HDF5 (``mindvla demos``).

    from mindvla.demos import record_demos
    report = record_demos("metaworld_mt10", "all", per_task=50, out_dir="demos/metaworld_mt10", workers=2)

Per task: the env is built once; attempt ``a`` starts from fresh placement ``a`` of the demo stream
``seed`` (``SimEnv.reset_fresh``: never an evaluation init state) with episode seed
``seed * 1_000_003 + a`` (the expert's action noise is seeded with it too, so demos differ and a rerun
reproduces them); only successful episodes are kept (with ``occlusion``: successful and without
arm-occluder contact), until ``per_task`` are kept or ``max_attempts`` are spent. Each task's file
``DIR/<task>.hdf5`` is written under a temporary name and renamed when complete, so a rerun skips
finished tasks (their report row is read back from the file's attributes) and never sees a half file; a
rerun with a larger ``per_task`` goes on along the same stream from the next attempt and appends to a copy
of the file (the result equals one recording of the larger count).
``actions`` holds what the expert meant at each recorded state: its noise-free ``label`` where it has
one (metaworld: the noisy action is executed, the clean one recorded), else the executed action.

``continuations`` (LIBERO-Goal only, the chains' scene): that share of the attempts (chosen per attempt by a
hash of stream, task and attempt) first runs the scripted expert of another task that may precede this one in
a chain (``chains.predecessors``; drawn the same way), unrecorded and unrendered, up to the chains' step budget,
and then records this task from where it left the scene: the arm where the other task ended, the drawer open, the
bowl moved. What CALVIN-style chains ask of a policy (no reset between subtasks) and fresh starts never show
it. A prelude that fails counts as a failed attempt; demo attrs ``prelude`` / ``prelude_steps`` name it.

``cameras=False`` (table mode) renders nothing, writes no HDF5 and runs exactly ``per_task`` attempts
per task: the expert table with an unbiased success rate. The report goes to ``DIR/experts.md`` and
``DIR/experts.csv``.

HDF5 content: ``data/demo_i/{actions, states, rewards (1 at success), dones, obs/{agentview_rgb,
eye_in_hand_rgb, ee_states, gripper_states, joint_states}}``; with ``with_depth_seg`` also
``obs/agentview_depth``, ``obs/agentview_seg`` and ``object_poses/<name>``; demo attrs (provenance)
``init_stream`` ("demo"), ``init_stream_seed``, ``init_index``, ``init_fingerprint`` (the first simulator
state, ``SimEnv.fingerprint``), ``seed``, ``scene_layout`` (the world bodies' poses the reset chose, which the
flat states do not hold: ``mindvla.sims.replay``) (and ``occluded_fraction``); data attrs ``problem_info``
(language), ``env_args`` (JSON: suite, task, image_size, cameras, ``render`` = the env's render settings,
instance names, camera_K / camera_T_world, occlusion), ``bddl_file_content``
(LIBERO), ``mindvla_attempts`` / ``mindvla_successes`` / ``mindvla_seed`` / ``mindvla_seconds`` (the
recording's wall time, kept in the report when a finished file is skipped).
"""

from __future__ import annotations

import csv
import io
import json
import multiprocessing as mp
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mindvla.errors import UsageError
from mindvla.formats.hdf5 import Demo, DemoFile, DemoFileError, DemoWriter
from mindvla.runs import atomic_write_text, spawn_pool
from mindvla.sims import make_env, make_expert, resolve_task, resolve_tasks
from mindvla.sims.lod import default_meshes, parse_meshes, with_legacy_render
from mindvla.sims.replay import env_model, root_body_poses
from mindvla.sims.suites import get_suite

OBS_KEYS = ("agentview_rgb", "eye_in_hand_rgb", "ee_states", "gripper_states", "joint_states")
DEPTH_SEG_KEYS = ("agentview_depth", "agentview_seg", "agentview_robot_mask")
DEFAULT_NOISE = {"metaworld": 0.1}  # suite prefix -> action noise std; others: the expert's own default
LEGACY_SETTINGS = {"arm_init_noise": 0.0, "continuations": 0.0}  # what a file recorded before a setting existed did


@dataclass
class TaskReport:
    suite: str
    task: str
    attempts: int = 0
    successes: int = 0  # successful episodes (kept ones, unless table mode)
    kept: int = 0  # demos written
    mean_length: float = float("nan")  # mean steps of the successful episodes
    contacts: int = 0  # episodes with arm-occluder contact (occlusion only)
    mean_occluded: float = float("nan")  # mean measured hidden fraction (occlusion only)
    worst_occluded: float = float("nan")  # the measured fraction farthest from the request
    seconds: float = 0.0
    skipped: bool = False  # finished earlier; row read back from the file
    file: str = ""

    @property
    def success_rate(self) -> float:
        return self.successes / self.attempts if self.attempts else float("nan")


@dataclass
class DemoReport:
    suite: str
    out_dir: str
    rows: list[TaskReport] = field(default_factory=list)
    table_path: str = ""

    def to_markdown(self, command: str = "") -> str:
        return report_markdown(self.suite, self.rows, command)


def _episode_seed(seed: int, attempt: int) -> int:
    return seed * 1_000_003 + attempt


def _default_noise(suite: str, noise: float | None) -> float | None:
    if noise is not None:
        return noise
    return next((v for k, v in DEFAULT_NOISE.items() if suite.startswith(k)), None)


def run_prelude(env: Any, task: str, obs: dict[str, Any], seed: int) -> tuple[bool, dict[str, Any], int]:
    """Run the scripted expert of LIBERO-Goal subtask ``task`` in ``env`` (whatever task it was built for; one
    scene), rendering nothing, until its goal holds or the chains' step budget is spent: (reached, the
    observation of the state it left, rendered as the env renders, steps)."""
    from mindvla.sims.chains import CHAIN_STEPS, GoalView, goal_of

    goal = goal_of(task)
    expert = make_expert(GoalView(env, goal))
    expert.reset(obs, seed=seed)
    cams, depth_seg = env.cameras, env.depth_seg
    env.cameras = env.depth_seg = False  # the prelude's frames are never read
    reached, steps = False, 0
    try:
        while steps < CHAIN_STEPS:
            obs, *_ = env.step(np.asarray(expert.act(obs), np.float32))
            steps += 1
            reached = env.check_predicates(goal)
            if reached or getattr(expert, "failed", False):
                break
    finally:
        env.cameras, env.depth_seg = cams, depth_seg
    return reached, {**obs, **env.observe()}, steps


def run_episode(env: Any, expert: Any, index: int, seed: int, record: bool, max_steps: int | None = None,
                stream_seed: int = 0, prelude: str | None = None
                ) -> tuple[bool, int, dict[str, Any] | None, dict[str, Any]]:
    """One expert episode from fresh placement ``index`` of demo stream ``stream_seed`` (after ``prelude``'s
    expert, see ``run_prelude``); returns (success, steps, recorded arrays or None, episode info)."""
    obs = env.reset_fresh(index, stream_seed=stream_seed, seed=seed)
    first = {k: obs[k] for k in ("camera_K", "camera_T_world") if k in obs}
    fingerprint = env.fingerprint()  # the fresh placement: what the held-out check compares
    model = env_model(env)  # what the reset moved that no state holds (LIBERO's fixtures): the world bodies' poses
    layout = root_body_poses(model) if model is not None else {}
    prelude_steps = 0
    if prelude is not None:
        reached, obs, prelude_steps = run_prelude(env, prelude, obs, seed)
        if not reached:
            return False, 0, None, {"contact": False, "occluded_fraction": None, "first_obs": first,
                                    "fingerprint": fingerprint, "prelude_steps": prelude_steps, "layout": layout}
    expert.reset(obs, seed=seed)
    cap = min(max_steps or env.max_steps, env.max_steps)
    frames: dict[str, list] = {}
    poses: dict[str, list] = {}
    actions, states, successes = [], [], []
    contact = False
    success = False
    get_state = getattr(env, "get_state", None)
    for _ in range(cap):
        action = np.asarray(expert.act(obs), np.float32)
        label = np.asarray(getattr(expert, "label", action), np.float32)  # noise-free action where the expert has one
        if record:
            for k in OBS_KEYS + DEPTH_SEG_KEYS:
                if k in obs:
                    frames.setdefault(k, []).append(obs[k])
            for name, pose in obs.get("object_poses", {}).items():
                poses.setdefault(name, []).append(pose)
            if get_state is not None:
                states.append(get_state())
        actions.append(label)
        obs, _, success, info = env.step(action)
        successes.append(float(success))
        contact = contact or bool(info.get("occluder_contact", False))
        if success or getattr(expert, "failed", False):  # an expert may give up early (LIBERO)
            break
    ep_info = {"contact": contact, "occluded_fraction": obs.get("occluded_fraction"), "first_obs": first,
               "fingerprint": fingerprint, "prelude_steps": prelude_steps, "layout": layout}
    if not record:
        return success, len(actions), None, ep_info
    arrays = {"actions": np.stack(actions), "obs": {k: np.stack(v) for k, v in frames.items()},
              "states": np.stack(states) if states else None, "rewards": np.asarray(successes),
              "poses": {k: np.stack(v) for k, v in poses.items()}}
    return success, len(actions), arrays, ep_info


def _env_args(env: Any, suite: str, task: str, obs: dict[str, Any], settings: dict[str, Any]) -> dict[str, Any]:
    image_size = settings["image_size"]
    # env_name / type / env_kwargs: the keys robomimic-style readers expect (type 1 = robosuite, 2 = gym)
    args: dict[str, Any] = {
        "env_name": task, "type": get_suite(suite).hdf5_env_type,
        "env_kwargs": {"suite": suite, "task": task, "camera_heights": image_size, "camera_widths": image_size},
        "suite": suite, "task": task, **{k: v for k, v in settings.items() if k != "continuations" or v},
        "camera_names": getattr(env, "camera_names", {}), "action_dim": int(env.action_dim),
        "max_steps": int(env.max_steps), "render": env.render_settings(),
        "instance_names": {str(k): v for k, v in env.instance_names.items()},
    }
    if "camera_K" in obs:
        args["camera_K"] = np.asarray(obs["camera_K"]).tolist()
        args["camera_T_world"] = np.asarray(obs["camera_T_world"]).tolist()
    elif hasattr(env, "camera_matrices"):
        mats = env.camera_matrices()
        if mats:
            cam = next(iter(mats.values()))
            args["camera_K"], args["camera_T_world"] = cam["K"], cam["T_world"]
    return args


def task_path(out_dir: str | Path, task: str) -> Path:
    return Path(out_dir) / f"{task}.hdf5"


def _previous(path: Path, settings: dict[str, Any]) -> dict[str, Any] | None:
    """What an earlier complete file of this task holds (None: no readable file).

    A file recorded with other ``settings`` (image size, depth/segmentation, occlusion) is an error."""
    if not path.exists():
        return None
    try:
        with DemoFile(path) as f:
            attrs, names = f.attrs, f.demo_names()
            env_args = f.env_args
            lengths = [f.length(d) for d in names]
            fractions = [float(f.data[d].attrs["occluded_fraction"]) for d in names
                         if "occluded_fraction" in f.data[d].attrs]
    except DemoFileError:
        return None
    for key, want in settings.items():
        have = env_args.get(key, LEGACY_SETTINGS.get(key, want))
        if key == "meshes":
            have = with_legacy_render(dict(env_args.get("render") or {}), env_args.get("suite")).get("meshes", want)
        if have != want:
            raise UsageError(f"{path}: recorded with {key}={have}, this run asks for {key}={want}; "
                             f"use another --out directory or remove the file")
    n = len(names)
    return {"attrs": attrs, "n": n, "lengths": lengths, "fractions": fractions, "env_args": env_args,
            "attempts": int(attrs.get("mindvla_attempts", n)), "seed": attrs.get("mindvla_seed")}


def _previous_row(prev: dict[str, Any], path: Path) -> TaskReport:
    a, lengths = prev["attrs"], prev["lengths"]
    return TaskReport(suite=prev["env_args"].get("suite", ""), task=prev["env_args"].get("task", path.stem),
                      attempts=prev["attempts"], successes=int(a.get("mindvla_successes", prev["n"])),
                      kept=prev["n"], mean_length=float(np.mean(lengths)) if lengths else float("nan"),
                      contacts=int(a.get("mindvla_contacts", 0)), skipped=True, file=str(path),
                      seconds=float(a.get("mindvla_seconds", 0.0)))  # the recording's own time


def _finished(prev: dict[str, Any], path: Path, per_task: int, cap: int) -> TaskReport | None:
    """The report row of an earlier file (``_previous``) that needs nothing more, or None when it must be
    extended: finished when it holds ``per_task`` demos or its attempts reached ``cap`` (the request's budget)."""
    if prev["n"] >= per_task or prev["attempts"] >= cap:
        return _previous_row(prev, path)
    return None


def record_task(suite: str, task: str, per_task: int, out_dir: str | Path | None, seed: int = 0,
                with_depth_seg: bool = False, image_size: int = 128, cameras: bool = True,
                noise: float | None = None, occlusion: float | None = None, max_attempts: int | None = None,
                max_steps: int | None = None, progress: bool | None = None, queue: Any = None,
                meshes: str | None = None, continuations: float = 0.0) -> TaskReport:
    """Record one task (see the module docstring); ``queue`` receives one item per finished attempt."""

    t0 = time.perf_counter()
    task = resolve_task(suite, task)
    _check_continuations(suite, continuations)
    table_mode = not cameras
    path = task_path(out_dir, task) if out_dir is not None and not table_mode else None
    settings = {"image_size": image_size, "with_depth_seg": bool(with_depth_seg), "occlusion": occlusion,
                "continuations": float(continuations)}
    settings["meshes"] = meshes or default_meshes(image_size)
    parse_meshes(settings["meshes"])
    if get_suite(suite).is_libero:
        from mindvla.sims.libero import ARM_INIT_NOISE

        settings["arm_init_noise"] = ARM_INIT_NOISE  # files from before it have none: a different demo stream
    cap = per_task if table_mode else (max_attempts or 3 * per_task + 5)
    prev = _previous(path, settings) if path is not None else None
    if prev is not None:
        row = _finished(prev, path, per_task, cap)
        if row is not None:
            if queue is not None:
                queue.put(("skip", task))
            return row
        if prev["seed"] is not None and int(prev["seed"]) != seed:
            raise UsageError(f"{path}: recorded from demo stream --seed {prev['seed']}, this run asks for "
                             f"--seed {seed}; extend it with the same --seed or use another --out directory")
    if path is not None:  # temporaries of an interrupted earlier run of this task
        for stale in path.parent.glob(f".{path.name}.*.tmp"):
            stale.unlink(missing_ok=True)
    env = make_env(suite, task, image_size=image_size, cameras=cameras, depth_seg=with_depth_seg and cameras,
                   occlusion=occlusion, seed=seed, meshes=settings.get("meshes"))
    expert = make_expert(env, noise=_default_noise(suite, noise), seed=seed)
    row = TaskReport(suite=suite, task=env.task)
    lengths: list[int] = []
    fractions: list[float] = []
    writer = None
    start, seconds_before = 0, 0.0
    if prev is not None:  # a larger --per-task than the file was recorded with: go on along the same stream
        before = _previous_row(prev, path)
        row.attempts, row.successes, row.kept, row.contacts = (before.attempts, before.successes, before.kept,
                                                               before.contacts)
        lengths, fractions = list(prev["lengths"]), list(prev["fractions"])
        start, seconds_before = before.attempts, before.seconds
        writer = DemoWriter.extend(path)
    bar = tqdm(total=cap, desc=env.task, unit="ep", leave=False,
               disable=None if progress is None else not progress) if queue is None else None
    try:
        for attempt in range(start, cap):
            ep_seed = _episode_seed(seed, attempt)
            prelude = prelude_task(task, seed, attempt, continuations)
            ok, steps, arrays, info = run_episode(env, expert, attempt, ep_seed, record=path is not None,
                                                  max_steps=max_steps, stream_seed=seed, prelude=prelude)
            row.attempts += 1
            row.contacts += int(info["contact"])
            if info["occluded_fraction"] is not None:
                fractions.append(float(info["occluded_fraction"]))
            keep = ok and not info["contact"]
            if ok:
                row.successes += 1
                lengths.append(steps)
            if keep and path is not None:
                if writer is None:
                    writer = DemoWriter(path, language=env.language, problem_name=env.task,
                                        env_args=_env_args(env, suite, env.task, info["first_obs"], settings),
                                        bddl=_bddl(env))
                demo_attrs: dict[str, Any] = {"init_stream": "demo", "init_stream_seed": seed, "init_index": attempt,
                                              "init_fingerprint": info["fingerprint"], "seed": ep_seed}
                if info["layout"]:
                    demo_attrs["scene_layout"] = json.dumps(info["layout"])
                if info["occluded_fraction"] is not None:
                    demo_attrs["occluded_fraction"] = float(info["occluded_fraction"])
                if prelude is not None:
                    demo_attrs.update(prelude=prelude, prelude_steps=int(info["prelude_steps"]))
                writer.add(Demo(name="", actions=arrays["actions"], obs=arrays["obs"], states=arrays["states"],
                                rewards=arrays["rewards"], extra={f"object_poses/{k}": v
                                                                  for k, v in arrays["poses"].items()},
                                attrs=demo_attrs))
            if keep:
                row.kept += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(ok=row.successes)
            if queue is not None:
                queue.put(("attempt", task))
            if not table_mode and row.kept >= per_task:
                break
        if writer is not None:
            for k, v in {"mindvla_attempts": row.attempts, "mindvla_successes": row.successes,
                         "mindvla_contacts": row.contacts, "mindvla_seed": seed,
                         "mindvla_max_attempts": cap, "mindvla_per_task": per_task,
                         "mindvla_seconds": round(seconds_before + time.perf_counter() - t0, 1)}.items():
                writer.data.attrs[k] = v
            row.file = str(writer.close())
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    finally:
        if bar is not None:
            bar.close()
        env.close()
    row.mean_length = float(np.mean(lengths)) if lengths else float("nan")
    if fractions:
        row.mean_occluded = float(np.mean(fractions))
        row.worst_occluded = max(fractions, key=lambda f: abs(f - occlusion))
    row.seconds = seconds_before + time.perf_counter() - t0
    return row


def _check_continuations(suite: str, share: float) -> None:
    if not 0.0 <= share <= 1.0:
        raise UsageError(f"--continuations must lie in [0, 1], got {share}")
    if share and suite != "libero_goal":
        raise UsageError(f"--continuations needs the chains' scene (libero_goal), not {suite}")


def prelude_task(task: str, seed: int, attempt: int, share: float) -> str | None:
    """The subtask a continuation attempt starts after (None: a fresh start), drawn by hash of (stream, task,
    attempt): the same attempt always gets the same prelude, whatever else the run records."""
    if share <= 0.0:
        return None
    from mindvla.seeding import stable_seed
    from mindvla.sims.chains import predecessors

    if stable_seed("continuation", seed, task, attempt) % 10_000 >= round(share * 10_000):
        return None
    options = predecessors(task)
    return options[stable_seed("continuation-of", seed, task, attempt) % len(options)] if options else None


def _bddl(env: Any) -> str | None:
    path = getattr(env, "bddl_file", None)
    return Path(path).read_text() if path else None


def _record_task_worker(kwargs: dict[str, Any]) -> TaskReport:
    return record_task(**kwargs)


def record_demos(suite: str, tasks: str | list[str] | None, per_task: int | Mapping[str, int], out_dir: str | Path,
                 seed: int = 0,
                 workers: int = 1, with_depth_seg: bool = False, image_size: int = 128, cameras: bool = True,
                 noise: float | None = None, occlusion: float | None = None, max_attempts: int | None = None,
                 max_steps: int | None = None, progress: bool | None = None, command: str = "",
                 meshes: str | None = None, continuations: float = 0.0) -> DemoReport:
    """Record ``per_task`` successful demos of each task (see the module docstring); writes the report.
    ``per_task`` may map task names to their own counts (a task it does not name: an error)."""

    if seed < 0:
        raise UsageError(f"--seed must be >= 0 (negative streams are reserved for validation), got {seed}")
    if workers < 1:
        raise UsageError(f"--workers must be at least 1, got {workers}")
    _check_continuations(suite, continuations)
    names = resolve_tasks(suite, tasks)
    counts = _task_counts(names, per_task)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    common = dict(suite=suite, out_dir=str(out_dir), seed=seed, with_depth_seg=with_depth_seg,
                  image_size=image_size, cameras=cameras, noise=noise, occlusion=occlusion,
                  max_attempts=max_attempts, max_steps=max_steps, meshes=meshes, continuations=continuations)
    rows: dict[str, TaskReport] = {}
    if workers == 1 or len(names) == 1:
        for name in tqdm(names, desc=suite, unit="task", disable=None if progress is None else not progress):
            rows[name] = record_task(task=name, per_task=counts[name], progress=progress, **common)
    else:
        ctx = mp.get_context("spawn")
        with ctx.Manager() as manager:
            queue = manager.Queue()
            total = sum(k if not cameras else (max_attempts or 3 * k + 5) for k in counts.values())
            bar = tqdm(total=total, desc=suite, unit="ep", disable=None if progress is None else not progress)
            with spawn_pool(min(workers, len(names))) as pool:
                futs = {pool.submit(_record_task_worker, dict(common, task=n, per_task=counts[n], queue=queue)): n
                        for n in names}
                pending = set(futs)
                while pending:
                    while not queue.empty():
                        kind, _ = queue.get()
                        bar.update(1 if kind == "attempt" else 0)
                    done = {f for f in pending if f.done()}
                    for f in done:
                        rows[futs[f]] = f.result()
                    pending -= done
                    if pending:
                        time.sleep(0.2)
            bar.close()
    report = DemoReport(suite=suite, out_dir=str(out_dir), rows=[rows[n] for n in names])
    write_report(report, out_dir, command)
    return report


def _task_counts(names: list[str], per_task: int | Mapping[str, int]) -> dict[str, int]:
    """Each task's demo count from one count or a task -> count mapping (checked: every task named, each >= 1)."""
    if isinstance(per_task, Mapping):
        missing, extra = [n for n in names if n not in per_task], [n for n in per_task if n not in names]
        if missing or extra:
            raise UsageError(f"demo counts: no count for {', '.join(missing) or '-'}; not recorded here: "
                             f"{', '.join(extra) or '-'}")
        counts = {n: int(per_task[n]) for n in names}
    elif per_task < 1:
        raise UsageError(f"--per-task must be at least 1, got {per_task}")
    else:
        counts = {n: int(per_task) for n in names}
    bad = {n: k for n, k in counts.items() if k < 1}
    if bad:
        raise UsageError(f"demo counts must be at least 1, got {', '.join(f'{n}={k}' for n, k in bad.items())}")
    return counts


def report_markdown(suite: str, rows: list[TaskReport], command: str = "") -> str:
    """The per-task expert table as Markdown."""
    occl = any(not np.isnan(r.mean_occluded) for r in rows)
    head = "| task | attempts | successes | success rate | mean length |"
    sep = "|---|---:|---:|---:|---:|"
    if occl:
        head += " occluded fraction (mean, worst) | arm-occluder contacts |"
        sep += "---:|---:|"
    lines = [f"# Scripted experts: {suite}", ""]
    if command:
        lines += ["Produced by:", "", "```bash", command, "```", ""]
    lines += [head, sep]
    tot_a = tot_s = 0
    for r in rows:
        ml = "-" if np.isnan(r.mean_length) else f"{r.mean_length:.1f}"
        line = f"| {r.task} | {r.attempts} | {r.successes} | {100 * r.success_rate:.0f}% | {ml} |"
        if occl:
            of = "-" if np.isnan(r.mean_occluded) else f"{r.mean_occluded:.3f}, {r.worst_occluded:.3f}"
            line += f" {of} | {r.contacts} |"
        lines.append(line)
        tot_a += r.attempts
        tot_s += r.successes
    if rows:
        rate = 100 * tot_s / tot_a if tot_a else float("nan")
        lines.append(f"| **all ({len(rows)} tasks)** | {tot_a} | {tot_s} | {rate:.1f}% | |" + (" | |" if occl else ""))
    return "\n".join(lines) + "\n"


def write_report(report: DemoReport, out_dir: str | Path, command: str = "") -> Path:
    """``DIR/experts.md`` and ``DIR/experts.csv`` (written atomically)."""
    out_dir = Path(out_dir)
    md = out_dir / "experts.md"
    atomic_write_text(md, report.to_markdown(command))
    buf = io.StringIO()
    cols = ["suite", "task", "attempts", "successes", "success_rate", "kept", "mean_length", "contacts",
            "mean_occluded", "worst_occluded", "seconds", "skipped", "file"]
    w = csv.DictWriter(buf, fieldnames=cols)
    w.writeheader()
    for r in report.rows:
        d = asdict(r)
        d["success_rate"] = r.success_rate
        w.writerow({k: d[k] for k in cols})
    atomic_write_text(out_dir / "experts.csv", buf.getvalue())
    report.table_path = str(md)
    return md
