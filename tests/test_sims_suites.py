"""The suite registry: every suite answers what callers used to infer from its name."""

from __future__ import annotations

import numpy as np
import pytest

from mindvla.evaluation import protocols as P
from mindvla.sims import SimError
from mindvla.sims.suites import SUITES, eval_suites, get_suite


def test_libero_and_metaworld_differ_where_the_harness_needs_them() -> None:
    lg, mw = get_suite("libero_goal"), get_suite("metaworld_mt10")
    assert lg.action_dim == 7 and mw.action_dim == 4
    assert lg.noop_action().tolist() == [0, 0, 0, 0, 0, 0, -1]  # LIBERO: gripper open
    assert np.all(mw.noop_action() == 0)
    assert (lg.hdf5_env_type, mw.hdf5_env_type) == (1, 2)
    assert (lg.lerobot_images, mw.lerobot_images) == ("libero", "upright")
    assert lg.label == "Goal" and get_suite("libero_10").label == "Long"


def test_chains_run_in_the_libero_goal_scene() -> None:
    ch = get_suite("chains")
    assert ch.chained and not get_suite("libero_goal").chained
    suite, task = ch.scene_task(None)
    assert suite == "libero_goal" and task in get_suite("libero_goal").tasks()
    assert ch.tasks() == get_suite("libero_goal").tasks()  # its subtasks are the ten goals
    assert get_suite("libero_goal").scene_task("turn_on_the_stove") == ("libero_goal", "turn_on_the_stove")


def test_protocol_defaults_come_from_the_suite() -> None:
    assert P.protocol_for("libero_10", "openvla").max_steps == get_suite("libero_10").openvla_max_steps == 520
    assert P.protocol_for("metaworld_mt10").max_steps == 500
    assert P.protocol_for("chains").max_steps == 360
    assert set(eval_suites()) == set(P.SUITES) and "metaworld" in SUITES and "metaworld" not in P.SUITES


def test_unknown_suite_is_one_clear_error() -> None:
    with pytest.raises(SimError, match="unknown suite 'nope'; suites: .*libero_goal"):
        get_suite("nope")
