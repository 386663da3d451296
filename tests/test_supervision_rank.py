"""Ranking: lexical semantics, and the manipulated instance wins among identical distractors by motion."""

from __future__ import annotations

import numpy as np

from mindvla.supervision.candidates import Candidate, DemoView, candidate_motion, recorded_candidates
from mindvla.supervision.rank import WEIGHTS, Looks, lexical_similarity, motion_scores, rank, word_scores


def test_weights_fixed_and_sum_to_one() -> None:
    assert abs(sum(WEIGHTS.values()) - 1.0) < 1e-9


def test_lexical_prefers_the_named_instance() -> None:
    names = ["akita_black_bowl_1", "white_bowl_1", "plate_1", "porcelain_mug_1", "white_yellow_mug_1",
             "cream_cheese_1", "cookies_1", "wine_bottle_1", "wine_rack_1", "wooden_cabinet_1", "flat_stove_1"]
    best = {p: names[int(np.argmax([lexical_similarity(p, n) for n in names]))] for p in
            ["black bowl", "white mug", "yellow and white mug", "cream cheese box", "cookie box",
             "wine bottle", "top drawer", "stove", "plate"]}
    assert best == {"black bowl": "akita_black_bowl_1", "white mug": "porcelain_mug_1",
                    "yellow and white mug": "white_yellow_mug_1", "cream cheese box": "cream_cheese_1",
                    "cookie box": "cookies_1", "wine bottle": "wine_bottle_1", "top drawer": "wooden_cabinet_1",
                    "stove": "flat_stove_1", "plate": "plate_1"}
    assert lexical_similarity("puck", "obj") > 0.5 and lexical_similarity("ketchup", "plate_1") == 0.0


