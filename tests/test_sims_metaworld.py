"""metaworld suites behind SimEnv: construct, step, upright images, camera matrices, registry errors."""

from __future__ import annotations

import numpy as np
import pytest

from mindvla.sims import SimError, list_suites, list_tasks, make_env, make_expert, resolve_tasks
from mindvla.sims.render import project

pytestmark = pytest.mark.sim
SIZE = 64


@pytest.fixture(scope="module")
def env():
    e = make_env("metaworld_mt10", "pick-place-v3", image_size=SIZE, depth_seg=True)
    yield e
    e.close()


def test_registry_lists_suites_and_tasks():
    assert {"metaworld_mt10", "metaworld", "libero_object"} <= set(list_suites())
    mt10 = list_tasks("metaworld_mt10")
    assert len(mt10) == 10 and "drawer-close-v3" in mt10
    assert len(list_tasks("metaworld")) == 50
    assert resolve_tasks("metaworld_mt10", "0,drawer-close-v3,0") == ["reach-v3", "drawer-close-v3"]
    with pytest.raises(SimError, match="unknown suite .no_such_suite.; suites: .*metaworld_mt10"):
        list_tasks("no_such_suite")
    with pytest.raises(SimError, match="0:reach-v3"):
        resolve_tasks("metaworld_mt10", "open-the-fridge")
    with pytest.raises(SimError):
        resolve_tasks("metaworld_mt10", "10")


def test_constructs_and_steps(env):
    obs = env.reset(init_state=0, seed=0)
    assert env.action_dim == 4 and env.language == "pick up the puck and place it at the goal"
    assert obs["agentview_rgb"].shape == (SIZE, SIZE, 3) and obs["agentview_rgb"].dtype == np.uint8
    assert obs["eye_in_hand_rgb"].shape == (SIZE, SIZE, 3)
    assert obs["state"].shape == (4,) and obs["state"].dtype == np.float32
    assert obs["joint_states"].shape == (7,)
    assert obs["agentview_depth"].shape == (SIZE, SIZE) and obs["agentview_seg"].dtype == np.int32
    assert obs["agentview_rgb"].std() > 10  # not a blank frame
    robot = obs["agentview_robot_mask"].astype(bool)  # the arm's own body, and nothing else
    arm = [i for i, n in env.instance_names.items() if n == "base"]
    assert robot.sum() > 10 and np.array_equal(robot, np.isin(obs["agentview_seg"], arm))
    ee0 = obs["ee_states"].copy()
    for _ in range(5):
        obs, reward, success, info = env.step(np.array([1.0, 0.0, 0.0, 0.0]))
    assert obs["ee_states"][0] > ee0[0] + 0.01  # +x action moves the hand along +x
    assert not success and "success" in info


def test_init_states_deterministic_and_distinct(env):
    a = env.reset(init_state=3)["object_poses"]["obj"]
    b = env.reset(init_state=3)["object_poses"]["obj"]
    c = env.reset(init_state=4)["object_poses"]["obj"]
    np.testing.assert_allclose(a, b)
    assert np.linalg.norm(a[:3] - c[:3]) > 1e-3


def test_state_round_trip(env):
    env.reset(init_state=0)
    for _ in range(3):
        env.step(np.array([0.0, 1.0, 0.0, 1.0]))
    saved = env.get_state()
    poses = env.object_poses()
    for _ in range(3):
        env.step(np.array([1.0, 0.0, -1.0, -1.0]))
    env.set_state(saved)
    np.testing.assert_allclose(env.get_state(), saved)
    np.testing.assert_allclose(env.object_poses()["obj"], poses["obj"], atol=1e-6)


def test_images_upright(env):
    obs = env.reset(init_state=0)
    seg = obs["agentview_seg"]
    names = {v: k for k, v in env.instance_names.items()}
    rows = np.nonzero(seg == names["tablelink"])[0]
    assert rows.size > 0.1 * SIZE * SIZE
    assert rows.mean() > SIZE / 2  # the table lies in the lower half of agentview
    robot_rows = np.nonzero(seg == names["base"])[0]
    assert robot_rows.min() < SIZE / 4  # the arm reaches up to the top of the image


