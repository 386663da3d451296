"""Simulated suites behind one interface (``mindvla.sims.base.SimEnv``) and their scripted experts.

    from mindvla.sims import list_suites, list_tasks, make_env, make_expert
    env = make_env("metaworld_mt10", "drawer-close-v3", image_size=128)
    expert = make_expert(env, noise=0.1, seed=0)
    obs = env.reset(init_state=0, seed=0); expert.reset(obs)
    obs, reward, success, info = env.step(expert.act(obs))

Suites: ``metaworld_mt10`` (the ten MT10 tasks), ``metaworld`` (all 50 v3 tasks), and the LIBERO suites
``libero_spatial``, ``libero_object``, ``libero_goal``, ``libero_10``, ``libero_90`` (``mindvla.sims.libero``,
imported only when used). Tasks are named as the suite names them or by index in ``list_tasks(suite)``.
Importing this package sets ``MUJOCO_GL=egl`` when it is unset (before mujoco is imported).
"""

from __future__ import annotations

import logging
import os
import warnings
from typing import Any, Protocol

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

# Third-party messages that tell a user nothing, silenced where the simulators are built (counted in
# SILENCED): robosuite's "no private macro file" advice at import, and metaworld's scripted policies'
# "Constant(s) may be too high" on every action (the env clips actions to [-1, 1], as we do).
SILENCED: dict[str, int] = {}
_KNOWN = {"robosuite macro file": ("private macro file", "setup_macros.py"),
          "metaworld policy constants": ("Constant(s) may be too high",)}


def _known(text: str) -> str | None:
    return next((name for name, parts in _KNOWN.items() if any(p in text for p in parts)), None)