def _two_bowls_demo(moved: int, T: int = 40) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions [3, T, 3] of bowl_1, bowl_2, plate; the gripper closes on bowl `moved` and carries it."""
    pos = np.zeros((3, T, 3))
    pos[0, :] = (0.0, 0.0, 0.0)
    pos[1, :] = (0.3, 0.0, 0.0)
    pos[2, :] = (0.0, 0.4, 0.0)
    ee = np.zeros((T, 3))
    ee[:10] = np.linspace((0.2, 0.2, 0.3), pos[moved, 0] + (0, 0, 0.05), 10)
    carry = np.linspace(pos[moved, 0], pos[2, 0] + (0, 0, 0.05), 20)
    pos[moved, 10:30] = carry
    pos[moved, 30:] = carry[-1]
    ee[10:30] = carry + (0, 0, 0.05)
    ee[30:] = carry[-1] + (0, 0, 0.15)
    closed = np.zeros(T, bool)
    closed[10:30] = True
    # the gripper also passes over the other bowl (near it) with the gripper open, without moving it
    return pos, ee, closed


def test_moved_instance_wins_among_identical_distractors() -> None:
    for moved in (0, 1):
        pos, ee, closed = _two_bowls_demo(moved)
        mot = motion_scores(pos, np.ones(pos.shape[:2], bool), ee, closed)
        assert mot[moved] == 1.0 and mot[1 - moved] == 0.0 and mot[2] == 0.0
        names = ["akita_black_bowl_1", "akita_black_bowl_2", "plate_1"]
        r = rank(["black bowl"], [0], names, [11, 12, 13], np.ones(3), mot)[0]
        assert r.chosen == [11, 12][moved]
        assert "motion" in r.why
        assert r.scores[0]["semantic"] == r.scores[1]["semantic"]


def test_motion_needs_the_gripper_near() -> None:
    pos, ee, closed = _two_bowls_demo(0)
    pos[1, 20:] += (0.0, 0.2, 0.0)  # the distractor jumps while the gripper is far away (e.g. a knock)
    mot = motion_scores(pos, np.ones(pos.shape[:2], bool), ee, closed)
    assert mot[0] == 1.0 and mot[1] == 0.0


def test_repeated_phrase_takes_distinct_instances() -> None:
    names = ["moka_pot_1", "moka_pot_2", "flat_stove_1"]
    mot = np.array([1.0, 0.8, 0.0])
    rs = rank(["moka pot", "moka pot"], [0, 1], names, [1, 2, 3], np.ones(3), mot)
    assert [r.chosen for r in rs] == [1, 2]
    rs = rank(["bowl", "bowl"], [0, 0], ["bowl_1", "bowl_2"], [1, 2], np.ones(2), np.array([0.2, 1.0]))
    assert rs[0].chosen == rs[1].chosen == 2


def test_targets_the_phrases_cannot_tell_apart_follow_the_order_of_interaction() -> None:
    names = ["object#0", "object#1", "object#2"]  # class-agnostic candidates: no name, no CLIP
    mot = np.array([1.0, 0.0, 0.6])
    rs = rank(["top drawer", "bowl"], [0, 1], names, [0, 1, 2], np.ones(3), mot)
    assert [r.chosen for r in rs] == [0, 2]  # distinct entities never share an instance
    times = np.array([20.0, np.nan, 6.0])  # object#2 was handled first
    rs = rank(["top drawer", "bowl"], [0, 1], names, [0, 1, 2], np.ones(3), mot, times=times)
    assert [r.chosen for r in rs] == [2, 0] and "order of interaction" in rs[0].why
    # where the phrases do tell the candidates apart, the phrases decide
    rs = rank(["drawer", "bowl"], [0, 1], ["wooden_cabinet_1", "bowl_1", "plate_1"], [0, 1, 2], np.ones(3),
              np.array([1.0, 0.6, 0.0]), times=np.array([20.0, 6.0, np.nan]))
    assert [r.chosen for r in rs] == [0, 1]


def test_alike_targets_take_the_last_objects_the_gripper_held() -> None:
    """The demo moves the bowl (fragment 3) out of the drawer's way, opens the drawer (0), then puts the bowl
    (fragment 2, its track broke) inside: the instruction's two targets are the last two objects held."""
    names = [f"object#{i}" for i in range(4)]
    mot = np.array([0.4, 0.0, 0.6, 0.9])
    times = np.array([18.0, np.nan, 28.0, 6.0])
    rs = rank(["top drawer", "bowl"], [0, 1], names, [0, 1, 2, 3], np.ones(4), mot, times=times,
              handled=[3, 0, 2])
    assert [r.chosen for r in rs] == [0, 2] and "last 2 objects the gripper held" in rs[0].why
    rs = rank(["top drawer", "bowl"], [0, 1], names, [0, 1, 2, 3], np.ones(4), mot, times=times, handled=[3, 0, 3])
    assert [r.chosen for r in rs] == [0, 3]  # one bowl track throughout
    # fewer distinct objects held than targets: the best candidates, in the order of interaction
    rs = rank(["top drawer", "bowl"], [0, 1], names, [0, 1, 2, 3], np.ones(4), mot, times=times, handled=[3])
    assert [r.chosen for r in rs] == [3, 2]
    # a single target is left to its scores
    r = rank(["bowl"], [0], names, [0, 1, 2, 3], np.ones(4), mot, times=times, handled=[3, 0, 2])[0]
    assert r.chosen == 3


def _three_looks() -> Looks:
    """A black bowl on the robot's left, a white one on its right (higher, bigger), a red block in front."""
    rgb = np.array([[0.08, 0.08, 0.1], [0.9, 0.9, 0.88], [0.8, 0.1, 0.1]])
    area = np.array([0.010, 0.016, 0.004])
    pos = np.array([[0.0, 0.2, 0.90], [0.0, -0.2, 1.05], [0.2, 0.0, 0.90]])
    return Looks(rgb, area, pos)


def test_word_scores_read_colour_size_and_position() -> None:
    lk = _three_looks()
    for phrase, best in (("black bowl", 0), ("white bowl", 1), ("red block", 2), ("left bowl", 0),
                         ("right bowl", 1), ("top drawer", 1), ("front block", 2), ("big bowl", 1),
                         ("small thing", 2)):
        fit, used = word_scores(phrase, lk, [0, 1, 2])
        assert int(np.argmax(fit)) == best, phrase
        assert used and used[0] in phrase
    assert word_scores("bowl", lk, [0, 1, 2]) == (None, [])
    no_depth = Looks(lk.rgb, np.full(3, np.nan), np.full((3, 3), np.nan))
    assert word_scores("left bowl", no_depth, [0, 1, 2]) == (None, [])  # no position to check: no word used