def test_camera_matrices_project_objects_onto_their_pixels(env):
    obs = env.reset(init_state=1)
    K, T = obs["camera_K"], obs["camera_T_world"]
    obj = env.model.body("obj").id
    u, v, z = project(K, T, obs["object_poses"]["obj"][None, :3])[0]
    assert 0 <= u < SIZE and 0 <= v < SIZE
    patch = obs["agentview_seg"][int(v) - 1:int(v) + 2, int(u) - 1:int(u) + 2]
    assert (patch == obj).any()
    depth = obs["agentview_depth"][int(v), int(u)]
    assert abs(depth - z) < 0.05  # metric z-depth of the puck's surface near its centre


def test_expert_succeeds(env):
    expert = make_expert(env, noise=0.0)
    obs = env.reset(init_state=2)
    expert.reset(obs, seed=0)
    for _ in range(200):
        obs, _, success, _ = env.step(expert.act(obs))
        if success:
            break
    assert success and env.success()


def test_noisy_expert_executes_noise_but_labels_the_clean_action(env):
    obs = env.reset(init_state=3)
    clean, noisy = make_expert(env, noise=0.0), make_expert(env, noise=0.1, seed=1)
    clean.reset(obs)
    noisy.reset(obs, seed=1)
    a0, a1 = clean.act(obs), noisy.act(obs)
    assert not np.allclose(a0, a1)  # the action to execute carries the noise
    assert np.allclose(noisy.label, a0) and np.allclose(clean.label, a0)  # the label does not


def test_agentview_is_the_narrowed_corner2_camera(env):
    from mindvla.sims.metaworld import AGENTVIEW_CAMERA, AGENTVIEW_FOVY

    assert env.camera_names["agentview"] == AGENTVIEW_CAMERA == "corner2"
    assert env.model.cam_fovy[env.model.camera(AGENTVIEW_CAMERA).id] == AGENTVIEW_FOVY
    obs = env.reset(init_state=0)
    f = 0.5 * SIZE / np.tan(np.deg2rad(AGENTVIEW_FOVY) / 2)
    assert np.isclose(obs["camera_K"][0, 0], f)  # K follows the narrowed field of view
    # the puck and the goal both lie inside the image
    goal = env.sim_state[-3:]
    for p in (obs["object_poses"]["obj"][:3], goal):
        u, v, _ = project(obs["camera_K"], obs["camera_T_world"], p[None])[0]
        assert 2 <= u < SIZE - 2 and 2 <= v < SIZE - 2


def test_bad_task_and_occlusion_requests():
    with pytest.raises(SimError, match="tasks:"):
        make_env("metaworld", "no-such-task-v3")
    with pytest.raises(SimError, match="single target"):
        make_env("metaworld_mt10", "reach-v3", occlusion=0.3)


def test_goal_objects_name_the_instance_the_instruction_is_about():
    from mindvla.sims import goal_objects

    assert goal_objects("metaworld_mt10", "pick-place-v3") == ["obj"]
    assert goal_objects("metaworld_mt10", "button-press-topdown-v3") == ["box"]
    assert goal_objects("metaworld_mt10", "reach-v3") is None  # a point in space, no object
    assert goal_objects("libero_goal", "turn_on_the_stove") is None  # LIBERO files carry their BDDL


def test_depth_and_segmentation_of_one_pass_equal_the_two_passes(env):
    from mindvla.sims.metaworld import AGENTVIEW_CAMERA, FLIPPED_CAMERAS

    env.reset(1)
    obs = env.step(np.array([0.3, -0.2, 0.1, 1.0]))[0]
    r = env._renderer
    assert AGENTVIEW_CAMERA in FLIPPED_CAMERAS  # the flipped path is the one checked
    assert np.array_equal(obs["agentview_depth"], r.depth(env.data, AGENTVIEW_CAMERA))
    assert np.array_equal(obs["agentview_seg"], r.seg(env.data, AGENTVIEW_CAMERA))
