"""The occlusion variant: generic placement on a small MJCF, and the metaworld hook (F ± 0.05)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from mindvla.sims import make_env  # noqa: E402
from mindvla.sims import occlusion as occ  # noqa: E402
from mindvla.sims.render import CameraRenderer  # noqa: E402

pytestmark = pytest.mark.sim

SCENE = """
<mujoco>
  <worldbody>
    <light pos="0 0 3"/>
    <geom name="floor" type="plane" size="2 2 0.1" rgba="0.8 0.8 0.8 1"/>
    <camera name="front" pos="0 -1.2 0.6" xyaxes="1 0 0 0 0.45 0.9"/>
    <body name="target" pos="0 0 0.05"><geom name="target_geom" type="box" size="0.05 0.05 0.05"/></body>
    <body name="arm" pos="0 -0.2 0.6"><freejoint/><geom name="arm_geom" type="sphere" size="0.03"/></body>
  </worldbody>
</mujoco>
"""


def _measured(model, data, renderer, occluder, target_geoms, camera):
    """Hidden fraction, recomputed from two fresh segmentations (box in place vs parked)."""
    pos = model.body_pos[occluder.body_id].copy()
    with_box = np.isin(renderer.geom_ids(data, camera), target_geoms).sum()
    occ.park_occluder(model, data, occluder)
    without = np.isin(renderer.geom_ids(data, camera), target_geoms).sum()
    model.body_pos[occluder.body_id] = pos
    mujoco.mj_kinematics(model, data)
    return 1.0 - with_box / without


@pytest.mark.parametrize("fraction", [0.25, 0.5, 0.75])
def test_generic_placement_hides_requested_fraction(fraction):
    model = mujoco.MjModel.from_xml_string(occ.inject_occluder(SCENE))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    r = CameraRenderer(model, 96, 96)
    o = occ.Occluder.find(model)
    target = np.array([model.geom("target_geom").id])
    res = occ.place_occluder(model, data, o, "front", target, fraction, r)
    assert abs(res.fraction - fraction) <= 0.05
    assert abs(_measured(model, data, r, o, target, "front") - fraction) <= 0.05
    assert res.target_pixels > 100
    # the box stands between camera and target
    cam, tgt = data.cam_xpos[model.camera("front").id], data.geom_xpos[target[0]]
    box = data.xpos[o.body_id]
    assert np.linalg.norm(box - cam) < np.linalg.norm(tgt - cam)
    r.close()


def test_arm_through_the_visual_only_box_is_reported():
    model = mujoco.MjModel.from_xml_string(occ.inject_occluder(SCENE))
    data = mujoco.MjData(model)
    o = occ.Occluder.find(model)
    arm = np.array([model.geom("arm_geom").id])
    model.body_pos[o.body_id] = [0.0, -0.2, 0.3]  # right under the falling sphere
    mujoco.mj_forward(model, data)
    assert not occ.occluder_contact(model, data, o.geom_ids, arm)
    hit = False
    arm_body = model.body("arm").id
    for _ in range(500):
        mujoco.mj_step(model, data)
        hit = hit or occ.occluder_contact(model, data, o.geom_ids, arm)
    assert hit
    assert data.xpos[arm_body][2] < 0.3 - 0.02  # the box is seen, never felt: the sphere fell through it
    assert not occ.occluder_contact(model, data, o.geom_ids, np.array([model.geom("floor").id]))


def test_inject_needs_worldbody():
    with pytest.raises(occ.OcclusionError):
        occ.inject_occluder("<mujoco/>")
    with pytest.raises(occ.OcclusionError):
        occ.Occluder.find(mujoco.MjModel.from_xml_string(SCENE))


@pytest.mark.parametrize("task,fraction,init_states", [("pick-place-v3", 0.25, (0, 1)), ("drawer-open-v3", 0.5, (2,))])
def test_metaworld_occluder_hides_fraction(task, fraction, init_states):
    env = make_env("metaworld_mt10", task, image_size=128, depth_seg=True, occlusion=fraction)
    try:
        target = env.model.body({"pick-place-v3": "obj", "drawer-open-v3": "drawer"}[task]).id
        for init_state in init_states:
            obs = env.reset(init_state=init_state)
            assert abs(obs["occluded_fraction"] - fraction) <= 0.05
            box = env.model.body(occ.OCCLUDER_BODY).id
            # independent check from the observation's segmentation vs a render with the box parked
            visible = (obs["agentview_seg"] == target).sum()
            assert (obs["agentview_seg"] == box).any()
            occ.park_occluder(env.model, env.data, env._occluder)
            full = (env._renderer.seg(env.data, env.camera_names["agentview"]) == target).sum()
            assert abs((1 - visible / full) - fraction) <= 0.05
        obs, _, _, info = env.step(np.zeros(4))
        assert info["occluder_contact"] in (True, False)
    finally:
        env.close()