def test_looks_reads_colour_area_and_first_position_of_each_candidate() -> None:
    from mindvla.supervision.candidates import looks

    F, H, W = 3, 32, 32
    K = np.array([[32.0, 0, 16], [0, 32.0, 16], [0, 0, 1]])
    rgb = np.zeros((F, H, W, 3), np.uint8)
    rgb[:, 4:12, 4:12] = (200, 20, 20)
    rgb[:, 20:24, 20:24] = (240, 240, 240)
    depth = np.full((F, H, W), 2.0, np.float32)
    view = DemoView(path=None, name="d", T=F, frames=np.arange(F), rgb=rgb, depth=depth, seg=None,  # type: ignore[arg-type]
                    ee=None, closed=np.zeros(F, bool), poses={}, K=K, T_world=np.eye(4), instance_names={})
    masks = np.zeros((2, F, H, W), bool)
    masks[0, :, 4:12, 4:12] = True
    masks[1, :, 20:24, 20:24] = True
    pos = np.array([[0.0, 0.0, 2.0], [0.1, 0.0, 2.0], [0.2, 0.0, 2.0]])
    cands = [Candidate(i, f"object#{i}", masks[i], 1.0, "rgbd", pos + i, np.ones(F, bool), world=True)
             for i in range(2)]
    lk = looks(view, cands)
    assert np.allclose(lk.rgb[0], np.array([200, 20, 20]) / 255) and np.allclose(lk.position[1], pos[0] + 1)
    assert np.allclose(lk.area, [64 * 4.0 / 32**2, 16 * 4.0 / 32**2])  # pixels x (z / f)²
    fit, used = word_scores("red bowl", lk, [0, 1])
    assert used == ["red"] and fit[0] > fit[1]


def test_the_phrases_words_break_a_tie_and_only_a_tie() -> None:
    names = ["object#0", "object#1", "object#2"]  # class-agnostic: semantic scores tie
    lk = _three_looks()
    mot = np.array([0.95, 1.0, 0.0])  # both bowls moved about as much (within TIE)
    r = rank(["black bowl"], [0], names, [0, 1, 2], np.ones(3), mot, looks=lk)[0]
    assert r.chosen == 0 and "'black'" in r.why
    assert rank(["white bowl"], [0], names, [0, 1, 2], np.ones(3), mot, looks=lk)[0].chosen == 1
    assert rank(["bowl"], [0], names, [0, 1, 2], np.ones(3), mot, looks=lk)[0].chosen == 1  # no words: scores
    mot = np.array([0.5, 1.0, 0.0])  # the white one clearly moved: interaction beats the words
    assert rank(["black bowl"], [0], names, [0, 1, 2], np.ones(3), mot, looks=lk)[0].chosen == 1
    # a candidate the hand never moved does not win by words, however close its score
    mot = np.array([0.0, 0.1, 0.0])
    assert rank(["black bowl"], [0], names, [0, 1, 2], np.ones(3), mot, looks=lk)[0].chosen == 1
    # a choice the order of handling made stays: "bottom drawer" is the second object held, not the lowest
    rs = rank(["black bowl", "bottom drawer"], [0, 1], names, [0, 1, 2], np.ones(3), np.array([0.4, 1.0, 0.45]),
              times=np.array([30.0, 10.0, 40.0]), handled=[1, 0])
    assert [r.chosen for r in rs] == [1, 0] and rs[1].by_interaction
    low = Looks(lk.rgb, lk.area, lk.position + np.array([[0, 0, 0], [0, 0, 0], [0, 0, -0.2]]))  # #2 lowest
    with_looks = rank(["black bowl", "bottom drawer"], [0, 1], names, [0, 1, 2], np.ones(3),
                      np.array([0.4, 1.0, 0.45]), times=np.array([30.0, 10.0, 40.0]), handled=[1, 0], looks=low)
    assert [r.chosen for r in with_looks] == [1, 0]
    # two targets that each took one bowl: the words do not trade them (that is the order of interaction's)
    rs = rank(["black bowl", "white bowl"], [0, 1], names, [0, 1, 2], np.ones(3), np.array([1.0, 1.0, 0.0]),
              looks=lk)
    assert sorted(r.chosen for r in rs) == [0, 1]


