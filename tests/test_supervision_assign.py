"""Temporal assignment on gripper cycles of a two-target demo; phase check; pushes; dynamic masks."""

from __future__ import annotations

import numpy as np

from mindvla.supervision.assign import assign, grasp_stages, interpolate_positions, runs
from mindvla.supervision.dynamic import dynamic_masks


def _two_target_demo(T: int = 100) -> tuple[np.ndarray, dict[int, np.ndarray], np.ndarray]:
    """Grasp A (steps 10-30, carried), release, grasp B (50-75, carried); a 1-step gripper flicker at 20."""
    closed = np.zeros(T, bool)
    closed[10:31] = True
    closed[20] = False
    closed[50:76] = True
    a = np.zeros((T, 3))
    b = np.zeros((T, 3)) + (0.5, 0, 0)
    a[10:31] = np.linspace((0, 0, 0), (0, 0.3, 0), 21)
    a[31:] = a[30]
    b[50:76] = np.linspace((0.5, 0, 0), (0.5, 0.3, 0), 26)
    b[76:] = b[75]
    ee = np.zeros((T, 3))
    ee[:10] = np.linspace((0.2, 0.2, 0.2), a[10], 10)
    ee[10:31] = a[10:31]
    ee[31:50] = np.linspace(a[30], b[50], 19)
    ee[50:76] = b[50:76]
    ee[76:] = b[75] + (0, 0, 0.2)
    return closed, {7: a, 9: b}, ee


def test_runs_bridge_gaps() -> None:
    m = np.array([0, 1, 1, 0, 1, 1, 1, 0, 0, 0, 1, 0], bool)
    assert runs(m, 1, 1) == [(1, 6), (10, 10)]
    assert runs(m, 2, 0) == [(1, 2), (4, 6)]


def test_two_target_assignment_switches_after_first_manipulation() -> None:
    closed, pos, ee = _two_target_demo()
    assert [(s.start, s.end) for s in grasp_stages(closed)] == [(10, 30), (50, 75)]
    a = assign(100, [7, 9], closed, pos, ee)
    assert a.phase_ok, a.reasons
    assert (a.m[:31] == 0).all() and (a.m[31:] == 1).all()
    assert [s.mover for s in a.stages] == [7, 9] and [s.target for s in a.stages] == [0, 1]
    assert a.m.dtype == np.int16


def test_phase_check_fails_when_the_wrong_object_moves() -> None:
    closed, pos, ee = _two_target_demo()
    a = assign(100, [9, 7], closed, pos, ee)  # the parser's order disagrees with what moved
    assert not a.phase_ok and any("no stage for target" in r for r in a.reasons)
    one = closed.copy()
    one[50:] = False
    pos[9][:] = pos[9][0]
    a = assign(100, [7, 9], one, pos, ee)  # only one manipulation for two targets
    assert not a.phase_ok and any("no stage for target" in r for r in a.reasons)


def test_a_later_target_moved_out_of_the_way_first_is_preparation() -> None:
    """Move B aside (10-30), handle A (50-75), then B again (80-95): [A, B] in order, the first stage A's."""
    closed, pos, ee = _two_target_demo()
    a_pos, b_pos = pos[7].copy(), pos[9].copy()
    pos = {7: b_pos, 9: a_pos}  # the first stage now carries instance 9 (target 1), the second 7 (target 0)
    pos[9][80:96] = np.linspace(pos[9][79], pos[9][79] + (0, 0, 0.2), 16)
    pos[9][96:] = pos[9][95]
    closed2 = closed.copy()
    closed2[80:96] = True
    a = assign(100, [7, 9], closed2, pos, ee)
    assert a.phase_ok, a.reasons
    assert [s.target for s in a.stages] == [0, 0, 1] and (a.m[:76] == 0).all() and (a.m[76:] == 1).all()
    # without the last handling of B the order is wrong: target 1 never comes after target 0
    a = assign(100, [7, 9], closed, pos, ee)
    assert not a.phase_ok


def test_push_stage_without_grasp() -> None:
    T = 60
    closed = np.zeros(T, bool)
    drawer = np.zeros((T, 3))
    drawer[20:40] = np.linspace((0, 0, 0), (0, -0.15, 0), 20)
    drawer[40:] = drawer[39]
    ee = drawer + (0, 0.05, 0)
    ee[:20] = np.linspace((0.3, 0.3, 0.3), ee[20], 20)
    a = assign(T, [3], closed, {3: drawer}, ee)
    assert a.phase_ok and [s.kind for s in a.stages] == ["push"] and a.stages[0].mover == 3
    assert (a.m == 0).all()


