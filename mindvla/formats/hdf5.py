"""LIBERO / robomimic layout HDF5 demos: one file per task, read and written.

Layout (official LIBERO files read unchanged)::

    data/                      attrs: problem_info (JSON with language_instruction), env_args,
                                      bddl_file_content (LIBERO), total, + mindvla_* extras
      demo_<i>/                attrs: num_samples
        actions      [T, A] float
        states       [T, N] float        flattened simulator state
        rewards      [T], dones [T]
        obs/agentview_rgb, eye_in_hand_rgb   [T, H, W, 3] uint8 (upright)
        obs/ee_states [T, 6], gripper_states [T, 2], joint_states [T, 7] (LIBERO; metaworld uses its own dims)
        obs/agentview_depth [T, H, W] float32, obs/agentview_seg [T, H, W] int32   (optional)
        object_poses/<name> [T, 7]        (optional, scripted demos)

A file is written to a temporary name and renamed when closed, so a half-written file never has
the final name.

Image orientation: mindvla's files store images upright and say so (``data.attrs["image_orientation"] =
"upright"``). Files without that attribute (the official LIBERO datasets, robomimic) store robosuite's
offscreen frames as rendered, bottom row first; ``DemoFile.frames`` and ``DemoFile.read`` flip those rows
so every reader sees images in the orientation of live observations.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from mindvla.errors import UserError

# Proprio keys concatenated, in this order, into the model's state vector.
STATE_KEYS = ("ee_states", "gripper_states")
IMAGE_KEYS = ("agentview_rgb", "eye_in_hand_rgb")


class DemoFileError(UserError, ValueError):
    """A demo file that cannot be used; the message names the file and what is wrong."""


@dataclass
class Demo:
    """One demonstration, fully in memory."""

    name: str
    actions: np.ndarray  # [T, A]
    obs: dict[str, np.ndarray]  # key -> [T, ...]
    states: np.ndarray | None = None
    rewards: np.ndarray | None = None
    dones: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)  # e.g. "object_poses/bowl_1"
    attrs: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    def state_vector(self, keys: tuple[str, ...] = STATE_KEYS) -> np.ndarray:
        return np.concatenate([np.asarray(self.obs[k], np.float32).reshape(len(self), -1) for k in keys], -1)


def _demo_sort_key(name: str) -> tuple[int, str]:
    m = re.search(r"(\d+)$", name)
    return (int(m.group(1)) if m else 1 << 30, name)


def _decode(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.ndarray) and v.dtype.kind in "SO" and v.size == 1:
        return _decode(v.item())
    return v


class DemoFile:
    """Read access to one task's HDF5 (``with DemoFile(path) as f: ...``)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            raise DemoFileError(f"{self.path}: no such demo file")
        try:
            self._h5 = h5py.File(self.path, "r")
        except OSError as e:
            raise DemoFileError(f"{self.path}: not a readable HDF5 file ({e})") from None
        if "data" not in self._h5:
            self._h5.close()
            raise DemoFileError(f"{self.path}: no 'data' group (not a LIBERO/robomimic demo file)")
        self.data = self._h5["data"]

    def __enter__(self) -> DemoFile:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self._h5.close()

    @property
    def attrs(self) -> dict[str, Any]:
        return {k: _decode(v) for k, v in self.data.attrs.items()}

    @property
    def problem_info(self) -> dict[str, Any]:
        raw = self.data.attrs.get("problem_info")
        if raw is None:
            return {}
        try:
            return json.loads(_decode(raw))
        except json.JSONDecodeError:
            raise DemoFileError(f"{self.path}: attribute data.problem_info is not JSON") from None

    @property
    def language(self) -> str:
        info = self.problem_info
        lang = info.get("language_instruction")
        if isinstance(lang, list):
            lang = " ".join(lang)
        if not lang:
            raise DemoFileError(f"{self.path}: data.problem_info has no language_instruction")
        return str(lang).strip().strip('"')

    @property
    def upright(self) -> bool:
        """Images stored upright (mindvla's files); False: robosuite's raw frames (official LIBERO files)."""
        if "image_orientation" in self.data.attrs:
            return _decode(self.data.attrs["image_orientation"]) == "upright"
        return "mindvla_seed" in self.data.attrs  # `mindvla demos` files written before the attribute existed

    def frames(self, name: str, key: str, idx: Any = None) -> np.ndarray:
        """``obs/<key>`` images ``[T, H, W(, C)]`` (or the ``idx`` selection), upright whatever the file stores."""
        ds = self.require(name, f"obs/{key}")
        arr = np.asarray(ds if idx is None else ds[idx])
        return arr if self.upright or arr.ndim < 3 else np.ascontiguousarray(arr[:, ::-1])

    @property
    def env_args(self) -> dict[str, Any]:
        raw = self.data.attrs.get("env_args")
        if raw is None:
            return {}
        try:
            return json.loads(_decode(raw))
        except json.JSONDecodeError:
            return {}

    @property
    def bddl(self) -> str | None:
        raw = self.data.attrs.get("bddl_file_content")
        return None if raw is None else _decode(raw)

    def demo_names(self) -> list[str]:
        return sorted((k for k in self.data.keys() if k.startswith("demo")), key=_demo_sort_key)

    def length(self, name: str) -> int:
        return int(self.data[name]["actions"].shape[0])

    def require(self, name: str, key: str) -> h5py.Dataset:
        """``data/<name>/<key>`` or a DemoFileError naming file and key."""
        g = self.data[name]
        if key not in g:
            raise DemoFileError(f"{self.path}: data/{name} has no '{key}'")
        return g[key]

    def demo_attrs(self, name: str) -> dict[str, Any]:
        """``data/<name>`` attributes, decoded."""
        return {k: _decode(v) for k, v in self.data[name].attrs.items()}

    def keys(self, name: str, group: str = "obs") -> list[str]:
        g = self.data[name]
        return list(g[group].keys()) if group in g else []

    def read(self, name: str, obs_keys: tuple[str, ...] | None = None, extras: bool = True) -> Demo:
        g = self.data[name]
        actions = np.asarray(self.require(name, "actions"))
        obs_group = g["obs"] if "obs" in g else {}
        keys = obs_keys if obs_keys is not None else tuple(obs_group.keys())
        obs = {}
        for k in keys:
            if k not in obs_group:
                raise DemoFileError(f"{self.path}: data/{name}/obs has no '{k}'")
            obs[k] = self.frames(name, k) if obs_group[k].ndim >= 3 else np.asarray(obs_group[k])
        extra: dict[str, np.ndarray] = {}
        if extras:
            for grp in ("object_poses",):
                if grp in g:
                    for k in g[grp].keys():
                        extra[f"{grp}/{k}"] = np.asarray(g[grp][k])
        return Demo(
            name=name, actions=actions, obs=obs,
            states=np.asarray(g["states"]) if "states" in g else None,
            rewards=np.asarray(g["rewards"]) if "rewards" in g else None,
            dones=np.asarray(g["dones"]) if "dones" in g else None,
            extra=extra, attrs={k: _decode(v) for k, v in g.attrs.items()},
        )

    def __iter__(self) -> Iterator[Demo]:
        for name in self.demo_names():
            yield self.read(name)