def test_handled_in_order_names_one_object_per_closed_spell() -> None:
    from mindvla.supervision.candidates import handled_in_order

    F = 12
    closed = np.zeros(F, bool)
    closed[1:4] = closed[6:8] = closed[9:12] = True
    near = {1: [1, 2, 3, 10], 2: [6, 7, 9], 3: [11]}  # instance -> key frames within CONTACT_M of the hand
    cands = []
    for i, ks in near.items():
        d = np.full(F, 1.0)
        d[ks] = 0.01
        cands.append(Candidate(i, f"object#{i}", np.zeros((F, 4, 4), bool), 1.0, "rgbd", ee_dist=d))
    view = DemoView(path=None, name="d", T=F, frames=np.arange(F), rgb=np.zeros((F, 4, 4, 3), np.uint8),  # type: ignore[arg-type]
                    depth=None, seg=None, ee=np.zeros((F, 3)), closed=closed, poses={}, K=None, T_world=None,
                    instance_names={})
    # spells [1, 4): 1; [6, 8): 2; [9, 12): 2 (frames 9) ties with 1 (10) and 3 (11): first best -> 1
    assert handled_in_order(view, cands) == [1, 2, 1]
    view.ee = None
    assert handled_in_order(view, cands) == []


def test_clip_semantic_overrides_lexical() -> None:
    sem = np.array([[0.1, 0.9]])
    r = rank(["thing"], [0], ["a_1", "b_1"], [1, 2], np.ones(2), np.zeros(2), semantic=sem)[0]
    assert r.chosen == 2


def test_recorded_candidates_and_motion_from_segmentation() -> None:
    """Two identical instances in a synthetic segmentation; one moves in the image while the gripper is closed."""
    F, H, W = 12, 32, 32
    seg = np.zeros((F, H, W), np.int32)
    for k in range(F):
        seg[k, 4:8, 4:8] = 2  # static bowl
        x = 20 - k  # moving bowl
        seg[k, 20:24, x:x + 4] = 3
        seg[k, 28:32, :] = 1  # table
    names = {0: "background", 1: "table", 2: "akita_black_bowl_1", 3: "akita_black_bowl_2"}
    view = DemoView(path=None, name="demo_0", T=F, frames=np.arange(F), rgb=np.zeros((F, H, W, 3), np.uint8),  # type: ignore[arg-type]
                    depth=None, seg=seg, ee=None, closed=np.ones(F, bool), poses={}, K=None, T_world=None,
                    instance_names=names)
    cands = recorded_candidates(view)
    assert [c.name for c in cands] == ["akita_black_bowl_1", "akita_black_bowl_2"]
    assert isinstance(cands[0], Candidate)
    mot = candidate_motion(view, cands)
    assert mot[1] == 1.0 and mot[0] == 0.0


class _SegmentationOracle:
    """Answers like SAM 3 (masks, score, prompt) from a known segmentation; frame k is marked in pixel (0, 0)."""

    def __init__(self, seg: np.ndarray, ids: list[int]):
        self.seg, self.ids, self.calls = seg, ids, []

    def segment(self, frame, prompts, threshold):
        k = int(frame[0, 0, 0])
        self.calls.append((k, tuple(prompts), threshold))
        return [(self.seg[k] == i, 0.6, prompts[0]) for i in self.ids if (self.seg[k] == i).any()]


