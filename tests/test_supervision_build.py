"""supervise build end to end.

* A two-target demo rendered here from a small MuJoCo scene (real depth, instance segmentation and camera
  matrices; two identical black bowls, one of them manipulated, then the cream cheese), built with
  rgbd-fusion: choice among identical distractors by motion, m_t switching after the first grasp, phase
  check, BDDL goal match, resume, feature cache, one-line errors.
* A metaworld demo recorded with ``mindvla.demos.record_demos(..., with_depth_seg=True)``, built with
  sim-mesh (the scene rebuilt from env_args).
* LIBERO (libero_object, libero_10) demos recorded the same way, built with sim-mesh (about 2 min for both
  on 2 idle cores); MINDVLA_TEST_DEMOS=DIR reuses DIR/<suite>/<task>.hdf5 recorded earlier by
  ``mindvla demos --with-depth-seg``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mindvla.errors import UserError
from mindvla.formats.hdf5 import Demo, DemoFile, DemoWriter
from mindvla.supervision.build import BuildError, bddl_goal_objects, build_supervision
from mindvla.supervision.store import SupervisionStore

SCENE = """
<mujoco>
  <visual><global offwidth="128" offheight="128"/></visual>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1"/>
    <geom name="table" type="box" size="0.6 0.6 0.02" pos="0 0 -0.02" rgba="0.6 0.5 0.4 1"/>
    <camera name="agentview" pos="0 -0.9 0.9" xyaxes="1 0 0 0 0.7071 0.7071" fovy="50"/>
    <body name="akita_black_bowl_1" mocap="true" pos="-0.25 0.1 0.03">
      <geom type="cylinder" size="0.06 0.03" rgba="0.1 0.1 0.1 1"/></body>
    <body name="akita_black_bowl_2" mocap="true" pos="0.05 0.1 0.03">
      <geom type="cylinder" size="0.06 0.03" rgba="0.1 0.1 0.1 1"/></body>
    <body name="cream_cheese_1" mocap="true" pos="0.25 -0.15 0.03">
      <geom type="box" size="0.05 0.03 0.03" rgba="0.9 0.9 0.95 1"/></body>
    <body name="basket_1" pos="-0.2 -0.25 0.03">
      <geom type="box" size="0.1 0.08 0.03" rgba="0.7 0.2 0.2 1"/></body>
    <body name="PandaGripper0" mocap="true" pos="0 0 0.4">
      <geom type="box" size="0.02 0.02 0.04" rgba="0.8 0.8 0.8 1" contype="0" conaffinity="0"/></body>
  </worldbody>
