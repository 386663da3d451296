"""The supervision cache: write, read back, key-step feature expansion, one-line errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mindvla.supervision.store import SupervisionError, SupervisionStore, SupervisionWriter


def _write(root: Path, geo_steps: bool) -> None:
    w = SupervisionWriter(root, {"vae": "test", "vggt": "test"}, (3, 4, 2, 2), (4, 11))
    w.add_target("bowl-0123", {"instance": "bowl_1"}, np.ones((3, 4, 2, 2)), np.full((2, 8), 0.5),
                 views={"rgb": np.zeros((3, 8, 8, 3), np.uint8), "depth": np.zeros((3, 8, 8), np.float32),
                        "mask": np.ones((3, 8, 8), np.uint8)})
    T = 10
    scene = np.arange(3 if geo_steps else T, dtype=np.float16)[:, None, None] * np.ones((1, 2, 8), np.float16)
    d = {"m": np.array([0] * 5 + [-1] * 5, np.int16), "scene_geo": scene, "crop_geo": scene,
         "dyn": np.zeros((T, 4, 4), np.uint8)}
    if geo_steps:
        d["geo_steps"] = np.array([0, 4, 8], np.int32)
    w.add_task("task_a", {"language": "pick up the bowl", "phrases": ["bowl"], "targets": ["bowl-0123"],
                          "demos": {"demo_0": {"phase_ok": True}, "demo_1": {"phase_ok": False}}}, {"demo_0": d})


def test_roundtrip_and_key_step_expansion(tmp_path: Path) -> None:
    _write(tmp_path, geo_steps=True)
    s = SupervisionStore(tmp_path)
    assert s.tasks() == ["task_a"] and s.targets("task_a") == ["bowl-0123"]
    assert s.latent_shape == (3, 4, 2, 2) and s.teacher_layers == (4, 11)
    assert s.phase_ok("task_a", "demo_0") and not s.phase_ok("task_a", "demo_1")
    assert s.assignment("task_a", "demo_0").tolist() == [0] * 5 + [-1] * 5
    g = s.scene_geo("task_a", "demo_0")
    assert g.shape == (10, 2, 8) and g.dtype == np.float16
    assert g[:, 0, 0].tolist() == [0, 0, 0, 0, 1, 1, 1, 1, 2, 2]  # latest key step at or before t
    assert s.geo_steps("task_a", "demo_0").tolist() == [0, 4, 8]
    assert s.tri_latent("bowl-0123").shape == (3, 4, 2, 2) and s.views("bowl-0123")["mask"].all()


def test_full_rate_features_are_returned_as_stored(tmp_path: Path) -> None:
    _write(tmp_path, geo_steps=False)
    s = SupervisionStore(tmp_path)
    assert s.scene_geo("task_a", "demo_0")[:, 0, 0].tolist() == list(range(10))
    assert s.geo_steps("task_a", "demo_0") is None


def test_writer_keeps_previous_tasks(tmp_path: Path) -> None:
    _write(tmp_path, geo_steps=True)
    w = SupervisionWriter(tmp_path, {"vae": "test", "vggt": "test"}, (3, 4, 2, 2), (4, 11))
    assert w.has_target("bowl-0123")
    w.add_task("task_b", {"targets": []}, {"demo_0": {"m": np.zeros(3, np.int16)}})
    assert SupervisionStore(tmp_path).tasks() == ["task_a", "task_b"]


def test_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(SupervisionError, match="targets.json: missing"):
        SupervisionStore(tmp_path)
    _write(tmp_path, geo_steps=True)
    s = SupervisionStore(tmp_path)
    with pytest.raises(SupervisionError, match="no supervision for task 'nope'"):
        s.targets("nope")
    with pytest.raises(SupervisionError, match="no 'tri/other'"):
        s.tri_latent("other")
    (tmp_path / "assignment" / "task_a.safetensors").write_bytes(b"garbage")
    with pytest.raises(SupervisionError, match="task_a.safetensors: corrupt"):
        SupervisionStore(tmp_path).assignment("task_a", "demo_0")
    (tmp_path / "targets.json").write_text("{")
    with pytest.raises(SupervisionError, match="not valid JSON"):
        SupervisionStore(tmp_path)