def test_sam3_candidates_link_masks_and_motion_picks_the_moved_one() -> None:
    from mindvla.supervision.candidates import sam3_candidates

    F, H, W = 12, 32, 32
    seg = np.zeros((F, H, W), np.int32)
    rgb = np.zeros((F, H, W, 3), np.uint8)
    for k in range(F):
        seg[k, 4:8, 4:8] = 2
        seg[k, 20:24, 20 - k:24 - k] = 3
        rgb[k, 0, 0, 0] = k
    view = DemoView(path=None, name="demo_0", T=F, frames=np.arange(F), rgb=rgb, depth=None, seg=None,  # type: ignore[arg-type]
                    ee=None, closed=np.ones(F, bool), poses={}, K=None, T_world=None, instance_names={})
    oracle = _SegmentationOracle(seg, [2, 3])
    cands = sam3_candidates(view, oracle, "black bowl", n_key=F)
    assert len(cands) == 2 and all(c.source == "sam3" and abs(c.seg_score - 0.6) < 1e-6 for c in cands)
    assert oracle.calls[0][1] == ("black bowl",) and oracle.calls[0][2] <= 0.2
    moving = [c for c in cands if c.masks[5, 20:24, 15:19].all()]
    assert len(moving) == 1
    mot = candidate_motion(view, cands)
    r = rank(["black bowl"], [0], [c.name for c in cands], [c.instance for c in cands],
             np.array([c.seg_score for c in cands]), mot)[0]
    assert r.chosen == moving[0].instance


def test_part_poses_are_mapped_to_their_instance_through_the_segmentation() -> None:
    """A recorded pose of a moving part ("drawer_link") belongs to the instance its projection shows."""
    from mindvla.supervision.candidates import pose_owners

    F, H, W = 4, 32, 32
    K = np.array([[32.0, 0, 16], [0, 32.0, 16], [0, 0, 1]])
    Tw = np.eye(4)  # camera at the origin looking along +z
    seg = np.zeros((F, H, W), np.int32)
    seg[:, :, :16] = 5  # "cabinet" on the left half, "obj" on the right
    seg[:, :, 16:] = 6
    poses = {"drawer_link": np.tile([-0.2, 0.0, 1.0, 1, 0, 0, 0], (F, 1)),  # projects to u = 9.6: left
             "thing": np.tile([0.2, 0.0, 1.0, 1, 0, 0, 0], (F, 1))}
    view = DemoView(path=None, name="d", T=F, frames=np.arange(F), rgb=np.zeros((F, H, W, 3), np.uint8),  # type: ignore[arg-type]
                    depth=None, seg=seg, ee=None, closed=np.zeros(F, bool), poses=poses, K=K, T_world=Tw,
                    instance_names={5: "cabinet_1", 6: "obj"})
    assert pose_owners(view, {5: "cabinet_1", 6: "obj"}) == {5: ["drawer_link"], 6: ["thing"]}
    view.K = None  # without camera matrices only name prefixes decide
    assert pose_owners(view, {5: "drawer", 6: "obj"}) == {5: ["drawer_link"]}


def test_the_oracle_audits_each_target_against_the_object_its_phrase_names():
    from mindvla.supervision.oracle import target_objects

    env = {"instance_names": {0: "background", 1: "akita_black_bowl_1", 2: "wooden_cabinet_1", 3: "plate_1",
                              8: "MountedPanda0", 12: "table"}}
    goal = ["akita_black_bowl_1"]  # LIBERO's goal "(In akita_black_bowl_1 wooden_cabinet_1_top_region)"
    assert target_objects(["top drawer", "bowl"], env, goal) == [["wooden_cabinet_1"], ["akita_black_bowl_1"]]
    assert target_objects(["the thing"], env, goal) == [goal]  # a phrase naming nothing: the goal objects
    pots = {"instance_names": {1: "moka_pot_1", 2: "moka_pot_2", 3: "flat_stove_1"}}  # "put both moka pots ..."
    assert target_objects(["moka pot", "moka pot"], pots, ["moka_pot_1", "moka_pot_2", "flat_stove_1"]) == \
        [["moka_pot_1", "moka_pot_2"]] * 2  # either pot is right for either target
