"""Render-only model with decimated visual meshes: physics untouched, pixels close, official look kept."""

from __future__ import annotations

import numpy as np
import pytest

from mindvla.sims.base import SimError
from mindvla.sims.lod import default_meshes, meshes_label, parse_meshes, with_legacy_render

pytestmark = pytest.mark.sim

SPHERE_XML = """
<mujoco>
  <asset>
    <mesh name="ball" file="{path}"/>
    <texture name="grid" type="2d" builtin="checker" width="64" height="64" rgb1="1 0 0" rgb2="0 0 1"/>
    <material name="grid" texture="grid"/>
  </asset>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <camera name="cam" pos="0 -0.5 0.3" xyaxes="1 0 0 0 0 1"/>
    <body name="b" pos="0 0 0.3">
      <freejoint/>
      <geom type="sphere" size="0.12" group="0" rgba="0 1 0 1"/>
      <geom type="mesh" mesh="ball" material="grid" contype="0" conaffinity="0" group="1"/>
    </body>
  </worldbody>
</mujoco>
"""


def test_mesh_settings_parse():
    assert parse_meshes("full") is None
    assert parse_meshes("lod-500") == 500
    assert meshes_label(parse_meshes("lod-64")) == "lod-64"
    assert default_meshes(64) == "lod-500" and default_meshes(256) == "full"
    for bad in ("lod", "lod-2", "500", "coarse"):
        with pytest.raises(SimError, match="meshes must be"):
            parse_meshes(bad)


def test_legacy_libero_render_settings_are_completed():
    assert with_legacy_render({"image_size": 64}, "libero_goal") == {
        "image_size": 64, "meshes": "full", "collision_geoms": True}
    assert with_legacy_render({"image_size": 64, "meshes": "lod-500"}, "libero_goal")["meshes"] == "lod-500"
    assert with_legacy_render({"image_size": 64}, "metaworld_mt10") == {"image_size": 64, "meshes": "full"}
    assert with_legacy_render({"image_size": 64}, "lerobot") == {"image_size": 64}  # an imported dataset


def _sphere_obj(path, subdivisions=4):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.1)
    uv = np.c_[0.5 + np.arctan2(m.vertices[:, 1], m.vertices[:, 0]) / (2 * np.pi), 0.5 + m.vertices[:, 2] / 0.2]
    lines = [f"v {x} {y} {z}" for x, y, z in m.vertices] + [f"vt {u} {v}" for u, v in uv]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in m.faces]
    path.write_text("\n".join(lines) + "\n")
    return len(m.faces)


def test_render_model_decimates_visual_meshes_only(tmp_path, monkeypatch):
    mujoco = pytest.importorskip("mujoco")
    from mindvla.sims.lod import RenderModel, visual_only_meshes
    from mindvla.sims.render import CameraRenderer

    monkeypatch.setenv("MINDVLA_CACHE", str(tmp_path / "cache"))
    faces = _sphere_obj(tmp_path / "ball.obj")
    xml = SPHERE_XML.format(path=tmp_path / "ball.obj")
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    assert visual_only_meshes(model).tolist() == [True]
    low = RenderModel(xml, model, max_faces=200)
    assert model.mesh_facenum[0] == faces and low.model.mesh_facenum[0] <= 200
    data.qpos[:3] = [0.05, 0.0, 0.32]  # move the body: the render copy follows the physics state
    mujoco.mj_forward(model, data)
    full = CameraRenderer(model, 64, 64, hidden_groups=(0,))
    lod = CameraRenderer(model, 64, 64, hidden_groups=(0,), render_model=low)
    a, b = full.rgb(data, "cam").astype(int), lod.rgb(data, "cam").astype(int)
    assert (np.abs(a - b).max(-1) > 40).mean() < 0.03  # silhouette and texture kept
    assert (a[..., 2] > 80).mean() > 0.02 and (b[..., 2] > 80).mean() > 0.02  # texture kept
    shown = CameraRenderer(model, 64, 64).rgb(data, "cam")  # collision sphere (group 0, green) drawn
    assert shown[..., 1].mean() > a[..., 1].mean() + 20
    assert list((tmp_path / "cache" / "meshes").glob("*.obj"))  # cached for the next build
    for r in (full, lod):
        r.close()