class _Silence(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        name = _known(record.getMessage())
        if name:
            SILENCED[name] = SILENCED.get(name, 0) + 1
        return name is None


def _showwarning(message: Any, category: type, filename: str, lineno: int, file: Any = None,
                 line: str | None = None) -> None:
    name = _known(str(message))
    if name:
        SILENCED[name] = SILENCED.get(name, 0) + 1
        return
    _default_showwarning(message, category, filename, lineno, file, line)


logging.getLogger("robosuite_logs").addFilter(_Silence())
warnings.filterwarnings("ignore", message=r"The 'warn' method is deprecated", category=DeprecationWarning)
_default_showwarning = warnings.showwarning
warnings.showwarning = _showwarning

from mindvla.sims.base import SimEnv, SimError  # noqa: E402
from mindvla.sims.suites import SUITES as _REGISTRY  # noqa: E402
from mindvla.sims.suites import Suite, get_suite  # noqa: E402

SUITES: dict[str, str] = {name: s.description for name, s in _REGISTRY.items()}  # suite -> one-line description

__all__ = ["SUITES", "Expert", "SimEnv", "SimError", "Suite", "get_suite", "goal_objects", "list_suites", "list_tasks",
           "make_env", "make_expert", "resolve_task", "resolve_tasks"]


class Expert(Protocol):
    """A scripted policy with privileged access to its env."""

    def reset(self, obs: dict[str, Any], seed: int | None = None) -> None: ...

    def act(self, obs: dict[str, Any]) -> Any: ...


def list_suites() -> list[str]:
    return list(SUITES)


def list_tasks(suite: str) -> list[str]:
    """Task names of ``suite`` in its order (the index is the task id)."""
    return get_suite(suite).tasks()


def resolve_task(suite: str, task: int | str) -> str:
    """A task name from a name or an index; SimError listing the suite's tasks otherwise."""
    names = list_tasks(suite)
    if isinstance(task, int) or (isinstance(task, str) and task.strip().isdigit()):
        i = int(task)
        if 0 <= i < len(names):
            return names[i]
    elif task in names:
        return task
    listing = ", ".join(f"{i}:{n}" for i, n in enumerate(names))
    raise SimError(f"unknown task '{task}' in suite {suite}; tasks: {listing}")


def resolve_tasks(suite: str, spec: str | list[str] | None) -> list[str]:
    """``"all"`` / None, ``"0,3"``, ``"drawer-close-v3,reach-v3"`` or a list -> task names (in that order)."""
    if spec is None or spec == "all" or spec == ["all"]:
        return list_tasks(suite)
    items = spec if isinstance(spec, list) else [s for s in spec.split(",") if s.strip()]
    if not items:
        raise SimError(f"no tasks given for suite {suite}; use 'all', indices (0,3) or names")
    out: list[str] = []
    for item in items:
        name = resolve_task(suite, item.strip() if isinstance(item, str) else item)
        if name not in out:
            out.append(name)
    return out


def make_env(suite: str, task: int | str, *, image_size: int = 128, cameras: bool = True,
             depth_seg: bool = False, occlusion: float | None = None, seed: int = 0,
             meshes: str | None = None, collision_geoms: bool | None = None) -> SimEnv:
    """Build one task's env (once; reuse it across episodes with ``reset``).

    ``meshes``: ``"full"`` or ``"lod-N"`` (decimated visual meshes, ``mindvla.sims.lod``); ``collision_geoms``:
    LIBERO only (``mindvla.sims.libero.LiberoEnv``); None: the default. metaworld draws its collision geoms,
    as its own renderer does."""
    name = resolve_task(suite, task)
    if image_size < 8 or image_size > 2048:
        raise SimError(f"image size must be in [8, 2048], got {image_size}")
    spec = get_suite(suite)
    kw: dict[str, Any] = {}
    if spec.is_libero:
        kw = {k: v for k, v in (("meshes", meshes), ("collision_geoms", collision_geoms)) if v is not None}
    elif collision_geoms is False:
        raise SimError(f"{suite} draws its collision geoms; collision_geoms=False is LIBERO-only")
    else:
        kw = {"meshes": meshes} if meshes is not None else {}
    return spec.make_env(name, image_size=image_size, cameras=cameras, depth_seg=depth_seg,
                         occlusion=occlusion, seed=seed, **kw)


def make_expert(env: SimEnv, noise: float | None = None, seed: int = 0) -> Expert:
    """The suite's scripted expert for ``env``; ``noise``: action noise std (None: the suite's default),
    seeded by ``seed`` (``expert.reset(obs, seed=...)`` reseeds per episode)."""
    return get_suite(env.suite).make_expert(env, noise=noise, seed=seed)


def goal_objects(suite: str, task: str) -> list[str] | None:
    """The instance names a task's instruction is about, where the suite declares them without a BDDL
    (metaworld); None elsewhere (LIBERO files carry their BDDL goal). Read by audits only."""
    if suite.startswith("metaworld"):
        from mindvla.sims.metaworld import GOAL_OBJECTS

        return [GOAL_OBJECTS[task]] if task in GOAL_OBJECTS else None
    return None


def init_fingerprints(suite: str, task: int | str, init_states: list[int],
                      stream: int | None = None) -> np.ndarray:
    """[N, D] fingerprints (``SimEnv.fingerprint``) of the evaluation init states ``init_states``, or with
    ``stream`` of those fresh placements of that ``reset_fresh`` stream."""
    name = resolve_task(suite, task)
    if stream is not None:
        env = make_env(suite, name, cameras=False)
        try:
            out = []
            for i in init_states:
                env.reset_fresh(int(i), stream, 0)
                out.append(env.fingerprint())
            return np.stack(out)
        finally:
            env.close()
    if get_suite(suite).is_libero:
        from mindvla.sims.libero import init_fingerprints as libero_fingerprints

        return libero_fingerprints(suite, name, init_states)
    env = make_env(suite, name, cameras=False)
    try:
        out = []
        for i in init_states:
            env.reset(int(i), 0)
            out.append(env.fingerprint())
        return np.stack(out)
    finally:
        env.close()
