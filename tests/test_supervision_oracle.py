"""The audit's oracle geometry: symmetric Chamfer distance between a reconstruction and the simulator's mesh."""

from __future__ import annotations

import trimesh

from mindvla.supervision.oracle import chamfer_mm, chamfer_parts_mm


def test_chamfer_is_near_zero_for_the_same_surface_and_grows_with_the_error() -> None:
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    assert chamfer_mm(box, box.copy()) < 1.0  # the sampling's own gap
    shifted = box.copy().apply_translation((0.01, 0, 0))
    near, far = chamfer_mm(box, shifted), chamfer_mm(box, box.copy().apply_translation((0.03, 0, 0)))
    assert 2.0 < near < 10.0 and far > 2 * near
    assert abs(chamfer_mm(box, shifted) - chamfer_mm(shifted, box)) < 0.5  # symmetric
    solid = trimesh.creation.icosphere(radius=0.05)
    assert chamfer_mm(solid, trimesh.creation.icosphere(radius=0.04)) > 8.0  # 10 mm smaller all round


def test_accuracy_and_completeness_split_a_partial_reconstruction() -> None:
    """A reconstruction of one face only lies on the surface (accurate) but covers little of it (incomplete)."""
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    face = trimesh.Trimesh(vertices=[[-0.05, -0.05, 0.05], [0.05, -0.05, 0.05], [0.05, 0.05, 0.05],
                                     [-0.05, 0.05, 0.05]], faces=[[0, 1, 2], [0, 2, 3]])
    acc, comp = chamfer_parts_mm(face, box)
    assert acc < 1.0 and comp > 20.0
    assert chamfer_mm(face, box) == (acc + comp) / 2


def test_oracle_m_follows_the_last_contact_of_each_target() -> None:
    import numpy as np

    from mindvla.supervision.oracle import oracle_m

    # the bowl (target 1) is moved aside first, then the drawer (0) is opened, then the bowl goes in
    touch = np.array([-1, 1, 1, -1, 0, 0, -1, -1, 1, 1, -1], np.int16)
    assert oracle_m(touch, 2).tolist() == [0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1]
    assert oracle_m(np.array([-1, 0, -1], np.int16), 2).tolist() == [0, 0, 0]  # target 1 never touched
    assert oracle_m(np.array([1, 1, 0, 0], np.int16), 2).tolist() == [0, 0, 0, 0]  # out of order: 1 never after 0
