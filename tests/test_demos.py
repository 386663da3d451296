"""Recording driver and ``mindvla demos``: HDF5 read back, resumability, table mode, CLI errors."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from mindvla.demos import record_demos, task_path
from mindvla.errors import UsageError
from mindvla.formats.hdf5 import DemoFile

pytestmark = pytest.mark.sim
TASK = "drawer-close-v3"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    report = record_demos("metaworld_mt10", TASK, per_task=2, out_dir=out, seed=0, image_size=48,
                          with_depth_seg=True, progress=False)
    return out, report


def test_demo_file_reads_back(recorded):
    out, report = recorded
    row = report.rows[0]
    assert row.task == TASK and row.kept == 2 and row.successes >= 2 and row.attempts >= 2
    path = task_path(out, TASK)
    with DemoFile(path) as f:
        assert f.language == "close the drawer"
        assert f.demo_names() == ["demo_0", "demo_1"]
        args = f.env_args
        assert args["suite"] == "metaworld_mt10" and args["task"] == TASK and args["image_size"] == 48
        assert np.asarray(args["camera_K"]).shape == (3, 3) and np.asarray(args["camera_T_world"]).shape == (4, 4)
        assert "drawer" in args["instance_names"].values()
        demos = list(f)
    for d in demos:
        T = len(d)
        assert 10 < T < 500 and d.actions.shape == (T, 4) and np.abs(d.actions).max() <= 1
        assert d.obs["agentview_rgb"].shape == (T, 48, 48, 3) and d.obs["agentview_rgb"].dtype == np.uint8
        assert d.obs["eye_in_hand_rgb"].shape == (T, 48, 48, 3)
        assert d.obs["agentview_depth"].shape == (T, 48, 48) and d.obs["agentview_seg"].shape == (T, 48, 48)
        assert d.state_vector().shape == (T, 4)
        assert d.extra["object_poses/drawer_link"].shape == (T, 7)
        assert d.rewards[-1] == 1 and d.dones[-1] == 1 and d.rewards[:-1].sum() == 0
        assert d.states.shape[0] == T
    # demos differ (different init states, seeded noise)
    n = min(len(demos[0]), len(demos[1]))
    assert not np.allclose(demos[0].actions[:n], demos[1].actions[:n])
    assert not np.allclose(demos[0].extra["object_poses/drawer"][0], demos[1].extra["object_poses/drawer"][0])
    assert demos[0].attrs["init_index"] != demos[1].attrs["init_index"]
    # provenance: the demo stream, never an evaluation init state
    from mindvla.sims import init_fingerprints

    evaluation = init_fingerprints("metaworld_mt10", TASK, list(range(50)))
    for d in demos:
        assert d.attrs["init_stream"] == "demo" and d.attrs["init_stream_seed"] == 0 and "init_state" not in d.attrs
        fp = np.asarray(d.attrs["init_fingerprint"])
        # drawer-close draws one coordinate, so a fresh placement can be near an evaluation one, never equal
        assert np.abs(evaluation - fp[None]).max(1).min() > 1e-5
    cams = {"agentview": "corner2", "eye_in_hand": "behindGripper"}
    assert args["render"] == {"image_size": 48, "camera_names": cams, "agentview_fovy": 30.0, "meshes": "lod-500"}
    # report table written, no temporary files left
    md = (out / "experts.md").read_text()
    assert f"| {TASK} | {row.attempts} | {row.successes} |" in md
    assert (out / "experts.csv").read_text().startswith("suite,task,attempts")
    assert not [p for p in os.listdir(out) if p.startswith(".")]


def test_second_run_skips_finished_task(recorded):
    out, _ = recorded
    path = task_path(out, TASK)
    mtime = path.stat().st_mtime_ns
    report = record_demos("metaworld_mt10", TASK, per_task=2, out_dir=out, image_size=48, with_depth_seg=True,
                          progress=False)
    assert report.rows[0].skipped and report.rows[0].kept == 2
    assert report.rows[0].seconds > 0  # the recording's own time, read back from the file
    assert path.stat().st_mtime_ns == mtime
    with pytest.raises(UsageError, match="image_size=48"):  # same dir, other settings: refused
        record_demos("metaworld_mt10", TASK, per_task=2, out_dir=out, image_size=64, with_depth_seg=True,
                     progress=False)
    assert path.stat().st_mtime_ns == mtime


def test_larger_per_task_extends_the_file_along_the_same_stream(recorded, tmp_path):
    out, first = recorded
    ext = tmp_path / "ext"
    ext.mkdir()
    (ext / f"{TASK}.hdf5").write_bytes(task_path(out, TASK).read_bytes())
    report = record_demos("metaworld_mt10", TASK, per_task=3, out_dir=ext, seed=0, image_size=48,
                          with_depth_seg=True, progress=False)
    fresh = record_demos("metaworld_mt10", TASK, per_task=3, out_dir=tmp_path / "fresh", seed=0, image_size=48,
                         with_depth_seg=True, progress=False)
    row, want = report.rows[0], fresh.rows[0]
    assert not row.skipped and row.kept == 3
    assert (row.attempts, row.successes) == (want.attempts, want.successes)
    assert row.attempts > first.rows[0].attempts
    with DemoFile(task_path(ext, TASK)) as a, DemoFile(task_path(tmp_path / "fresh", TASK)) as b:
        assert a.demo_names() == b.demo_names() == ["demo_0", "demo_1", "demo_2"]
        for d, e in zip(a, b, strict=True):  # the same demos as one recording of three
            assert d.attrs["init_index"] == e.attrs["init_index"]
            np.testing.assert_array_equal(d.actions, e.actions)
        assert a.attrs["mindvla_attempts"] == row.attempts and a.attrs["mindvla_per_task"] == 3
    assert not [p for p in os.listdir(ext) if p.startswith(".")]
    with pytest.raises(UsageError, match="--seed 0"):  # another stream cannot extend it
        record_demos("metaworld_mt10", TASK, per_task=4, out_dir=ext, seed=1, image_size=48, with_depth_seg=True,
                     progress=False)


def test_table_mode_writes_no_files(tmp_path):
    report = record_demos("metaworld_mt10", "reach-v3", per_task=2, out_dir=tmp_path, cameras=False,
                          progress=False)
    row = report.rows[0]
    assert row.attempts == 2 and row.kept == row.successes
    assert not list(tmp_path.glob("*.hdf5")) and (tmp_path / "experts.md").exists()


def test_each_task_can_have_its_own_demo_count(tmp_path):
    counts = {"reach-v3": 3, "drawer-close-v3": 1}
    report = record_demos("metaworld_mt10", list(counts), per_task=counts, out_dir=tmp_path, cameras=False,
                          progress=False)
    assert {r.task: r.attempts for r in report.rows} == counts
    for bad, match in (({"reach-v3": 3}, "no count for drawer-close-v3"), ({**counts, "window-close-v3": 2},
                       "not recorded here: window-close-v3"), ({**counts, "reach-v3": 0}, "at least 1")):
        with pytest.raises(UsageError, match=match):
            record_demos("metaworld_mt10", list(counts), per_task=bad, out_dir=tmp_path / "x", cameras=False,
                         progress=False)


def _cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mindvla_cli", "demos", *args], capture_output=True, text=True,
                          timeout=300, env={**os.environ, **(env or {})})


def test_cli_unknown_suite_and_task_exit_2(tmp_path):
    r = _cli("--suite", "no_such_suite", "--per-task", "1", "--out", str(tmp_path))
    assert r.returncode == 2 and "metaworld_mt10" in r.stderr and "libero_object" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = _cli("--suite", "metaworld_mt10", "--tasks", "0,fly-v3", "--per-task", "1", "--out", str(tmp_path))
    assert r.returncode == 2 and "drawer-close-v3" in r.stderr and "fly-v3" in r.stderr
    assert not list(tmp_path.iterdir())


def test_cli_names_mujoco_gl_when_no_backend_works(tmp_path):
    env = {"MUJOCO_GL": "glfw", "DISPLAY": "", "WAYLAND_DISPLAY": ""}
    r = _cli("--suite", "metaworld_mt10", "--tasks", "reach-v3", "--per-task", "1", "--out", str(tmp_path),
             env=env)
    assert r.returncode == 1 and "MUJOCO_GL" in r.stderr
    assert not list(tmp_path.glob("*.hdf5"))


def test_interrupted_task_leaves_no_file(tmp_path, monkeypatch):
    import mindvla.demos as demos

    real, calls = demos.run_episode, []

    def flaky(*a, **k):  # a short "successful" first episode (opens the writer), then an interrupt
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        _, steps, arrays, info = real(*a, **dict(k, max_steps=3))
        return True, steps, arrays, info

    monkeypatch.setattr(demos, "run_episode", flaky)
    (tmp_path / f".{TASK}.hdf5.999.tmp").write_bytes(b"stale")
    with pytest.raises(KeyboardInterrupt):
        demos.record_task("metaworld_mt10", TASK, per_task=2, out_dir=tmp_path, image_size=32, progress=False)
    assert list(tmp_path.iterdir()) == []  # neither a final file nor temporaries


def test_episode_records_the_experts_label_and_executes_its_action():
    from mindvla.demos import run_episode

    class Line:  # a 1-D world: the state moves by the executed action
        max_steps = 10

        def reset_fresh(self, index, stream_seed=0, seed=0):
            self.x, self.executed = 0.0, []
            return {"ee_states": np.array([self.x])}

        def fingerprint(self):
            return np.array([self.x])

        def step(self, a):
            self.executed.append(float(a[0]))
            self.x += float(a[0])
            return {"ee_states": np.array([self.x])}, 0.0, self.x >= 3.0, {}

    class Noisy:
        def reset(self, obs, seed=None):
            pass

        def act(self, obs):
            self.label = np.array([1.0], np.float32)
            return np.array([1.5], np.float32)  # what is executed

    env = Line()
    ok, steps, arrays, _ = run_episode(env, Noisy(), 0, 0, record=True)
    assert ok and steps == 2 and env.executed == [1.5, 1.5]
    assert arrays["actions"].tolist() == [[1.0], [1.0]]  # the labels, not the executed actions


def test_a_file_from_another_demo_stream_version_is_refused(tmp_path):
    """LIBERO files recorded before fresh placements perturbed the arm hold another stream: never extended."""
    from mindvla.demos import _previous
    from mindvla.formats.hdf5 import Demo, DemoWriter

    path = tmp_path / "t.hdf5"
    with DemoWriter(path, language="x", env_args={"suite": "libero_goal", "task": "t", "image_size": 64}) as w:
        w.add(Demo(name="", actions=np.zeros((3, 7)), obs={"ee_states": np.zeros((3, 3))}))
    with pytest.raises(UsageError, match="arm_init_noise=0.0"):
        _previous(path, {"image_size": 64, "arm_init_noise": 0.02})
    assert _previous(path, {"image_size": 64})["n"] == 1


def test_continuation_attempts_are_drawn_per_attempt_and_refused_outside_the_chains_scene(tmp_path):
    from mindvla.demos import prelude_task
    from mindvla.sims.chains import predecessors

    task = "turn_on_the_stove"
    draws = [prelude_task(task, 0, a, 0.5) for a in range(200)]
    assert draws == [prelude_task(task, 0, a, 0.5) for a in range(200)]  # a function of (stream, task, attempt)
    assert 70 < sum(d is not None for d in draws) < 130 and {d for d in draws if d} <= set(predecessors(task))
    assert all(prelude_task(task, 0, a, 0.0) is None for a in range(50))
    assert all(prelude_task(task, 0, a, 1.0) is not None for a in range(50))
    with pytest.raises(UsageError, match="libero_goal"):
        record_demos("metaworld_mt10", TASK, per_task=1, out_dir=tmp_path, continuations=0.5)


@pytest.mark.slow
def test_a_continuation_demo_starts_where_its_prelude_left_the_scene(tmp_path):
    """LIBERO-Goal, every attempt a continuation: the recorded demo starts after another task's expert reached
    its goal (not from the fresh placement the held-out check names), and the file says which."""
    pytest.importorskip("libero.libero")
    from mindvla.demos import prelude_task
    from mindvla.sims.chains import goal_of
    from mindvla.sims.libero import LiberoEnv

    task = "turn_on_the_stove"
    report = record_demos("libero_goal", task, per_task=1, out_dir=tmp_path, image_size=32, continuations=1.0,
                          max_attempts=3, progress=False)
    assert report.rows[0].kept == 1
    with DemoFile(task_path(tmp_path, task)) as f:
        name = f.demo_names()[0]
        attrs = dict(f.data[name].attrs)
        first_state = np.asarray(f.require(name, "states")[0])
        assert f.env_args["continuations"] == 1.0
    assert attrs["prelude"] == prelude_task(task, 0, int(attrs["init_index"]), 1.0)
    assert 0 < attrs["prelude_steps"] <= 360
    env = LiberoEnv("libero_goal", task, cameras=False)
    try:
        env.set_state(first_state)
        assert env.check_predicates(goal_of(attrs["prelude"]))  # the prelude's goal holds where the demo starts
        assert not env.check_predicates(goal_of(task))
        fresh = env.reset_fresh(int(attrs["init_index"]), stream_seed=0, seed=int(attrs["seed"]))
        assert not np.allclose(env.fingerprint(), first_state[1:]) and fresh is not None
        assert np.allclose(env.fingerprint(), attrs["init_fingerprint"])  # the fresh placement, for the check
    finally:
        env.close()


def test_a_demo_replays_from_its_states_and_its_scene_layout(recorded):
    """A reset moves the drawer's box by the model, not a joint: the flat states alone put it where the rebuilt
    env's last reset did; with the demo's ``scene_layout`` the replay renders the recorded depth."""
    import json

    from mindvla.sims import make_env
    from mindvla.sims.replay import layout_source, load_state, recorded_layout

    out, _ = recorded
    with DemoFile(task_path(out, TASK)) as f:
        demos = list(f)
    layouts = [json.loads(d.attrs["scene_layout"]) for d in demos]
    assert not np.allclose(layouts[0]["drawer"], layouts[1]["drawer"])
    d, k = demos[1], 5
    env = make_env("metaworld_mt10", TASK, image_size=48, cameras=False, depth_seg=True)
    env.reset_fresh(int(demos[0].attrs["init_index"]))  # the scene laid out as the other demo's
    load_state(env, d.states[k])
    without = np.abs(env.observe()["agentview_depth"] - d.obs["agentview_depth"][k]).max()
    load_state(env, d.states[k], recorded_layout(d.attrs, env))
    assert np.abs(env.observe()["agentview_depth"] - d.obs["agentview_depth"][k]).max() < 1e-4 < without
    older = {a: v for a, v in d.attrs.items() if a != "scene_layout"}  # recorded before the attribute existed
    assert layout_source(older) == "fresh placement"
    redrawn = recorded_layout(older, env)
    assert all(np.allclose(redrawn[n], p) for n, p in layouts[1].items())
    env.close()


def test_add_depth_on_a_recorded_file_renders_what_was_recorded(recorded, tmp_path):
    """``mindvla demos add-depth`` on a file this tool recorded: same depth and masks, the file's own attributes
    kept, its scene layout used."""
    from mindvla.sims.rgbd import add_depth

    out, _ = recorded
    rows = add_depth(out, tmp_path / "rgbd", progress=False, wrist=True)
    assert rows[0]["rgb_check"]["mean_abs_diff"] < 0.01 and rows[0]["rgb_check"]["layout"] == {"scene_layout": 2}
    with DemoFile(task_path(out, TASK)) as a, DemoFile(tmp_path / "rgbd" / f"{TASK}.hdf5") as b:
        assert b.attrs["mindvla_attempts"] == a.attrs["mindvla_attempts"]
        for name in a.demo_names():
            x, y = a.read(name), b.read(name)
            assert np.abs(x.obs["agentview_depth"] - y.obs["agentview_depth"]).max() < 1e-4
            assert np.array_equal(x.obs["agentview_seg"], y.obs["agentview_seg"])
            assert y.obs["eye_in_hand_depth"].shape == x.obs["agentview_depth"].shape
            assert y.attrs["init_index"] == x.attrs["init_index"]
