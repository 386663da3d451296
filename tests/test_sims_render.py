"""Offscreen rendering: frustum culling leaves every image bit for bit as drawn without it."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.sim

SCENE_XML = """
<mujoco>
  <visual><map znear="0.01" zfar="50"/></visual>
  <worldbody>
    <light pos="0 0 4" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="5 5 0.1" rgba="0.3 0.3 0.3 1"/>
    <body name="rig" mocap="true" pos="0 0 0.5">
      <camera name="cam" pos="0 0 0" xyaxes="1 0 0 0 0 1" fovy="50"/>
    </body>
    {geoms}
    <geom name="occluder" type="box" pos="1.5 0 0.5" size="0.05 0.05 0.05" rgba="1 1 0 1"/>
  </worldbody>
</mujoco>
"""


def _scene() -> str:
    rng = np.random.default_rng(0)
    kinds = ["sphere", "capsule", "ellipsoid", "cylinder", "box"]
    geoms = []
    for i in range(40):
        pos = rng.uniform([-3, -3, 0.1], [3, 3, 1.5])
        size = rng.uniform(0.05, 0.3, 3)
        kind = kinds[i % len(kinds)]
        n = {"sphere": 1, "capsule": 2, "cylinder": 2}.get(kind, 3)
        rgba = " ".join(f"{c:.2f}" for c in rng.uniform(0.2, 1, 3))
        geoms.append(f'<geom type="{kind}" pos="{pos[0]:.3f} {pos[1]:.3f} {pos[2]:.3f}" '
                     f'size="{" ".join(f"{x:.3f}" for x in size[:n])}" euler="{i * 17} {i * 29} 0" '
                     f'rgba="{rgba} 1"/>')
    return SCENE_XML.format(geoms="\n    ".join(geoms))


def test_culled_frames_equal_full_frames_and_leave_geoms_out():
    import mujoco

    from mindvla.sims.render import CameraRenderer

    model = mujoco.MjModel.from_xml_string(_scene())
    data = mujoco.MjData(model)
    culled, full = CameraRenderer(model, 48, 64), CameraRenderer(model, 48, 64, cull=False)
    occluder = model.geom("occluder").id
    rng = np.random.default_rng(1)
    left_out = []
    for k in range(24):
        data.mocap_pos[0] = rng.uniform([-1, -1, 0.3], [1, 1, 1.2])
        q = rng.normal(size=4)
        data.mocap_quat[0] = q / np.linalg.norm(q)
        # resized after compiling (as the occluder is): its compiled bounding sphere no longer bounds it
        model.geom_size[occluder] = [0.05, 0.05, 0.05] if k % 2 else [1.4, 0.3, 0.3]
        mujoco.mj_forward(model, data)
        assert np.array_equal(culled.rgb(data, "cam"), full.rgb(data, "cam"))
        left_out.append(full._r.scene.ngeom - culled._r.scene.ngeom)
        for a, b in zip(culled.depth_and_geom_ids(data, "cam"), full.depth_and_geom_ids(data, "cam")):
            assert np.array_equal(a, b)
    culled.close()
    full.close()
    assert min(left_out) >= 0 and np.mean(left_out) > 5  # the test scene is mostly outside any one view


def test_culling_keeps_libero_frames_bit_identical():
    pytest.importorskip("libero.libero")
    from mindvla.sims.libero import LiberoEnv
    from mindvla.sims.render import CameraRenderer

    env = LiberoEnv("libero_goal", "put_the_bowl_on_the_stove", image_size=64, depth_seg=True)
    env.reset(0)
    r = env._renderer
    full = CameraRenderer(env.sim.model._model, 64, 64, hidden_groups=(0,), render_model=r.render_model, cull=False)
    rng = np.random.default_rng(0)
    for _ in range(12):
        env.step(rng.uniform(-1, 1, 7))
        data = env.sim.data._data
        for cam in ("agentview", "robot0_eye_in_hand"):
            assert np.array_equal(r.rgb(data, cam), full.rgb(data, cam))
            for a, b in zip(r.depth_and_geom_ids(data, cam), full.depth_and_geom_ids(data, cam)):
                assert np.array_equal(a, b)
    full.close()
    env.close()


def test_culling_keeps_metaworld_frames_bit_identical():
    pytest.importorskip("metaworld")
    from mindvla.sims.metaworld import FLIPPED_CAMERAS, MetaworldEnv
    from mindvla.sims.render import CameraRenderer

    env = MetaworldEnv("pick-place-v3", image_size=64, depth_seg=True)
    env.reset(0)
    r = env._renderer
    full = CameraRenderer(r.model, 64, 64, FLIPPED_CAMERAS, render_model=r.render_model, cull=False)
    rng = np.random.default_rng(0)
    for _ in range(8):
        env.step(rng.uniform(-1, 1, 4))
        data = env.data
        for cam in env.camera_names.values():
            assert np.array_equal(r.rgb(data, cam), full.rgb(data, cam))
    full.close()
    env.close()