</mujoco>
"""
BDDL = """(define (problem test)
  (:objects
    akita_black_bowl_1 akita_black_bowl_2 - akita_black_bowl
    cream_cheese_1 - cream_cheese
    basket_1 - basket
  )
  (:goal
    (And (On akita_black_bowl_2 basket_1_contain_region) (On cream_cheese_1 basket_1_contain_region))
  )
)
"""
LANGUAGE = "pick up the black bowl and place it in the basket, then put the cream cheese in the basket"


def _script(T: int = 60) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """Gripper path, mocap object paths and gripper command: bowl_2 then cream cheese into the basket."""
    basket = np.array([-0.2, -0.25, 0.09])
    bowl2, cheese = np.array([0.05, 0.1, 0.03]), np.array([0.25, -0.15, 0.03])
    lift = np.array([0, 0, 0.06])
    ee = np.zeros((T, 3))
    pos = {"akita_black_bowl_2": np.repeat(bowl2[None], T, 0), "cream_cheese_1": np.repeat(cheese[None], T, 0)}
    closed = np.zeros(T, bool)
    ee[0:8] = np.linspace((0.3, 0.2, 0.4), bowl2 + lift, 8)
    closed[8:24] = True
    ee[8:24] = np.linspace(bowl2 + lift, basket + lift, 16)
    pos["akita_black_bowl_2"][8:24] = ee[8:24] - lift
    pos["akita_black_bowl_2"][24:] = basket
    ee[24:34] = np.linspace(basket + lift, cheese + lift, 10)
    closed[34:50] = True
    ee[34:50] = np.linspace(cheese + lift, basket + 2 * lift, 16)
    pos["cream_cheese_1"][34:50] = ee[34:50] - lift
    pos["cream_cheese_1"][50:] = basket + lift
    ee[50:] = np.linspace(basket + 2 * lift, (0, 0, 0.4), T - 50)
    return ee, pos, closed


def render_fixture(path: Path, size: int = 64, T: int = 60, drop_seg: bool = False) -> Path:
    """Render the scripted two-target demo with MuJoCo and write it in the LIBERO layout."""
    from mindvla.sims.render import CameraRenderer, mujoco  # sets MUJOCO_GL before importing mujoco

    m = mujoco.MjModel.from_xml_string(SCENE)
    d = mujoco.MjData(m)
    r = CameraRenderer(m, size, size)
    ee, pos, closed = _script(T)
    obs: dict[str, list] = {"agentview_rgb": [], "agentview_depth": [], "agentview_seg": []}
    for t in range(T):
        for name, p in pos.items():
            d.mocap_pos[m.body_mocapid[m.body(name).id]] = p[t]
        d.mocap_pos[m.body_mocapid[m.body("PandaGripper0").id]] = ee[t] + (0, 0, 0.05)
        mujoco.mj_forward(m, d)
        obs["agentview_rgb"].append(r.rgb(d, "agentview"))
        obs["agentview_depth"].append(r.depth(d, "agentview"))
        obs["agentview_seg"].append(r.seg(d, "agentview"))
    names = {int(b): m.body(int(b)).name for b in np.unique(m.body_rootid)}
    names[-1] = "background"
    names[0] = "table"  # the world body holds the table geom
    env_args = {"type": "test", "instance_names": {str(k): v for k, v in names.items()},
                "camera_K": r.K("agentview").tolist(), "camera_T_world": r.T_world(d, "agentview").tolist()}
    r.close()
    actions = np.zeros((T, 7))
    actions[:, -1] = np.where(closed, 1.0, -1.0)
    o = {k: np.stack(v) for k, v in obs.items()}
    if drop_seg:
        del o["agentview_seg"]
    o["ee_states"] = np.concatenate([ee, np.zeros((T, 3))], 1)
    o["gripper_states"] = np.zeros((T, 2))
    with DemoWriter(path, language=LANGUAGE, env_args=env_args, bddl=BDDL) as w:
        w.add(Demo(name="", actions=actions, obs=o, states=np.zeros((T, 4))))
    return path


@pytest.fixture(scope="module")
def fixture_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("demos")
    render_fixture(root / "two_bowls_task.hdf5")
    return root


def test_bddl_goal_objects() -> None:
    assert bddl_goal_objects(BDDL) == ["akita_black_bowl_2", "cream_cheese_1"]
    assert bddl_goal_objects("(:objects a_1 - a\n c_1 - c)\n(:goal (And (Open c_1_top_region)))") == ["c_1"]


def test_build_two_target_fixture(fixture_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "sup"
    audit = build_supervision(fixture_dir, out, reconstruct="rgbd-fusion", progress=False, candidates="recorded")
    s = audit["summary"]
    assert (s["tasks"], s["bddl_match"], s["bddl_tasks"], s["phase_ok"], s["demos"]) == (1, 1, 1, 1, 1)
    a = audit["tasks"]["two_bowls_task"]
    assert a["phrases"] == ["black bowl", "cream cheese"]
    assert a["instances"] == ["akita_black_bowl_2", "cream_cheese_1"]  # the moved one of two identical bowls
    bowl = a["ranking"][0]["candidates"]
    assert bowl[0]["name"] == "akita_black_bowl_2" and bowl[1]["name"] == "akita_black_bowl_1"
    assert bowl[0]["semantic"] == bowl[1]["semantic"] and bowl[0]["motion"] > bowl[1]["motion"]
    store = SupervisionStore(out)
    tids = store.targets("two_bowls_task")
    assert len(tids) == 2 and store.phase_ok("two_bowls_task", "demo_0")
    m = store.assignment("two_bowls_task", "demo_0")
    assert m[0] == 0 and m[-1] == 1 and m[20] == 0 and m[30] == 1  # switches after the first grasp ends (23)
    assert store.scene_geo("two_bowls_task", "demo_0").shape == (60, 4, 2048)
    assert store.crop_geo("two_bowls_task", "demo_0").dtype == np.float16
    dyn = store.dyn_mask("two_bowls_task", "demo_0")
    assert dyn.shape == (60, 32, 32) and dyn[10].any()
    v = store.views(tids[0])
    assert v["rgb"].shape == (3, 224, 224, 3) and v["mask"].any(axis=(1, 2)).all()
    assert store.tri_latent(tids[0]).shape[0] == 3 and store.geo_canonical(tids[1]).shape == (4, 2048)
    md = (out / "audit.md").read_text()
    assert "akita_black_bowl_2" in md and "phase consistency: 1/1" in md
    assert 0 < a["seconds"] and 0 <= a["oracle_seconds"] and s["seconds_tasks"] == 1  # the one-core time floor
    assert f"max {a['seconds']} s over 1 tasks" in md
    assert (out / "supervision.rrd").stat().st_size > 1000
    # resume: a rerun skips the finished task and rewrites nothing
    before = (out / "assignment" / "two_bowls_task.safetensors").stat().st_mtime_ns
    build_supervision(fixture_dir, out, reconstruct="rgbd-fusion", progress=False, rrd=False, candidates="recorded")
    assert (out / "assignment" / "two_bowls_task.safetensors").stat().st_mtime_ns == before
    # another reconstruction into the same dir is refused, one line
    with pytest.raises(UserError, match="use another --out"):
        build_supervision(fixture_dir, out, reconstruct="sim-mesh", progress=False, candidates="recorded")


def test_assignment_agreement_counts_equal_active_targets(fixture_dir: Path, tmp_path: Path) -> None:
    from mindvla.supervision.oracle import assignment_agreement

    out = tmp_path / "sup"
    build_supervision(fixture_dir, out, reconstruct="rgbd-fusion", progress=False, rrd=False, candidates="recorded")
    store = SupervisionStore(out)
    same = assignment_agreement(store, store)["two_bowls_task"]
    assert same == {"demos": 1, "steps": 60, "agreement": 1.0, "targets": 2, "reference_targets": 2}

    class Late:  # the reference switches to the second target 10 steps later
        def __getattr__(self, name):
            return getattr(store, name)

        def assignment(self, task, demo):
            m = store.assignment(task, demo).copy()
            first = int(np.argmax(m == 1))
            m[first:first + 10] = 0
            return m

    late = assignment_agreement(store, Late())["two_bowls_task"]
    assert late["agreement"] == pytest.approx(50 / 60)


def test_same_geometry_is_encoded_once(fixture_dir: Path, tmp_path: Path) -> None:
    """Two task files with the same scene share the target records (cache by geometry hash)."""
    demos = tmp_path / "demos"
    demos.mkdir()
    for name in ("task_a", "task_b"):
        os.link(fixture_dir / "two_bowls_task.hdf5", demos / f"{name}.hdf5")
    build_supervision(demos, tmp_path / "sup", reconstruct="rgbd-fusion", progress=False, rrd=False,
                      candidates="recorded")
    idx = json.loads((tmp_path / "sup" / "targets.json").read_text())
    assert len(idx["targets"]) == 2
    assert all(t["tasks"] == ["task_a", "task_b"] for t in idx["targets"].values())


def test_missing_key_and_sim_mesh_errors_are_one_line(tmp_path: Path) -> None:
    demos = tmp_path / "demos"
    render_fixture(demos / "noseg.hdf5", size=32, drop_seg=True)
    r = subprocess.run([sys.executable, "-m", "mindvla_cli", "supervise", "build", "--demos", str(demos),
                        "--out", str(tmp_path / "sup"), "--no-rrd", "--candidates", "recorded", "--reconstruct",
                        "sim-mesh"], capture_output=True, text=True)
    assert r.returncode == 1 and r.stderr.count("\n") == 1
    assert "noseg.hdf5" in r.stderr and "agentview_seg" in r.stderr
    assert not (tmp_path / "sup" / "assignment").exists()
    demos2 = tmp_path / "demos2"
    render_fixture(demos2 / "nosuite.hdf5", size=32)
    with pytest.raises(UserError, match="nosuite.hdf5.*suite"):
        build_supervision(demos2, tmp_path / "sup2", reconstruct="sim-mesh", progress=False, rrd=False,
                          candidates="recorded")
    r = subprocess.run([sys.executable, "-m", "mindvla_cli", "supervise", "build", "--demos", str(demos2),
                        "--out", str(tmp_path / "sup3"), "--no-rrd", "--candidates", "rgbd",
                        "--reconstruct", "rgbd-fusion"], capture_output=True, text=True)
    assert r.returncode == 1 and r.stderr.count("\n") == 1  # demonstration-only: the robot's body mask is needed
    assert "nosuite.hdf5" in r.stderr and "agentview_robot_mask" in r.stderr


@pytest.mark.sim
def test_build_recorded_metaworld_demo(tmp_path: Path) -> None:
    from mindvla.demos import record_demos

    demos = tmp_path / "demos"
    record_demos("metaworld_mt10", ["pick-place-v3"], per_task=1, out_dir=demos, with_depth_seg=True,
                 image_size=64, max_attempts=3, progress=False)
    with DemoFile(demos / "pick-place-v3.hdf5") as f:
        assert "agentview_seg" in f.keys("demo_0")
    audit = build_supervision(demos, tmp_path / "sup", reconstruct="sim-mesh", progress=False, rrd=False,
                              candidates="recorded")
    a = audit["tasks"]["pick-place-v3"]
    assert a["phrases"] == ["puck"] and a["instances"] == ["obj"]
    assert audit["summary"]["phase_ok"] == 1
    store = SupervisionStore(tmp_path / "sup")
    tid = store.targets("pick-place-v3")[0]
    assert store.index["targets"][tid]["method"] == "sim-mesh" and store.index["targets"][tid]["faces"] > 10
    # the SAM 3 backend path (as for official LIBERO files): candidates from a segmenter, the mesh from the
    # rebuilt scene's instance that matches the phrase; same geometry -> same target id
    from mindvla.teachers.registry import load_teachers

    with DemoFile(demos / "pick-place-v3.hdf5") as f:
        rgb, seg = f.data["demo_0/obs/agentview_rgb"][:], f.data["demo_0/obs/agentview_seg"][:]
    ts = load_teachers()
    ts.sam3 = _FrameOracle(rgb, seg, instance=33)
    audit = build_supervision(demos, tmp_path / "sup_sam3", teachers=ts, reconstruct="sim-mesh", progress=False,
                              rrd=False, candidates="recorded")
    assert ts.sam3.calls > 0 and audit["summary"]["phase_ok"] == 1
    assert SupervisionStore(tmp_path / "sup_sam3").targets("pick-place-v3") == [tid]


@pytest.mark.sim
def test_a_task_without_a_target_phrase_looks_for_no_candidates(tmp_path: Path, monkeypatch) -> None:
    from mindvla.demos import record_demos
    from mindvla.supervision import candidates as cand_mod

    demos = tmp_path / "demos"
    record_demos("metaworld_mt10", ["reach-v3"], per_task=1, out_dir=demos, with_depth_seg=True, image_size=32,
                 max_attempts=3, progress=False)

    def no(*a, **k):
        raise AssertionError("candidates tracked for a task with no target")

    monkeypatch.setattr(cand_mod, "rgbd_candidates", no)
    audit = build_supervision(demos, tmp_path / "sup", progress=False, rrd=False, candidates="rgbd",
                              reconstruct="rgbd-fusion")
    a = audit["tasks"]["reach-v3"]
    assert a["phrases"] == [] and a["instances"] == []
    assert SupervisionStore(tmp_path / "sup").targets("reach-v3") == []


class _FrameOracle:
    """A segmenter with SAM 3's interface that answers from the demo's recorded segmentation."""

    def __init__(self, rgb: np.ndarray, seg: np.ndarray, instance: int):
        self.index = {rgb[t].tobytes(): t for t in range(len(rgb))}
        self.seg, self.instance, self.calls = seg, instance, 0

    def segment(self, frame, prompts, threshold):
        self.calls += 1
        m = self.seg[self.index[np.ascontiguousarray(frame).tobytes()]] == self.instance
        return [(m, 0.5, prompts[0])] if m.any() else []


@pytest.mark.sim
@pytest.mark.parametrize("suite,task,n_targets", [
    ("libero_object", "pick_up_the_alphabet_soup_and_place_it_in_the_basket", 1),
    ("libero_10", "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket", 2)])
def test_build_recorded_libero_demo(tmp_path: Path, suite: str, task: str, n_targets: int) -> None:
    os.environ.setdefault("LIBERO_CONFIG_PATH", str(tmp_path / "libero_config"))
    from mindvla.demos import record_demos

    demos = tmp_path / "demos"
    given = Path(os.environ.get("MINDVLA_TEST_DEMOS", "/nonexistent")) / suite / f"{task}.hdf5"
    if given.exists():
        demos.mkdir()
        os.symlink(given, demos / given.name)
    else:
        record_demos(suite, [task], per_task=1, out_dir=demos, with_depth_seg=True, image_size=64, max_attempts=2,
                     progress=False)
    audit = build_supervision(demos, tmp_path / "sup", reconstruct="sim-mesh", progress=False, rrd=False,
                              candidates="recorded")
    a = audit["tasks"][task]
    assert len(a["instances"]) == n_targets and a["goal_match"] is True
    assert audit["summary"]["phase_ok"] == 1


@pytest.mark.sim
def test_build_from_the_demonstration_alone_on_libero_goal(tmp_path: Path) -> None:
    """Candidates from depth, calibration and the robot's own body; the simulator's masks only audit them:
    the bowl the demo carries is chosen (IoU >= 0.5) and the audit says how it was found."""
    os.environ.setdefault("LIBERO_CONFIG_PATH", str(tmp_path / "libero_config"))
    from mindvla.demos import record_demos

    task = "put_the_bowl_on_the_plate"
    record_demos("libero_goal", [task], per_task=1, out_dir=tmp_path / "demos", with_depth_seg=True,
                 image_size=64, max_attempts=2, progress=False)
    audit = build_supervision(tmp_path / "demos", tmp_path / "sup", progress=False, rrd=False)  # the defaults
    a = audit["tasks"][task]
    assert audit["summary"]["reconstruct"] == "rgbd-fusion"
    assert a["goal_match"] is None  # unnamed candidates are not compared by name
    assert a["oracle_targets"] == 1 and a["oracle_targets_ok"] == 1 and a["oracle_iou_median"] >= 0.5
    assert "no simulator labels" in audit["summary"]["candidates"]
    mm, against, acc, comp = a["oracle_chamfer_mm"][0]  # the fused bowl against the simulator's bowl mesh
    assert against == "akita_black_bowl_1" and 0 < mm < 40 and audit["summary"]["oracle_chamfer_targets"] == 1
    assert mm == pytest.approx((acc + comp) / 2, abs=0.1) and audit["summary"]["oracle_accuracy_median_mm"] == acc
    assert "Chamfer" in (tmp_path / "sup" / "audit.md").read_text()
    from mindvla.formats.hdf5 import DemoFile
    from mindvla.supervision.oracle import contact_phases
    from mindvla.supervision.reconstruct import SceneModels

    scenes = SceneModels()
    with DemoFile(tmp_path / "demos" / f"{task}.hdf5") as f:  # the simulator's contacts, replayed from the states
        touch = contact_phases(scenes, f, "demo_0", [["akita_black_bowl_1"]])
        T = len(f.data["demo_0"]["actions"])
    scenes.close()
    assert touch is not None and len(touch) == T and touch[0] == -1 and 20 < (touch == 0).sum() < T
    from mindvla.supervision.build import choice_table

    md, res = choice_table(tmp_path / "demos")  # the target choice alone agrees with the full build's oracle
    assert res[task]["against"] == [["akita_black_bowl_1"]] and "| **all** | | | **1/1** |" in md
    assert res[task]["demos"]["demo_0"][0][0] == pytest.approx(a["oracle_iou_median"])
    with pytest.raises(BuildError, match="candidates"):  # a resume must not mix candidate sources
        build_supervision(tmp_path / "demos", tmp_path / "sup", reconstruct="rgbd-fusion", progress=False,
                          rrd=False, candidates="recorded")
