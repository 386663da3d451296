"""The supervision cache on disk: what ``mindvla supervise build`` writes and training reads.

Layout of ``supervision/<suite>/``::

    targets.json              teachers used, shapes, every target and every task (see SupervisionIndex)
    features.safetensors      tri/<target_id> [3, C, h, w] float32 (VAE latents of the three views)
                              geo/<target_id> [J, D] float32       (VGGT features g_{m,j})
    views/<target_id>.safetensors   rgb [3, S, S, 3] uint8, depth [3, S, S] float32, mask [3, S, S] uint8
    assignment/<task>.safetensors   per demo <demo>/m [T] int16 (active target index, -1 none)
                                            <demo>/scene_geo [T, J, D] float16  (scene-frame teacher features)
                                            <demo>/crop_geo  [T, J, D] float16  (target-crop teacher features)
                                            <demo>/dyn [T, h, w] uint8          (dynamic-region mask, 0/1)
                                            <demo>/geo_steps [F] int32 (optional: scene_geo / crop_geo were
                                              computed on these F key steps only and are stored [F, J, D];
                                              the reader expands them to [T, J, D], each step taking the
                                              latest key step at or before it)
    audit.md, audit.json, supervision.rrd

``<task>`` is the demo file's stem. Every file is written atomically.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load_file, save_file

from mindvla.errors import UserError
from mindvla.runs import atomic_path, atomic_write_json

FORMAT_VERSION = 1


class SupervisionError(UserError):
    """A supervision directory that cannot be used; names the file and what is wrong."""


def _save(path: Path, arrays: dict[str, np.ndarray]) -> None:

    with atomic_path(path) as tmp:
        save_file({k: np.ascontiguousarray(v) for k, v in arrays.items()}, str(tmp))


def _load(path: Path) -> dict[str, np.ndarray]:

    if not path.exists():
        raise SupervisionError(f"{path}: missing supervision file")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise SupervisionError(f"{path}: corrupt supervision file ({e})") from None


class SupervisionStore:
    """Read (and, with ``SupervisionWriter``, write) one suite's supervision directory."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        index = self.root / "targets.json"
        if not index.exists():
            raise SupervisionError(f"{index}: missing (not a supervision directory; run mindvla supervise build)")
        try:
            self.index: dict[str, Any] = json.loads(index.read_text())
        except json.JSONDecodeError as e:
            raise SupervisionError(f"{index}: not valid JSON ({e.msg})") from None
        for key in ("teachers", "targets", "tasks"):
            if key not in self.index:
                raise SupervisionError(f"{index}: no '{key}' entry")
        self._features: dict[str, np.ndarray] | None = None
        self._assign_cache: dict[str, dict[str, np.ndarray]] = {}

    # --- metadata
    @property
    def teachers(self) -> dict[str, str]:
        """Which teacher produced each feature kind, e.g. {"vae": "default:area-pool", "vggt": ...}."""
        return dict(self.index["teachers"])

    @property
    def latent_shape(self) -> tuple[int, ...]:
        return tuple(self.index.get("latent_shape", ()))

    @property
    def teacher_layers(self) -> tuple[int, ...]:
        return tuple(self.index.get("teacher_layers", ()))

    def tasks(self) -> list[str]:
        return sorted(self.index["tasks"])

    def has(self, task: str) -> bool:
        return task in self.index["tasks"]

    def task(self, task: str) -> dict[str, Any]:
        if task not in self.index["tasks"]:
            raise SupervisionError(f"{self.root}: no supervision for task {task!r}")
        return self.index["tasks"][task]

    def targets(self, task: str) -> list[str]:
        """Target ids of a task, in execution order."""
        return list(self.task(task)["targets"])

    def phase_ok(self, task: str, demo: str) -> bool:
        """Whether the demo passed the phase-consistency check (failing demos get no L_tri/L_geo)."""
        return bool(self.task(task).get("demos", {}).get(demo, {}).get("phase_ok", False))

    # --- per-target features
    def _feats(self) -> dict[str, np.ndarray]:
        if self._features is None:
            self._features = _load(self.root / "features.safetensors")
        return self._features

    def tri_latent(self, target_id: str) -> np.ndarray:
        return self._feat(f"tri/{target_id}")

    def geo_canonical(self, target_id: str) -> np.ndarray:
        return self._feat(f"geo/{target_id}")

    def _feat(self, key: str) -> np.ndarray:
        feats = self._feats()
        if key not in feats:
            raise SupervisionError(f"{self.root / 'features.safetensors'}: no '{key}'")
        return feats[key]

    def views(self, target_id: str) -> dict[str, np.ndarray]:
        return _load(self.root / "views" / f"{target_id}.safetensors")

    # --- per-demo arrays
    def _assign(self, task: str) -> dict[str, np.ndarray]:
        if task not in self._assign_cache:
            self._assign_cache[task] = _load(self.root / "assignment" / f"{task}.safetensors")
        return self._assign_cache[task]

    def _demo_array(self, task: str, demo: str, name: str) -> np.ndarray | None:
        return self._assign(task).get(f"{demo}/{name}")

    def assignment(self, task: str, demo: str) -> np.ndarray:
        """Active target index m_t per step ``[T]`` (int, -1 where no target is active)."""
        m = self._demo_array(task, demo, "m")
        if m is None:
            raise SupervisionError(f"{self.root}/assignment/{task}.safetensors: no '{demo}/m'")
        return m.astype(np.int64)

    def _geo(self, task: str, demo: str, name: str) -> np.ndarray | None:
        a = self._demo_array(task, demo, name)
        steps = self._demo_array(task, demo, "geo_steps")
        if a is None or steps is None:
            return a
        T = len(self.assignment(task, demo))
        idx = np.searchsorted(np.asarray(steps, np.int64), np.arange(T), side="right") - 1
        return a[np.clip(idx, 0, len(a) - 1)]

    def scene_geo(self, task: str, demo: str) -> np.ndarray | None:
        """Scene-frame teacher features ``[T, J, D]`` float16 (expanded from key steps when stored so)."""
        return self._geo(task, demo, "scene_geo")

    def crop_geo(self, task: str, demo: str) -> np.ndarray | None:
        """Target-crop teacher features ``[T, J, D]`` float16 (zeros where no target was visible)."""
        return self._geo(task, demo, "crop_geo")

    def geo_steps(self, task: str, demo: str) -> np.ndarray | None:
        """The key steps on which scene/crop features were computed (None: every step)."""
        return self._demo_array(task, demo, "geo_steps")

    def dyn_mask(self, task: str, demo: str) -> np.ndarray | None:
        return self._demo_array(task, demo, "dyn")


