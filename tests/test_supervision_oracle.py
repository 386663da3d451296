"""The audit's oracle geometry: symmetric Chamfer distance between a reconstruction and the simulator's mesh."""

from __future__ import annotations

import trimesh

from mindvla.supervision.oracle import chamfer_mm


def test_chamfer_is_near_zero_for_the_same_surface_and_grows_with_the_error() -> None:
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    assert chamfer_mm(box, box.copy()) < 1.0  # the sampling's own gap
    shifted = box.copy().apply_translation((0.01, 0, 0))
    near, far = chamfer_mm(box, shifted), chamfer_mm(box, box.copy().apply_translation((0.03, 0, 0)))
    assert 2.0 < near < 10.0 and far > 2 * near
    assert abs(chamfer_mm(box, shifted) - chamfer_mm(shifted, box)) < 0.5  # symmetric
    solid = trimesh.creation.icosphere(radius=0.05)
    assert chamfer_mm(solid, trimesh.creation.icosphere(radius=0.04)) > 8.0  # 10 mm smaller all round
