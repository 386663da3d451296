"""The audit's oracle geometry: symmetric Chamfer distance between a reconstruction and the simulator's mesh."""

from __future__ import annotations

import numpy as np
import trimesh

from mindvla.supervision.oracle import chamfer_mm, chamfer_parts_mm, resolve_objects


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


class _SegFile:
    """What ``target_iou`` reads of a demo file: instance names and ``agentview_seg`` frames."""

    def __init__(self, seg: np.ndarray, names: list[str]):
        self.env_args = {"instance_names": names}
        self.data = {"demo_0": {"obs": {"agentview_seg": seg}}}

    def frames(self, demo: str, key: str, idx: np.ndarray) -> np.ndarray:
        return self.data[demo]["obs"][key][idx]


def test_targets_naming_two_identical_objects_are_audited_against_the_one_each_chose() -> None:
    seg = np.zeros((4, 16, 16), np.int32)
    seg[:, 2:6, 2:6] = 1  # moka_pot_1
    seg[:, 10:14, 10:14] = 2  # moka_pot_2
    f = _SegFile(seg, ["background", "moka_pot_1", "moka_pot_2"])
    frames = np.arange(4)
    pots = ["moka_pot_1", "moka_pot_2"]
    first, second = seg == 2, seg == 1  # the first target chose pot 2, the second pot 1
    assert resolve_objects(f, "demo_0", frames, [first, second], [pots, pots]) == [["moka_pot_2"], ["moka_pot_1"]]
    # both chose pot 1: the later target gets the pot still free; a one-object target is kept as it is
    assert resolve_objects(f, "demo_0", frames, [second, second], [pots, pots]) == [["moka_pot_1"], ["moka_pot_2"]]
    assert resolve_objects(f, "demo_0", frames, [None, first], [["stove"], pots]) == [["stove"], ["moka_pot_2"]]
