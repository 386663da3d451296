"""Depth rendered from recorded states (``mindvla demos add-depth``): a file stored the way the official LIBERO
datasets are (raw frames, BDDL file name only, no depth) gets back what a live ``--with-depth-seg`` recording has."""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np
import pytest

pytest.importorskip("libero.libero")

from mindvla.formats.hdf5 import DemoFile, DemoFileError  # noqa: E402
from mindvla.sims.replay import env_model, root_body_poses  # noqa: E402
from mindvla.sims.rgbd import add_depth  # noqa: E402

pytestmark = pytest.mark.sim

TASK = "put_the_bowl_on_the_plate"
T = 12


def _mjcf(layout: dict) -> str:
    """An MJCF with ``layout``'s world bodies, as the official files' ``model_file`` holds them (and more)."""
    bodies = "".join(f'<body name="{n}" pos="{" ".join(map(str, p[:3]))}" quat="{" ".join(map(str, p[3:]))}"/>'
                     for n, p in layout.items())
    return f'<mujoco model="base"><worldbody>{bodies}</worldbody></mujoco>'


def _official_copy(live: dict, path: Path, flip: bool = True, states: bool = True, model_file: bool = True) -> None:
    """Write ``live``'s frames as the official files store them: bottom row first, no orientation attribute,
    the scene named by its BDDL file only (and the MJCF the demo ran in), no depth or masks."""
    with h5py.File(path, "w") as f:
        d = f.create_group("data")
        d.attrs["problem_info"] = json.dumps({"problem_name": "libero_goal", "language_instruction": live["lang"]})
        d.attrs["env_args"] = json.dumps({"env_name": "Libero_Kitchen_Tabletop_Manipulation", "type": 1,
                                          "env_kwargs": {"bddl_file_name": f"/somewhere/libero_goal/{TASK}.bddl",
                                                         "camera_heights": 64, "camera_widths": 64}})
        g = d.create_group("demo_0")
        g.attrs["num_samples"] = T
        if model_file:
            g.attrs["model_file"] = _mjcf(live["layout"])
        g.create_dataset("actions", data=live["actions"])
        g.create_dataset("states", data=live["states"] if states else np.zeros((T, 0)))
        for k in ("agentview_rgb", "eye_in_hand_rgb"):
            g.create_dataset(f"obs/{k}", data=live[k][:, ::-1] if flip else live[k])
        for k in ("ee_states", "gripper_states", "joint_states"):
            g.create_dataset(f"obs/{k}", data=live[k])


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Twelve steps of one LIBERO-Goal episode recorded live with depth and masks, and their states."""
    os.environ.setdefault("LIBERO_CONFIG_PATH", str(tmp_path_factory.mktemp("cfg")))
    from mindvla.sims import make_env

    env = make_env("libero_goal", TASK, image_size=64, cameras=True, depth_seg=True)
    obs = env.reset_fresh(3, stream_seed=0, seed=3)  # moves the fixtures, which no state holds
    rec: dict = {"lang": env.language, "K": obs["camera_K"], "T_world": obs["camera_T_world"],
                 "layout": root_body_poses(env_model(env))}
    rng = np.random.default_rng(0)
    frames: dict = {}
    actions, states = [], []
    for _ in range(T):
        for k in ("agentview_rgb", "eye_in_hand_rgb", "ee_states", "gripper_states", "joint_states",
                  "agentview_depth", "agentview_seg", "agentview_robot_mask"):
            frames.setdefault(k, []).append(obs[k])
        states.append(env.get_state())
        a = np.r_[rng.uniform(-0.5, 0.5, 6), -1.0]
        actions.append(a)
        obs, *_ = env.step(a)
    rec["names"] = dict(env.instance_names)
    env.close()
    rec.update({k: np.stack(v) for k, v in frames.items()})
    rec["actions"], rec["states"] = np.stack(actions), np.stack(states)
    return rec


def test_official_layout_gets_the_live_depth_masks_and_camera(live: dict, tmp_path: Path) -> None:
    src = tmp_path / "official"
    src.mkdir()
    _official_copy(live, src / f"{TASK}.hdf5")
    rows = add_depth(src, tmp_path / "rgbd", progress=False)
    assert len(rows) == 1 and rows[0]["task"] == TASK and rows[0]["suite"] == "libero_goal"
    check = rows[0]["rgb_check"]
    assert check["mean_abs_diff"] < 0.01 < 5 < check["mirrored_mean_abs_diff"]
    assert check["layout"] == {"model_file": 1}
    with DemoFile(tmp_path / "rgbd" / f"{TASK}.hdf5") as f:
        assert f.upright
        d = f.read("demo_0")
        args = f.env_args
        assert f.language == live["lang"]
    assert np.abs(d.obs["agentview_depth"] - live["agentview_depth"]).max() < 1e-4
    assert np.array_equal(d.obs["agentview_robot_mask"], live["agentview_robot_mask"])
    assert np.array_equal(d.obs["agentview_seg"], live["agentview_seg"])
    assert np.array_equal(d.obs["agentview_rgb"], live["agentview_rgb"])  # stored upright now
    assert np.allclose(args["camera_K"], live["K"]) and np.allclose(args["camera_T_world"], live["T_world"])
    assert args["depth_source"] == "rendered from states" and args["suite"] == "libero_goal"
    assert {int(k): v for k, v in args["instance_names"].items()} == live["names"]
    again = add_depth(src, tmp_path / "rgbd", progress=False)  # a rerun keeps the finished file
    assert again[0]["skipped"] and again[0]["rgb_check"] == rows[0]["rgb_check"]


def test_without_the_layout_the_fixtures_stand_where_the_rebuilt_reset_put_them(live: dict, tmp_path: Path) -> None:
    src = tmp_path / "official"
    src.mkdir()
    _official_copy(live, src / f"{TASK}.hdf5", model_file=False)
    check = add_depth(src, tmp_path / "rgbd", progress=False)[0]["rgb_check"]
    assert check["layout"] == {"not recorded": 1} and check["mean_abs_diff"] > 0.5  # cabinet, stove, rack moved
    with DemoFile(tmp_path / "rgbd" / f"{TASK}.hdf5") as f:
        depth = f.read("demo_0").obs["agentview_depth"]
    assert (np.abs(depth - live["agentview_depth"]) > 0.005).mean() > 0.01


def test_states_that_do_not_reproduce_the_images_are_refused(live: dict, tmp_path: Path) -> None:
    src = tmp_path / "official"
    src.mkdir()
    _official_copy(live, src / f"{TASK}.hdf5", flip=False)  # upright frames where raw ones belong: upside down
    with pytest.raises(DemoFileError, match="do not reproduce its images"):
        add_depth(src, tmp_path / "rgbd", progress=False)
    assert not list((tmp_path / "rgbd").glob("*.hdf5")) and not list((tmp_path / "rgbd").glob(".*"))
    _official_copy(live, src / f"{TASK}.hdf5", states=False)
    with pytest.raises(DemoFileError, match="no recorded 'states'"):
        add_depth(src, tmp_path / "rgbd2", progress=False)
    with pytest.raises(DemoFileError, match="is the input"):
        add_depth(src, src, progress=False)


def test_wrist_depth_and_pose_agree_with_the_agentview(live: dict, tmp_path: Path) -> None:
    """The wrist camera's points, posed by the arm's kinematics, lie on the surfaces the agentview sees: projected
    into the agentview, none stands in front of what it shows and most lie on it."""
    from mindvla.supervision.objects3d import back_project

    src = tmp_path / "official"
    src.mkdir()
    _official_copy(live, src / f"{TASK}.hdf5")
    add_depth(src, tmp_path / "rgbd", progress=False, wrist=True)
    with DemoFile(tmp_path / "rgbd" / f"{TASK}.hdf5") as f:
        d = f.read("demo_0")
        wK = np.asarray(f.env_args["eye_in_hand_K"])
    k = T - 1
    Tw = d.obs["eye_in_hand_T_world"][k]
    assert d.obs["eye_in_hand_depth"].shape == (T, 64, 64) and d.obs["eye_in_hand_T_world"].shape == (T, 4, 4)
    centre = -Tw[:3, :3].T @ Tw[:3, 3]
    assert np.linalg.norm(centre - d.obs["ee_states"][k, :3]) < 0.15  # the camera rides on the hand
    p = back_project(d.obs["eye_in_hand_depth"][k], wK, Tw)
    p = p[np.isfinite(p).all(-1) & (d.obs["eye_in_hand_robot_mask"][k] == 0)]
    K, Ta = live["K"], live["T_world"]
    cam = p @ Ta[:3, :3].T + Ta[:3, 3]
    u = np.floor(cam[:, 0] / cam[:, 2] * K[0, 0] + K[0, 2]).astype(int)
    v = np.floor(cam[:, 1] / cam[:, 2] * K[1, 1] + K[1, 2]).astype(int)
    inside = (u >= 0) & (u < 64) & (v >= 0) & (v < 64) & (cam[:, 2] > 0)
    seen = d.obs["agentview_depth"][k][v[inside], u[inside]]
    z = cam[inside, 2]
    assert inside.mean() > 0.5
    assert (z < seen - 0.03).mean() < 0.02  # nothing floats in front of what the agentview shows
    assert (np.abs(z - seen) < 0.03).mean() > 0.5
