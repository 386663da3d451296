"""LIBERO env and scripted expert: real simulator, one env per suite used, short rollouts."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("libero.libero")

from mindvla.sims.base import SimError  # noqa: E402
from mindvla.sims.experts import LiberoExpert, run_episode  # noqa: E402
from mindvla.sims.libero import (  # noqa: E402
    CHAIN_SCENE_TASK,
    LiberoEnv,
    goal_predicates,
    resolve_task,
    task_names,
)

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def obj_env():
    env = LiberoEnv("libero_object", 0, image_size=64, cameras=True, depth_seg=True)
    yield env
    env.close()


@pytest.fixture(scope="module")
def goal_env():
    env = LiberoEnv("libero_goal", CHAIN_SCENE_TASK, cameras=False)
    yield env
    env.close()


def test_tasks_by_index_and_name():
    names = task_names("libero_object")
    assert len(names) == 10
    assert resolve_task("libero_object", names[3]) == 3
    assert resolve_task("libero_object", "3") == 3
    assert len(task_names("libero_90")) == 90


def test_unknown_task_and_suite_list_what_exists():
    with pytest.raises(SimError) as e:
        resolve_task("libero_object", "pick_up_the_unicorn")
    msg = str(e.value)
    assert "pick_up_the_alphabet_soup_and_place_it_in_the_basket" in msg and "\n" not in msg
    with pytest.raises(SimError, match="libero_spatial"):
        task_names("libero_100")
    with pytest.raises(SimError):
        resolve_task("libero_goal", 10)


def test_observation_layout_and_step(obj_env):
    obs = obj_env.reset(0)
    assert obj_env.language == "pick up the alphabet soup and place it in the basket"
    assert obs["agentview_rgb"].shape == (64, 64, 3) and obs["agentview_rgb"].dtype == np.uint8
    assert obs["eye_in_hand_rgb"].shape == (64, 64, 3)
    assert obs["ee_states"].shape == (6,) and obs["gripper_states"].shape == (2,)
    assert obs["joint_states"].shape == (7,)
    assert obs["state"].dtype == np.float32 and obs["state"].shape == (8,)
    assert obs["agentview_depth"].shape == (64, 64) and obs["agentview_depth"].dtype == np.float32
    assert obs["camera_K"].shape == (3, 3) and obs["camera_T_world"].shape == (4, 4)
    a = np.zeros(7)
    a[2] = 0.5  # move up
    z0 = obs["ee_states"][2]
    for _ in range(5):
        obs, _, ok, _ = obj_env.step(a)
    assert obs["ee_states"][2] > z0 + 0.02 and not ok


def test_images_upright_and_segmentation_names(obj_env):
    obs = obj_env.reset(0)
    seg = obs["agentview_seg"]
    ids = {n: i for i, n in obj_env.instance_names.items()}
    assert "alphabet_soup_1" in ids and "basket_1" in ids
    H = seg.shape[0]
    # the floor/arena fills the bottom rows of agentview, the robot sits in the upper half
    robot = [i for n, i in ids.items() if "Panda" in n and "Gripper" not in n]
    rows = np.nonzero(np.isin(seg, robot))[0]
    assert rows.size and rows.mean() < H / 2
    assert np.isin(seg[-3:], [ids.get("arena", -9), ids.get("table", -9)]).mean() > 0.5
    # projecting an object's world position with camera_K / camera_T_world lands on its mask
    p = obs["object_poses"]["basket_1"][:3]
    pc = obs["camera_T_world"] @ np.append(p, 1.0)
    u, v = (obs["camera_K"] @ pc[:3])[:2] / pc[2]
    win = seg[max(int(v) - 3, 0):int(v) + 4, max(int(u) - 3, 0):int(u) + 4]
    assert (win == ids["basket_1"]).any()
    d = obs["agentview_depth"][seg == ids["basket_1"]]
    assert abs(float(np.median(d)) - pc[2]) < 0.15


def test_expert_demo_succeeds_with_cameras_off(obj_env):
    obj_env.cameras, obj_env.depth_seg = False, False  # fast stepping; renderer kept
    try:
        ex = LiberoExpert(obj_env, seed=0)
        ok, steps = run_episode(obj_env, ex, init_state=0, seed=0)
        assert ok, ex.stage
        assert steps < obj_env.max_steps
        assert obj_env.success()
    finally:
        obj_env.cameras, obj_env.depth_seg = True, True
    frame = obj_env.observe()["agentview_rgb"]  # one rendered frame of the final state
    assert frame.std() > 5


def test_goal_predicates_of_every_libero_goal_task_in_one_scene(goal_env):
    goal_env.reset(0)
    for t in task_names("libero_goal"):
        preds = goal_predicates("libero_goal", t)
        assert preds
        assert goal_env.check_predicates(preds) is False, t  # nothing done yet
    env = goal_env.env
    sim = env.sim
    # open the middle drawer / turn the stove knob by setting their joints: predicates follow
    preds = goal_predicates("libero_goal", "open_the_middle_drawer_of_the_cabinet")
    assert preds == [["open", "wooden_cabinet_1_middle_region"]]
    sim.data.set_joint_qpos("wooden_cabinet_1_middle_level", -0.15)
    sim.data.set_joint_qpos("flat_stove_1_button", 1.0)
    sim.forward()
    assert goal_env.check_predicates(preds)
    assert goal_env.eval_predicate(["Turnon", "flat_stove_1"])
    assert not goal_env.eval_predicate(["open", "wooden_cabinet_1_top_region"])
    with pytest.raises(SimError):
        goal_env.eval_predicate(["on", "unicorn_1", "plate_1"])
    goal_env.set_language("turn on the stove")
    assert goal_env.observe()["language"] == "turn on the stove"
    goal_env.reset(0)
    assert not goal_env.eval_predicate(["Turnon", "flat_stove_1"])


def test_occluder_hides_requested_fraction():
    env = LiberoEnv("libero_object", 0, cameras=False, occlusion=0.3)
    try:
        obs = env.reset(0)
        assert abs(obs["occluded_fraction"] - 0.3) <= 0.05
        # independent check from the segmentation: target pixels with / without the box
        ids = {n: i for i, n in env.instance_names.items()}
        tgt = ids[env.occlusion_target]
        assert env.occlusion_target == "alphabet_soup_1"
        seen = int((env.segmentation() == tgt).sum())
        n0 = env.occlusion_info.target_pixels
        assert abs(1 - seen / n0 - 0.3) <= 0.05
        assert (env.segmentation() == ids["mindvla_occluder"]).any()
        _, _, _, info = env.step(np.zeros(7))
        assert info["occluder_contact"] is False
    finally:
        env.close()
    with pytest.raises(SimError, match="single target"):
        LiberoEnv("libero_10", 0, cameras=False, occlusion=0.3)


def test_fresh_placements_are_not_official_init_states(obj_env):
    from mindvla.sims.libero import init_fingerprints

    official = init_fingerprints("libero_object", 0, list(range(50)))
    fresh = []
    for k in range(3):
        obj_env.reset_fresh(k, stream_seed=0, seed=k)
        fresh.append(obj_env.fingerprint())
    fresh = np.stack(fresh)
    assert np.abs(fresh[:, None] - official[None]).max(-1).min() > 1e-3  # none is an official start
    assert np.abs(fresh[0] - fresh[1]).max() > 1e-3  # placements differ
    obj_env.reset_fresh(1, stream_seed=0, seed=5)
    assert np.array_equal(obj_env.fingerprint(), fresh[1])  # the stream is seeded, not the episode seed
    obj_env.reset(4)
    assert np.abs(obj_env.fingerprint() - official[4]).max() <= 1e-6


def test_fresh_placements_perturb_the_arm_as_the_official_init_states_do(obj_env):
    from mindvla.sims.libero import ARM_INIT_NOISE

    home = np.median([obj_env.reset(i)["joint_states"] for i in range(20)], 0)
    official = np.stack([obj_env.reset(i)["joint_states"] for i in range(20)]) - home
    fresh = np.stack([obj_env.reset_fresh(k, stream_seed=0)["joint_states"] for k in range(20)]) - home
    assert 0.5 * ARM_INIT_NOISE < official.std() < 1.5 * ARM_INIT_NOISE  # what the constant was measured from
    assert 0.5 * ARM_INIT_NOISE < fresh.std() < 1.5 * ARM_INIT_NOISE  # not one arm pose for every demo
    assert np.abs(fresh.mean(0)).max() < 0.02 and np.unique(fresh.round(4), axis=0).shape[0] == 20


def test_official_file_images_read_in_live_orientation(obj_env, tmp_path):
    """An HDF5 written the way the official LIBERO datasets store images (robosuite's offscreen frames,
    no orientation attribute) reads back in the orientation of a live observation of the same state."""
    import h5py
    from robosuite.utils.binding_utils import MjRenderContextOffscreen

    from mindvla.formats.hdf5 import DemoFile

    obs = obj_env.reset(2)
    size = obj_env.image_size
    if obj_env.sim._render_context_offscreen is None:  # what robosuite's camera observables render with
        MjRenderContextOffscreen(obj_env.sim, device_id=-1)
    obj_env.sim._render_context_offscreen.vopt.geomgroup[0] = 0  # as robosuite's env sets it: no collision geoms
    raw = np.asarray(obj_env.sim.render(camera_name="agentview", width=size, height=size))  # as robosuite stores it
    obs = obj_env.observe()
    path = tmp_path / "official.hdf5"
    with h5py.File(path, "w") as f:
        g = f.create_group("data/demo_0")
        f["data"].attrs["problem_info"] = '{"language_instruction": "pick it"}'
        g.create_dataset("actions", data=np.zeros((1, 7)))
        g.create_dataset("obs/agentview_rgb", data=raw[None])
    with DemoFile(path) as f:
        assert not f.upright
        read = f.frames("demo_0", "agentview_rgb")[0].astype(float)
        assert np.array_equal(f.read("demo_0").obs["agentview_rgb"][0], read.astype(np.uint8))
    live = obs["agentview_rgb"].astype(float)
    err = np.abs(read - live).mean()
    assert err < 0.5 * np.abs(read[::-1] - live).mean()  # matches the live view, not its upside-down copy
    assert err < 20  # decimated meshes (the fixture's default) differ in detail only; full meshes: test_sims_lod


def test_depth_and_masks_of_one_pass_equal_the_separate_passes(obj_env):
    obj_env.reset(1)
    obs = obj_env.step(np.array([0.3, -0.2, 0.1, 0, 0, 0, 1.0]))[0]
    r, data = obj_env._renderer, obj_env.sim.data._data
    assert np.array_equal(obs["agentview_depth"], r.depth(data, "agentview"))
    assert np.array_equal(obs["agentview_seg"], obj_env.segmentation("agentview"))
    assert np.array_equal(obs["agentview_robot_mask"].astype(bool), obj_env.robot_mask("agentview"))


def test_depth_sees_no_invisible_site(obj_env):
    # robosuite's grip-site cylinder is transparent: nothing in RGB, but drawn it writes the depth buffer
    import mujoco

    obj_env.reset(0)
    r, data = obj_env._renderer, obj_env.sim.data._data
    raw = r._render(data, "agentview", "seg")
    drawn = raw[..., 1] >= 0  # something was drawn there (-1: nothing)
    assert (raw[drawn, 1] == int(mujoco.mjtObj.mjOBJ_GEOM)).all()  # geoms only: the sensor passes draw no site
    rgb = r.rgb(data, "agentview")
    r._sensor_opt.sitegroup[:] = r._opt.sitegroup  # the sites drawn, as before the fix
    try:
        with_sites = r._render(data, "agentview", "seg")
        assert (with_sites[..., 1] == int(mujoco.mjtObj.mjOBJ_SITE)).any()  # they would show in depth ...
    finally:
        r._sensor_opt.sitegroup[:] = 0
    assert np.array_equal(rgb, r.rgb(data, "agentview"))  # ... and not in the image


def test_an_episode_in_a_reused_env_is_the_episode_of_a_fresh_env(goal_env):
    """A soft reset keeps robosuite's integrated gripper command; the env resets it, so what ran before (here:
    another episode ending on a closed gripper) does not change an episode."""
    rng = np.random.default_rng(0)
    goal_env.reset(0, seed=7)
    for a in rng.uniform(-1, 1, (40, 7)):
        goal_env.step(np.r_[a[:6], 1.0])
    actions = rng.uniform(-1, 1, (30, 7))
    goal_env.reset(1, seed=5)
    for a in actions:
        goal_env.step(a)
    fresh = LiberoEnv("libero_goal", CHAIN_SCENE_TASK, cameras=False)
    try:
        fresh.reset(1, seed=5)
        for a in actions:
            fresh.step(a)
        assert np.array_equal(fresh.get_state(), goal_env.get_state())
    finally:
        fresh.close()