def test_render_model_refuses_another_structure(tmp_path, monkeypatch):
    mujoco = pytest.importorskip("mujoco")
    from mindvla.sims.lod import RenderModel

    monkeypatch.setenv("MINDVLA_CACHE", str(tmp_path / "cache"))
    _sphere_obj(tmp_path / "ball.obj", subdivisions=2)
    xml = SPHERE_XML.format(path=tmp_path / "ball.obj")
    other = mujoco.MjModel.from_xml_string(xml.replace("<freejoint/>", ""))
    with pytest.raises(SimError, match="structure"):
        RenderModel(xml, other, max_faces=50)


def test_libero_decimated_meshes_keep_physics_and_look():
    pytest.importorskip("libero.libero")
    from robosuite.utils.binding_utils import MjRenderContextOffscreen

    from mindvla.sims.libero import LiberoEnv

    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (12, 7))
    out = {}
    for meshes in ("full", "lod-500"):
        env = LiberoEnv("libero_goal", "open_the_middle_drawer_of_the_cabinet", image_size=64, meshes=meshes)
        env.reset(3)
        for a in actions:
            obs, *_ = env.step(a)
        out[meshes] = env.get_state(), obs["agentview_rgb"].astype(float), obs["eye_in_hand_rgb"].astype(float)
        assert env.render_settings()["meshes"] == meshes and env.render_settings()["collision_geoms"] is False
        if meshes == "full":  # robosuite's own offscreen render of the same state, as its env configures it
            if env.sim._render_context_offscreen is None:
                MjRenderContextOffscreen(env.sim, device_id=-1)
            env.sim._render_context_offscreen.vopt.geomgroup[0] = 0
            raw = np.asarray(env.sim.render(camera_name="agentview", width=64, height=64))[::-1].astype(float)
            assert np.abs(raw - out["full"][1]).mean() < 3.0  # lighting details only (robosuite: shadows)
        env.close()
    assert np.array_equal(out["full"][0], out["lod-500"][0])  # bit-identical physics
    for view in (1, 2):
        assert np.abs(out["full"][view] - out["lod-500"][view]).mean() < 12


def test_metaworld_decimated_meshes_keep_physics_goal_site_and_look():
    """metaworld's render-only model (built from its MjSpec, every drawn mesh decimated): the trajectory is
    bit for bit the one of full meshes, the goal site metaworld writes into the data is drawn where it is."""
    from mindvla.sims import make_env, make_expert

    out = {}
    for meshes in ("full", "lod-500"):
        env = make_env("metaworld_mt10", "reach-v3", image_size=64, depth_seg=True, meshes=meshes)
        obs = env.reset(2)
        expert = make_expert(env)
        for _ in range(15):
            obs, *_ = env.step(expert.act(obs))
        out[meshes] = obs
        assert env.render_settings()["meshes"] == meshes
        if meshes == "lod-500":
            r = env._renderer.render_model
            assert r.model.mesh_facenum.sum() < env.model.mesh_facenum.sum() / 5  # the arm's meshes too
            goal = env.model.site("goal").id
            assert np.allclose(r.data.site_xpos[goal], env.data.site_xpos[goal])
        env.close()
    full, low = out["full"], out["lod-500"]
    assert np.array_equal(full["sim_state"], low["sim_state"])  # physics never sees the decimated meshes
    for cam in ("agentview_rgb", "eye_in_hand_rgb"):
        d = np.abs(full[cam].astype(int) - low[cam].astype(int))
        assert d.mean() < 4 and (d.max(-1) > 16).mean() < 0.08, cam
    assert (full["agentview_seg"] != low["agentview_seg"]).mean() < 0.03