class DemoWriter:
    """Write one task's HDF5 in the LIBERO layout; renamed to ``path`` on ``close()``.

    ``with DemoWriter(path, language="close the drawer", env_args={...}) as w: w.add(demo)``
    """

    def __init__(self, path: str | Path, language: str, env_args: dict[str, Any] | None = None,
                 bddl: str | None = None, problem_name: str = "", attrs: dict[str, Any] | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        self._open_new(language, env_args, bddl, problem_name, attrs)

    @classmethod
    def extend(cls, path: str | Path) -> DemoWriter:
        """A writer that appends ``demo_<n>...`` to a copy of the finished file ``path`` (renamed over it on close)."""
        self = cls.__new__(cls)
        self.path = Path(path)
        self.tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        shutil.copyfile(self.path, self.tmp)
        self._h5 = h5py.File(self.tmp, "a")
        self.data = self._h5["data"]
        names = [k for k in self.data if k.startswith("demo_")]
        self.count = len(names)
        self.total = int(self.data.attrs.get("total", sum(int(self.data[k].attrs["num_samples"]) for k in names)))
        self._closed = False
        return self

    def _open_new(self, language: str, env_args: dict[str, Any] | None, bddl: str | None, problem_name: str,
                  attrs: dict[str, Any] | None) -> None:
        self._h5 = h5py.File(self.tmp, "w")
        data = self._h5.create_group("data")
        data.attrs["problem_info"] = json.dumps(
            {"problem_name": problem_name, "domain_name": "robosuite", "language_instruction": language})
        data.attrs["env_args"] = json.dumps(env_args or {})
        data.attrs["image_orientation"] = "upright"  # see the module docstring
        if bddl is not None:
            data.attrs["bddl_file_content"] = bddl
        for k, v in (attrs or {}).items():
            data.attrs[k] = v if isinstance(v, str | int | float | np.generic) else json.dumps(v)
        self.data = data
        self.count = 0
        self.total = 0
        self._closed = False

    def __enter__(self) -> DemoWriter:
        return self

    def __exit__(self, exc_type: Any, *rest: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def add(self, demo: Demo) -> str:
        name = f"demo_{self.count}"
        g = self.data.create_group(name)
        T = len(demo)
        g.attrs["num_samples"] = T
        for k, v in demo.attrs.items():
            if k != "num_samples":  # a copied demo's own count (numpy scalars are kept as they are)
                g.attrs[k] = v if isinstance(v, str | int | float | np.ndarray | np.generic) else json.dumps(v)
        g.create_dataset("actions", data=np.asarray(demo.actions, np.float64))
        g.create_dataset("states", data=np.asarray(demo.states if demo.states is not None else np.zeros((T, 0))))
        rewards = demo.rewards if demo.rewards is not None else np.zeros(T)
        dones = demo.dones if demo.dones is not None else np.eye(1, T, T - 1, dtype=np.uint8)[0]
        g.create_dataset("rewards", data=np.asarray(rewards))
        g.create_dataset("dones", data=np.asarray(dones))
        obs = g.create_group("obs")
        for k, v in demo.obs.items():
            v = np.asarray(v)
            if v.shape[0] != T:
                raise DemoFileError(f"{self.path}: obs/{k} has {v.shape[0]} steps, actions have {T}")
            kw = {"compression": "gzip", "compression_opts": 4} if v.ndim >= 3 else {}
            obs.create_dataset(k, data=v, **kw)
        for k, v in demo.extra.items():
            g.create_dataset(k, data=np.asarray(v))
        self.count += 1
        self.total += T
        return name

    def close(self) -> Path:
        if not self._closed:
            self.data.attrs["total"] = self.total
            self._h5.close()
            os.replace(self.tmp, self.path)
            self._closed = True
        return self.path

    def abort(self) -> None:
        if not self._closed:
            self._h5.close()
            self.tmp.unlink(missing_ok=True)
            self._closed = True


def list_demo_files(demo_dir: str | Path) -> list[Path]:
    """The task files of a demo dir (``*.hdf5``, sorted); a missing or empty dir is an error."""
    demo_dir = Path(demo_dir)
    if not demo_dir.is_dir():
        raise DemoFileError(f"{demo_dir}: no such demo directory")
    files = sorted(p for p in demo_dir.rglob("*.hdf5") if not p.name.startswith("."))
    if not files:
        raise DemoFileError(f"{demo_dir}: no .hdf5 demo files")
    return files
