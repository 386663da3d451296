"""Run a plan: simulator workers, one batched policy, ``episodes.jsonl``, resume, torchrun shards.

    main process                                   worker process k (spawn)
    policy.act([obs_0 .. obs_{W-1}])  --action-->  env (built lazily, one per task, reused)
                                      <--obs-----  step, success / cap, video, rerun
    on "done": append one line to episodes.jsonl (flushed), give the slot the next entry

``episodes.jsonl`` holds one JSON line per finished episode. Running the same command again reads
it and skips the entries already there (a line is reused only if its plan entry and checkpoint
hash match), so a killed evaluation resumed gives the same table, no episode lost or doubled.
At the end the file is rewritten in plan order (atomically), so it does not depend on timing.

Under ``torchrun --nproc-per-node N -m mindvla_cli eval ...`` rank r takes every N-th entry, writes
``episodes.rank<r>.jsonl``; after a gloo barrier rank 0 merges everything into ``episodes.jsonl``
and writes the tables. ``--shard i/n`` (one process) writes ``episodes.shard<i>of<n>.jsonl``; a
later run or ``mindvla eval table`` on the same folder reads those parts too.

Policies (``mindvla.policies``: learned, expert, replay, remote) share one API: ``reset(batch_size)``,
``reset_env(i, seed)``, ``act(obs_batch) -> [B, A]``; the expert's actions are computed in the workers.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import multiprocessing as mp
import os
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mindvla.errors import UsageError, UserError
from mindvla.evaluation.heldout import check_held_out, resolve_image_size, training_render
from mindvla.evaluation.protocols import entry_key, entry_signature
from mindvla.runs import atomic_write_json, atomic_write_text, git_sha
from mindvla.seeding import stable_seed
from mindvla.sims import make_expert
from mindvla.sims.chains import GoalView, goal_of
from mindvla.sims.suites import get_suite

EPISODES = "episodes.jsonl"


class EvalError(UserError):
    """An evaluation that cannot run as asked (dimension mismatch, foreign episodes.jsonl...)."""


# ---------------------------------------------------------------- episodes.jsonl


def _read_jsonl(path: Path, repair: bool = False) -> list[dict[str, Any]]:
    """Lines of one episodes file; a half-written last line (killed run) is dropped (and cut if repair)."""
    if not path.exists():
        return []
    raw = path.read_bytes()
    complete = raw[: raw.rfind(b"\n") + 1]
    if repair and len(complete) != len(raw):
        from mindvla.runs import atomic_write_bytes

        atomic_write_bytes(path, complete)
    out = []
    for n, line in enumerate(complete.decode(errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            raise EvalError(f"{path}:{n}: corrupt line (not JSON)") from None
        if not isinstance(rec, dict) or "suite" not in rec:
            raise EvalError(f"{path}:{n}: not an episode record")
        out.append(rec)
    return out


def episode_files(out_dir: str | Path) -> list[Path]:
    """``episodes.jsonl`` and its parts (``episodes.rank*.jsonl``, ``episodes.shard*.jsonl``)."""
    d = Path(out_dir)
    return sorted(p for p in d.glob("episodes*.jsonl") if p.is_file())


def read_episodes(out_dir_or_file: str | Path, repair: bool = False) -> list[dict[str, Any]]:
    """Every finished episode in a folder (main file + parts) or one file; later duplicates dropped."""
    p = Path(out_dir_or_file)
    files = [p] if p.is_file() else episode_files(p)
    seen: dict[str, dict[str, Any]] = {}
    for f in files:
        for rec in _read_jsonl(f, repair=repair):
            key = rec.get("key") or entry_key(rec)
            seen.setdefault(key, rec)
    return list(seen.values())


def _merge_in_plan_order(out_dir: Path, entries: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rewrite ``episodes.jsonl`` with every part merged, plan order first; remove merged parts."""

    records = read_episodes(out_dir)
    order = {entry_key(e): i for i, e in enumerate(entries)}
    records.sort(key=lambda r: (order.get(r["key"], len(order)), r["key"]))
    atomic_write_text(out_dir / EPISODES, "".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
    for f in episode_files(out_dir):
        if f.name.startswith("episodes.rank"):  # torchrun parts; --shard parts are kept for the user
            f.unlink()
    return records


# ---------------------------------------------------------------- worker side


def _torch_threads() -> int | None:
    """torch's intra-op thread count in this (the policy's) process; None without torch."""
    try:
        import torch
    except ImportError:
        return None
    return int(torch.get_num_threads())


def _contact(info: dict[str, Any]) -> bool:
    for k in ("occluder_contact", "contact"):
        if k in info:
            return bool(info[k])
    return False


def _occluded(info: dict[str, Any]) -> float | None:
    for k in ("occluded_fraction", "occluded"):
        if k in info and info[k] is not None:
            return float(info[k])
    return None


class EpisodeRunner:
    """Simulator side of the harness: runs episodes step by step for one slot (in a worker or inline)."""

    def __init__(self, suite: str, *, image_size: int = 128, cameras: bool = True, needs_expert: bool = False,
                 out_dir: str | Path | None = None, keep_envs: int = 2,
                 env_factory: Callable[..., Any] | None = None, render: dict[str, Any] | None = None):
        self.suite, self.image_size, self.cameras, self.render = suite, image_size, cameras, render
        self.spec = get_suite(suite)
        self.chained = self.spec.chained  # episodes are chains of subtasks in one scene
        # envs kept built per slot, least recently used closed first: a LIBERO env holds ~1 GB, and a worker that
        # kept all ten of a suite's tasks outgrew a 24 GB machine with two workers (OOM, measured)
        self.needs_expert, self.keep_envs = needs_expert, max(1, int(keep_envs))
        self.out_dir = Path(out_dir) if out_dir else None
        self.env_factory = env_factory
        self.envs: dict[tuple[str, Any], Any] = {}
        self.env = self.entry = self.expert = None

    # -- envs
    def _env_for(self, entry: dict[str, Any]) -> Any:
        suite, task = self.spec.scene_task(entry.get("task"))
        key = (task, entry.get("occlusion"))
        if key in self.envs:
            self.envs[key] = self.envs.pop(key)  # most recently used last
        else:
            while len(self.envs) >= self.keep_envs:
                with contextlib.suppress(Exception):
                    self.envs.pop(next(iter(self.envs))).close()
            factory = self.env_factory
            if factory is None:
                from mindvla.sims import make_env as factory
            kw: dict[str, Any] = {"image_size": self.image_size, "cameras": self.cameras}
            for k in ("meshes", "collision_geoms"):  # LIBERO: draw as the training demos were drawn
                if self.render and k in self.render:
                    kw[k] = self.render[k]
            if entry.get("occlusion") is not None:
                kw["occlusion"] = entry["occlusion"]
            env = factory(suite, task, **kw)
            if self.cameras and hasattr(env, "render_settings"):
                from mindvla.evaluation.heldout import check_render

                check_render(self.render, env.render_settings(), f"{suite}/{task}")
            self.envs[key] = env
        return self.envs[key]

    def _language(self) -> str:
        if self.chained:
            from mindvla.sims.libero import task_language

            return task_language(str(self.spec.scene_suite), self.entry["subtasks"][self.sub])
        return self.env.language

    def _observe(self, obs: dict[str, Any]) -> dict[str, Any]:
        obs = dict(obs)
        obs["language"] = self._language()
        obs["eval_task"] = self.entry["subtasks"][self.sub] if self.chained else self.entry["task"]
        obs["eval_episode"] = self.entry.get("episode", self.entry.get("chain"))
        obs["eval_init_state"] = self.entry.get("init_state")
        obs["eval_seed"] = stable_seed("policy", self.entry["seed"], self.sub)  # the policy's seed for this (sub)task
        if self.needs_expert:
            obs["expert_action"] = np.asarray(self.expert.act(obs), np.float32)
        self.last_obs = obs
        return obs

    def _new_expert(self, obs: dict[str, Any]) -> None:
        """The scripted expert for the episode (chains: for the current subtask's BDDL goal), seeded
        from the plan entry so that resumed and sharded runs act the same."""

        env = GoalView(self.env, goal_of(self.entry["subtasks"][self.sub])) if self.chained else self.env
        self.expert = make_expert(env)
        self.expert.reset(obs, seed=int(self.entry["seed"]) + self.sub)

    # -- episode protocol
    def start(self, entry: dict[str, Any], video: bool = False, rrd: bool = False) -> dict[str, Any]:
        """Reset for ``entry``, run its no-op steps; returns the first observation for the policy."""
        self.entry, self.sub, self.t, self.steps = entry, 0, 0, 0
        self.sub_steps: list[int] = []
        self.contact, self.occ = False, []
        self.progress: dict[str, float] = {}
        self.action_hash = hashlib.sha256()
        self.env = self._env_for(entry)
        if hasattr(self.env, "set_language") and self.chained:
            self.env.set_language(self._language())
        if entry.get("init_stream") == "validation":
            from mindvla.evaluation.protocols import VALIDATION_STREAM

            obs = self.env.reset_fresh(int(entry["init_state"]), VALIDATION_STREAM, int(entry["seed"]))
        else:
            obs = self.env.reset(int(entry["init_state"]), int(entry["seed"]))
        noop = self.spec.noop_action()
        for _ in range(int(entry.get("wait_steps", 0))):
            obs, _, _, info = self.env.step(noop)
        self.frames: list[np.ndarray] | None = [] if video else None
        self.rec = self._open_rrd() if rrd else None
        self._record(obs, None)
        if self.needs_expert:
            self._new_expert(obs)
        return self._observe(obs)

    def step(self, action: np.ndarray, render: bool = True) -> tuple[str, Any]:
        """Apply one policy action. Returns ("obs", obs), ("subtask", obs) or ("done", record).

        ``render=False``: the policy will not read the next observation, so its camera images are not rendered
        (unless this episode records a video); a new chain subtask renders them anyway (the policy re-plans)."""
        action = np.asarray(action, np.float32)
        self.action_hash.update(action.tobytes())
        skip = self.cameras and not render and self.frames is None and self.rec is None
        if skip:
            self.env.cameras = False
        try:
            obs, _, success, info = self.env.step(action)
        finally:
            self.env.cameras = self.cameras
        self.t += 1
        self.steps += 1
        self._record(obs, action)
        occ = _occluded(info)
        occ = _occluded(obs) if occ is None else occ
        if occ is not None:
            self.occ.append(occ)
        if _contact(info):  # the arm passed through the (visual-only) occluder: recorded, not an end
            self.contact = True
        self._fold_progress(info)
        if self.chained:
            if self.env.check_predicates(goal_of(self.entry["subtasks"][self.sub])):
                self.sub_steps.append(self.t)
                self.sub += 1
                self.t = 0
                if self.sub == len(self.entry["subtasks"]):
                    return "done", self._finish(True)
                if skip:
                    obs = {**obs, **self.env.observe()}
                if self.needs_expert:
                    self._new_expert(obs)
                return "subtask", self._observe(obs)
            if self.t >= int(self.entry["max_steps"]):
                return "done", self._finish(False)
            return "obs", self._observe(obs)
        if success:
            return "done", self._finish(True)
        if self.t >= int(self.entry["max_steps"]):
            return "done", self._finish(False)
        return "obs", self._observe(obs)

    def _fold_progress(self, info: dict[str, Any]) -> None:
        """Fold this step's info into the episode's progress (``min_<key>``, ``max_<key>``, ``final_<key>``) for
        the keys the env names in ``progress_info`` (``SimEnv``)."""
        for key, folds in self.env.progress_info.items():
            if key not in info:
                continue
            v = float(info[key])
            for fold in folds:
                name = f"{fold}_{key}"
                old = self.progress.get(name)
                self.progress[name] = (v if old is None or fold == "final"
                                       else min(old, v) if fold == "min" else max(old, v))

    def _finish(self, success: bool) -> dict[str, Any]:
        rec: dict[str, Any] = {**self.entry, "key": entry_key(self.entry), "success": bool(success),
                               "steps": self.steps, "contact": self.contact,
                               "actions_sha256": self.action_hash.hexdigest()[:16],
                               "occluded_fraction": float(np.mean(self.occ)) if self.occ else None}
        if self.progress:
            rec["progress"] = {k: round(v, 4) for k, v in sorted(self.progress.items())}
        if self.chained:
            rec["completed"] = self.sub
            rec["subtask_steps"] = self.sub_steps
        self._write_media()
        return rec

    # -- media
    def _record(self, obs: dict[str, Any], action: Any) -> None:
        img = obs.get("agentview_rgb")
        if self.frames is not None and img is not None:
            self.frames.append(np.asarray(img))
        if self.rec is not None:
            import rerun as rr

            self.rec.set_time("step", sequence=self.steps)
            for cam in ("agentview_rgb", "eye_in_hand_rgb"):
                if cam in obs:
                    self.rec.log(f"camera/{cam}", rr.Image(np.asarray(obs[cam])))
            if action is not None:
                for j, v in enumerate(np.asarray(action).reshape(-1)):
                    self.rec.log(f"action/{j}", rr.Scalars(float(v)))

    def _media_path(self, sub: str, ext: str) -> Path:
        name = entry_key(self.entry).replace("/", "__")
        d = (self.out_dir or Path(".")) / sub
        d.mkdir(parents=True, exist_ok=True)
        return d / f"{name}.{ext}"

    def _open_rrd(self) -> Any:
        import rerun as rr

        rec = rr.RecordingStream("mindvla_eval", recording_id=entry_key(self.entry))
        self.rrd_path = self._media_path("rrd", "rrd")
        rec.save(str(self.rrd_path))
        rec.log("language", rr.TextLog(self._language()), static=True)
        return rec

    def _write_media(self) -> None:
        if self.frames:
            import imageio.v2 as imageio

            path = self._media_path("videos", "mp4")
            tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.mp4")
            with imageio.get_writer(tmp, fps=20, codec="libx264", macro_block_size=1) as w:
                for f in self.frames:
                    w.append_data(f)
            os.replace(tmp, path)
        self.frames = None
        if self.rec is not None:
            self.rec.flush()
            self.rec = None

    def dims(self) -> dict[str, int | None]:
        state = self.last_obs.get("state")
        return {"action_dim": int(self.env.action_dim),
                "state_dim": None if state is None else int(np.asarray(state).shape[-1])}

    def close(self) -> None:
        for env in self.envs.values():
            with contextlib.suppress(Exception):
                env.close()
        self.envs.clear()


def _worker_main(conn: Any, kwargs: dict[str, Any]) -> None:
    """Worker process loop: ("start", entry, video, rrd) / ("step", action, render) / ("close",)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    runner = EpisodeRunner(**kwargs)
    try:
        while True:
            msg = conn.recv()
            try:
                if msg[0] == "start":
                    obs = runner.start(msg[1], msg[2], msg[3])
                    conn.send(("obs", obs, runner.dims()))
                elif msg[0] == "step":
                    kind, payload = runner.step(msg[1], msg[2])
                    conn.send((kind, payload, None))
                else:
                    break
            except UserError as e:
                conn.send(("usererror", (type(e).__name__, str(e), getattr(e, "exit_code", 1)), None))
            except Exception:
                conn.send(("error", traceback.format_exc(), None))
    except (EOFError, KeyboardInterrupt, BrokenPipeError):
        pass
    finally:
        runner.close()


class _InlineWorker:
    """The worker protocol without a process (``workers=0``): for tests and debugging."""

    def __init__(self, kwargs: dict[str, Any]):
        self.runner = EpisodeRunner(**kwargs)
        self._reply: Any = None

    def send(self, msg: tuple) -> None:
        if msg[0] == "start":
            obs = self.runner.start(msg[1], msg[2], msg[3])
            self._reply = ("obs", obs, self.runner.dims())
        elif msg[0] == "step":
            kind, payload = self.runner.step(msg[1], msg[2])
            self._reply = (kind, payload, None)
        else:
            self.runner.close()

    def recv(self) -> Any:
        return self._reply

    def close(self) -> None:
        self.runner.close()


class _ProcessWorker:
    def __init__(self, ctx: Any, kwargs: dict[str, Any]):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, kwargs), daemon=True)
        self.proc.start()
        child.close()

    def send(self, msg: tuple) -> None:
        self.conn.send(msg)

    def recv(self) -> Any:
        try:
            reply = self.conn.recv()
        except EOFError:
            raise RuntimeError(f"evaluation worker {self.proc.pid} died (exit code {self.proc.exitcode})") from None
        if reply[0] == "usererror":
            name, msg, code = reply[1]
            raise (UsageError(msg) if code == 2 else EvalError(msg))
        if reply[0] == "error":
            raise RuntimeError(f"evaluation worker {self.proc.pid} failed:\n{reply[1]}")
        return reply

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.conn.send(("close",))
        self.proc.join(timeout=10)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(timeout=5)


# ---------------------------------------------------------------- main loop


def _check_dims(policy: Any, suite: str, dims: dict[str, int | None]) -> None:
    bad = []
    for name in ("action_dim", "state_dim"):
        want, have = dims.get(name), getattr(policy, name, None)
        if want is not None and have is not None and int(have) != int(want):
            bad.append(f"{name} {have} but {suite} has {name} {want}")
    if bad:
        who = f"checkpoint {str(getattr(policy, 'checkpoint_hash', '?'))[:12]}"
        if getattr(policy, "run_dir", None) is not None:
            who = f"{policy.run_dir} ({who})"
        raise EvalError(f"{who}: " + "; ".join(bad) + " (the policy does not fit the suite)")


def _rates_text(records: list[dict[str, Any]], suite: str) -> str:
    n = len(records)
    if not n:
        return ""
    if get_suite(suite).chained:
        comp = [int(r.get("completed", 0)) for r in records]
        rates = " ".join(f"{k}/5 {sum(c >= k for c in comp) / n:.0%}" for k in range(1, 6))
        return f"{rates} len {sum(comp) / n:.2f}"
    s = sum(bool(r["success"]) for r in records)
    return f"success {s}/{n} {s / n:.1%}"


def _dist_info() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    return rank, world


def run_plan(policy: Any, suite: str, entries: list[dict[str, Any]], out_dir: str | Path, *,
             plan_hash: str, full_plan: list[dict[str, Any]] | None = None, shard: tuple[int, int] = (0, 1),
             workers: int = 1, videos: int = 0, rrd: bool = False, image_size: int | None = None,
             progress: bool | None = None, env_factory: Callable[..., Any] | None = None,
             extra: dict[str, Any] | None = None, allow_train_init_states: bool = False,
             skip_unread_frames: bool = True) -> list[dict[str, Any]]:
    """Evaluate ``entries`` (this shard of ``full_plan``) with ``policy``; returns the finished records.

    ``videos`` = MP4s of the first k entries of the full plan; ``workers`` = simulator processes
    (0 = run the simulator in this process); ``env_factory`` replaces ``mindvla.sims.make_env``.
    A trained policy (one with a ``run_dir``) is rendered as its training demos were (``image_size``
    None = their size; another size is refused) and is refused a plan that starts where one of its
    training demos started (``heldout.py``), unless ``allow_train_init_states``; the check's record goes to
    ``heldout.json``. With ``skip_unread_frames`` a step whose observation the policy will not read (it says
    so through ``needs_frame(i)``: an action chunk still executing with a one-step history) renders no
    camera images; the episodes are the same either way. Under torchrun (WORLD_SIZE > 1) each rank runs its
    part and rank 0 merges.
    """

    out_dir = Path(out_dir)
    full_plan = full_plan if full_plan is not None else entries
    run_dir = getattr(policy, "run_dir", None)
    image_size = resolve_image_size(run_dir, image_size, default=getattr(policy, "image_size", None) or 128)
    render = training_render(run_dir) if run_dir is not None else None
    held = check_held_out(run_dir, full_plan, allow_train_init_states) if run_dir is not None else None
    out_dir.mkdir(parents=True, exist_ok=True)
    if held is not None:
        atomic_write_json(out_dir / "heldout.json", held)
    rank, world = _dist_info()
    if world > 1:
        import torch.distributed as dist

        if not dist.is_initialized():
            dist.init_process_group("gloo", timeout=_dt.timedelta(hours=72))
        entries = entries[rank::world]
        part = out_dir / f"episodes.rank{rank}.jsonl"
    elif shard[1] > 1:
        part = out_dir / f"episodes.shard{shard[0]}of{shard[1]}.jsonl"
    else:
        part = out_dir / EPISODES

    ckpt = str(getattr(policy, "checkpoint_hash", None))
    _read_jsonl(part, repair=True)  # cut a half-written last line before appending to this file
    done = {r["key"]: r for r in read_episodes(out_dir)}
    todo, finished = [], []
    for e in entries:
        r = done.get(entry_key(e))
        if r is None:
            todo.append(e)
            continue
        if entry_signature(r) != entry_signature(e) or str(r.get("checkpoint_hash")) != ckpt:
            raise EvalError(f"{out_dir}: episode {entry_key(e)} there was run with a different plan entry or "
                            f"checkpoint ({r.get('checkpoint_hash')}); use another --out")
        finished.append(r)
    video_keys = {entry_key(e) for e in full_plan[:videos]}

    if todo:
        t0 = time.perf_counter()
        _run_entries(policy, suite, todo, part, finished, ckpt=ckpt, plan_hash=plan_hash, workers=workers,
                     video_keys=video_keys, rrd=rrd, image_size=image_size, out_dir=out_dir,
                     progress=progress, env_factory=env_factory, extra=extra or {}, render=render,
                     skip_unread_frames=skip_unread_frames,
                     desc=f"eval {suite}" + (f" rank {rank}/{world}" if world > 1 else ""))
        if rank == 0:  # wall seconds of every invocation that ran episodes (lerobot's eval_s)
            timing = out_dir / "eval_time.json"
            spent = json.loads(timing.read_text()).get("eval_s", 0.0) if timing.exists() else 0.0
            atomic_write_json(timing, {"eval_s": round(spent + time.perf_counter() - t0, 1)})
    if world > 1:
        import torch.distributed as dist

        dist.barrier()
        if rank == 0:
            _merge_in_plan_order(out_dir, full_plan)
        dist.barrier()
        dist.destroy_process_group()
    elif shard[1] == 1:
        _merge_in_plan_order(out_dir, full_plan)
    return finished


def _run_entries(policy: Any, suite: str, todo: list[dict[str, Any]], part: Path,
                 finished: list[dict[str, Any]], *, ckpt: str, plan_hash: str, workers: int,
                 video_keys: set[str], rrd: bool, image_size: int, out_dir: Path, progress: bool | None,
                 env_factory: Callable[..., Any] | None, extra: dict[str, Any], desc: str,
                 render: dict[str, Any] | None = None, skip_unread_frames: bool = True) -> None:
    n_slots = max(1, min(workers, len(todo)))
    code = git_sha()  # the evaluating code, in every record: a resumed evaluation may span two versions
    # and the policy's torch threads: another count sums in another order, so a diffusion policy samples other
    # actions (LIBERO-Goal, 1 vs 2 threads: 0 of 37 episodes kept their actions, 5 changed outcome)
    threads = _torch_threads()
    needs_images = getattr(policy, "needs_images", True) or bool(video_keys) or rrd
    kwargs = {"suite": suite, "image_size": image_size, "cameras": needs_images,
              "needs_expert": getattr(policy, "needs_expert", False), "out_dir": str(out_dir),
              "env_factory": env_factory, "render": render}
    if workers == 0:
        pool: list[Any] = [_InlineWorker(kwargs)]
    else:
        ctx = mp.get_context("spawn")
        pool = [_ProcessWorker(ctx, kwargs) for _ in range(n_slots)]
    per_slot = hasattr(policy, "reset_env")  # start a new episode in one slot only
    # a policy that says which slots will read their next observation lets the others skip rendering
    needs_frame = getattr(policy, "needs_frame", None) if skip_unread_frames else None
    needs_frame = needs_frame or (lambda i: True)
    queue = list(reversed(todo))
    obs: list[dict[str, Any] | None] = [None] * len(pool)
    checked = False
    bar = tqdm(total=len(todo), desc=desc, disable=None if progress is None else not progress,
               dynamic_ncols=True)
    bar.set_postfix_str(_rates_text(finished, suite))
    try:
        with open(part, "a") as log:
            policy.reset(len(pool))

            def start(i: int) -> None:
                nonlocal checked
                e = queue.pop()
                pool[i].send(("start", e, entry_key(e) in video_keys, rrd and entry_key(e) in video_keys))
                _, o, dims = pool[i].recv()
                if not checked:
                    _check_dims(policy, suite, dims)
                    checked = True
                obs[i] = o

            active = [False] * len(pool)
            while queue or any(active):
                free = [i for i in range(len(pool)) if not active[i]]
                if queue and free and (per_slot or not any(active)):
                    if per_slot:
                        for i in free:
                            if queue:
                                start(i)
                                active[i] = True
                        for i in free:
                            if active[i]:
                                policy.reset_env(i, seed=obs[i]["eval_seed"])
                    else:  # no per-slot reset: run in waves of len(pool) episodes
                        for i in free:
                            if queue:
                                start(i)
                                active[i] = True
                        policy.reset(len(pool))
                filler = next(o for o in obs if o is not None)
                batch = [o if o is not None else filler for o in obs]
                actions = np.asarray(policy.act(batch))
                reset = []
                for i in range(len(pool)):
                    if active[i]:
                        pool[i].send(("step", actions[i], needs_frame(i)))
                for i in range(len(pool)):
                    if not active[i]:
                        continue
                    kind, payload, _ = pool[i].recv()
                    if kind == "done":
                        rec = {**payload, **extra, "checkpoint_hash": ckpt, "plan_hash": plan_hash,
                               "git_sha": code, "torch_threads": threads}
                        log.write(json.dumps(rec, sort_keys=True) + "\n")
                        log.flush()
                        os.fsync(log.fileno())
                        finished.append(rec)
                        active[i] = False
                        bar.update(1)
                        bar.set_postfix_str(_rates_text(finished, suite))
                    else:
                        obs[i] = payload
                        if kind == "subtask":
                            reset.append(i)
                if per_slot:  # a new chain subtask starts from a fresh policy, as in CALVIN
                    for i in reset:
                        policy.reset_env(i, seed=obs[i]["eval_seed"])
    finally:
        bar.close()
        for w in pool:
            w.close()