def test_push_stages_read_point_tracks_where_known() -> None:
    """Key-frame positions that miss a push (the drawer static between key frames) and tracks that see it;
    jitter in the tracks that goes back and forth is no push."""
    T = 60
    closed = np.zeros(T, bool)
    still = np.zeros((T, 3))
    ee = np.zeros((T, 3)) + (0, 0.05, 0)
    steps = np.full((T, 3), np.nan)
    steps[20:40] = (0, -0.0075, 0)  # 15 cm over 20 steps
    a = assign(T, [3], closed, {3: still}, ee, tracks={3: steps})
    assert a.phase_ok and [(s.kind, s.start, s.end) for s in a.stages] == [("push", 20, 39)]
    assert assign(T, [3], closed, {3: still}, ee).stages == []  # without tracks: nothing moved
    jitter = np.full((T, 3), np.nan)
    jitter[20:40] = (0, 0.006, 0)
    jitter[21:40:2] = (0, -0.006, 0)
    assert assign(T, [3], closed, {3: still}, ee, tracks={3: jitter}).stages == []


def test_same_entity_twice_and_interpolation() -> None:
    T = 90
    closed = np.zeros(T, bool)
    closed[10:25] = closed[35:50] = closed[60:75] = True
    cab, bowl = np.zeros((T, 3)), np.zeros((T, 3)) + 1.0
    cab[10:25] = np.linspace((0, 0, 0), (0, 0.1, 0), 15)
    cab[25:60] = cab[24]
    cab[60:75] = np.linspace(cab[24], (0, 0, 0), 15)
    bowl[35:50] = np.linspace((1, 1, 1), (0, 0.05, 0.05), 15)
    bowl[50:] = bowl[49]
    a = assign(T, [5, 6, 5], closed, {5: cab, 6: bowl}, None)
    assert a.phase_ok, a.reasons
    assert list(a.m[[0, 24, 25, 49, 50, 89]]) == [0, 0, 1, 1, 2, 2]
    frames = np.array([0, 10, 20])
    out = interpolate_positions(frames, np.array([[0.0], [1.0], [9.0]]), np.array([True, False, True]), 25)
    assert np.isclose(out[10, 0], 4.5) and out[24, 0] == 9.0


def test_dynamic_masks_follow_a_moving_square() -> None:
    rng = np.random.default_rng(0)
    T, H = 8, 48
    bg = rng.integers(0, 60, (H, H, 3)).astype(np.uint8)
    frames = np.repeat(bg[None], T, 0)
    for t in range(T):
        frames[t, 10:20, 5 + 3 * t:15 + 3 * t] = 230
    dyn = dynamic_masks(frames, out_size=24, track=True)
    assert dyn.shape == (T, 24, 24) and dyn.dtype == np.uint8
    assert dyn[2, 5:10].any()  # the square's rows (10-20 px → 5-10 at half size)
    assert not dyn[2, 15:].any()  # static background stays 0


def test_settling_after_release_extends_the_grasp() -> None:
    closed, pos, ee = _two_target_demo()
    a_pos = pos[7]
    a_pos[33:37] += np.linspace((0, 0, 0), (0, 0, -0.05), 4)  # drops into the basket after release
    a_pos[37:] = a_pos[36]
    ee[31:40] = a_pos[31:40] + (0, 0, 0.02)
    a = assign(100, [7, 9], closed, pos, ee)
    assert a.phase_ok, a.reasons
    assert len(a.stages) == 2 and a.stages[0].end == 36 and a.m[36] == 0 and a.m[37] == 1


def test_a_stage_that_moves_the_next_target_too_is_the_next_targets() -> None:
    """A mug carried into the microwave (10-30), then the door closed (50-75): the mug's track, hidden behind
    the door, is a few door pixels that swing 25 cm with it, farther than the door's own position moves (20 cm):
    the second stage is still the microwave's. A regrasp of the mug that bumps the microwave stays the mug's."""
    closed, pos, ee = _two_target_demo()
    pos[7][50:76] = pos[7][30] + np.linspace((0, 0, 0), (0.25, 0, 0), 26)
    pos[7][76:] = pos[7][75]
    pos[9][50:76] = pos[9][50] + np.linspace((0, 0, 0), (0.2, 0, 0), 26)
    pos[9][76:] = pos[9][75]
    a = assign(100, [7, 9], closed, pos, ee)
    assert a.phase_ok, a.reasons
    assert [s.target for s in a.stages] == [0, 1] and (a.m[31:] == 1).all()
    pos[9][50:76] = pos[9][50] + np.linspace((0, 0, 0), (0.04, 0, 0), 26)  # bumped 4 cm: not what was moved
    pos[9][76:] = pos[9][75]
    a = assign(100, [7, 9], closed, pos, ee)
    assert [s.target for s in a.stages] == [0, 0] and not a.phase_ok