class SupervisionWriter:
    """Accumulates a suite's supervision and writes it; per-task files are written as they finish."""

    def __init__(self, root: str | Path, teachers: dict[str, str], latent_shape: tuple[int, ...],
                 teacher_layers: tuple[int, ...], extra: dict[str, Any] | None = None):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        old = self.root / "targets.json"
        prev = json.loads(old.read_text()) if old.exists() else {}
        self.index: dict[str, Any] = {
            "format_version": FORMAT_VERSION, "teachers": dict(teachers), "latent_shape": list(latent_shape),
            "teacher_layers": list(teacher_layers), "targets": prev.get("targets", {}),
            "tasks": prev.get("tasks", {}), **(extra or {}),
        }
        feats = self.root / "features.safetensors"
        self.features: dict[str, np.ndarray] = _load(feats) if feats.exists() else {}

    def add_target(self, target_id: str, info: dict[str, Any], tri: np.ndarray, geo: np.ndarray,
                   views: dict[str, np.ndarray] | None = None) -> None:
        self.index["targets"][target_id] = info
        self.features[f"tri/{target_id}"] = np.asarray(tri, np.float32)
        self.features[f"geo/{target_id}"] = np.asarray(geo, np.float32)
        if views is not None:
            _save(self.root / "views" / f"{target_id}.safetensors", views)

    def has_target(self, target_id: str) -> bool:
        return target_id in self.index["targets"] and f"tri/{target_id}" in self.features

    def add_task(self, task: str, info: dict[str, Any], per_demo: dict[str, dict[str, np.ndarray]]) -> None:
        """``info`` has language, phrases, targets, demos {demo: {phase_ok, length, ...}}."""
        arrays = {f"{demo}/{k}": v for demo, d in per_demo.items() for k, v in d.items()}
        _save(self.root / "assignment" / f"{task}.safetensors", arrays)
        self.index["tasks"][task] = info
        self.flush()

    def flush(self) -> None:
        if self.features:
            _save(self.root / "features.safetensors", self.features)
        atomic_write_json(self.root / "targets.json", self.index)
