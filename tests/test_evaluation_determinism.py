"""Per-episode randomness with a trained diffusion policy: an episode's outcome and executed actions are a
function of its plan entry alone (worker count, shards and a killed-and-resumed run give identical lines),
and evaluation refuses init states the run trained on and images of another size."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mindvla.config import make_config
from mindvla.demos import record_demos
from mindvla.errors import UsageError
from mindvla.evaluation import protocols as P
from mindvla.evaluation.heldout import HeldOutError, check_held_out
from mindvla.evaluation.rollout import read_episodes, run_plan
from mindvla.policies.learned import load_policy
from mindvla.train import train

pytestmark = pytest.mark.sim

SUITE = "metaworld_mt10"
TASKS = ["drawer-close-v3", "button-press-topdown-v3"]
SIZE = 32  # = model.image_size of the test model
KEYS = ("key", "success", "steps", "seed", "actions_sha256")


def _plan() -> list[dict]:
    return P.build_plan(SUITE, tasks=TASKS, rollouts_per_task=3, max_steps=12)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny diffusion policy trained for a few steps on real metaworld demos of the demo stream."""
    root = tmp_path_factory.mktemp("determinism")
    demos = root / "demos"
    record_demos(SUITE, TASKS, per_task=2, out_dir=demos, image_size=SIZE, progress=False)
    cfg = make_config("test", "A0", ["train.steps=6", "train.checkpoint_every=6"])
    run = root / "run"
    train(cfg, demos, run)
    return run


def _lines(out: Path) -> list[tuple]:
    return [tuple(r[k] for k in KEYS) for r in read_episodes(out)]


def _eval(run: Path, out: Path, **kw) -> list[tuple]:
    plan = _plan()
    entries = P.shard(plan, *kw.pop("shard", (0, 1)))
    run_plan(load_policy(run), SUITE, entries, out, plan_hash=P.plan_hash(plan), full_plan=plan, progress=False,
             **kw)
    return _lines(out)


def test_episodes_do_not_depend_on_worker_layout(trained: Path, tmp_path: Path) -> None:
    one = _eval(trained, tmp_path / "w1", workers=1)
    assert len(one) == 6 and len({line[4] for line in one}) == 6  # six different action sequences
    assert _eval(trained, tmp_path / "w4", workers=4) == one
    _eval(trained, tmp_path / "sh", workers=1, shard=(0, 2))
    _eval(trained, tmp_path / "sh", workers=2, shard=(1, 2))
    merged = {line[0]: line for line in _lines(tmp_path / "sh")}
    assert [merged[line[0]] for line in one] == one
    # a killed evaluation, resumed with another worker count
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "mindvla_cli", "eval", "--run", str(trained), "--suite", SUITE, "--tasks", *TASKS,
           "--rollouts-per-task", "3", "--max-steps", "12", "--workers", "1", "--no-progress", "--out", str(out)]
    proc = subprocess.Popen(cmd, env=dict(os.environ, PYTHONUNBUFFERED="1"), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None:
        if (out / "episodes.jsonl").exists() and (out / "episodes.jsonl").read_text().count("\n") >= 2:
            break
        time.sleep(0.05)
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert 1 <= len(read_episodes(out)) <= 6
    done = subprocess.run([*cmd[:-5], "--workers", "3", "--no-progress", "--out", str(out)], capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert _lines(out) == one
    held = json.loads((out / "heldout.json").read_text())
    assert held["demos_checked"] == 4 and held["overlaps"] == 0 and held["plan_starts"] == 6


def test_eval_refuses_other_image_size(trained: Path, tmp_path: Path) -> None:
    with pytest.raises(UsageError, match=f"trained on {SIZE}x{SIZE}.*--image-size 64"):
        _eval(trained, tmp_path / "e", workers=0, image_size=64)
    done = subprocess.run([sys.executable, "-m", "mindvla_cli", "eval", "--run", str(trained), "--suite", SUITE,
                           "--tasks", TASKS[0], "--rollouts-per-task", "1", "--image-size", "128",
                           "--out", str(tmp_path / "cli")], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert f"trained on {SIZE}x{SIZE}" in done.stderr and len(done.stderr.strip().splitlines()) == 1


def test_eval_refuses_a_training_init_state(trained: Path) -> None:
    """Demos recorded on evaluation init states (as mindvla did before the demo stream) are refused."""
    import h5py

    from mindvla.evaluation.heldout import demo_files
    from mindvla.sims import init_fingerprints

    path = demo_files(trained)[0]
    task = path.stem
    copy = path.with_name("copy.hdf5")
    copy.write_bytes(path.read_bytes())
    with h5py.File(copy, "r+") as f:
        f["data/demo_1"].attrs["init_fingerprint"] = init_fingerprints(SUITE, task, [2])[0]
    meta = json.loads((trained / "meta.json").read_text())
    original = dict(meta)
    meta["demo_files"] = [str(copy)]
    (trained / "meta.json").write_text(json.dumps(meta))
    try:
        plan = [e for e in _plan() if e["task"] == task]
        with pytest.raises(HeldOutError, match=rf"data/demo_1 starts on {SUITE}/{task} init state 2"):
            check_held_out(trained, plan)
        assert check_held_out(trained, plan, allow=True)["overlaps"] == 1
        assert check_held_out(trained, [e for e in plan if e["init_state"] != 2])["overlaps"] == 0
    finally:
        (trained / "meta.json").write_text(json.dumps(original))
        copy.unlink()


def test_held_out_check_outlives_the_demos(trained: Path, tmp_path: Path) -> None:
    """Training copies the demos' first states into the run: with the demo files gone (a shipped checkpoint)
    the check still compares them, and still refuses a plan that starts where a demo started."""
    import shutil

    import h5py

    from mindvla.evaluation.heldout import STARTS, demo_files, write_demo_starts
    from mindvla.sims import init_fingerprints

    assert (trained / STARTS).exists()
    n = check_held_out(trained, _plan())["demos_checked"]
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    meta = json.loads((run / "meta.json").read_text())
    meta["demo_files"] = [str(tmp_path / "gone" / Path(f).name) for f in meta["demo_files"]]
    (run / "meta.json").write_text(json.dumps(meta))
    kept = check_held_out(run, _plan())
    assert kept["demos_checked"] == n > 0 and kept["source"] == STARTS and kept["overlaps"] == 0

    path = demo_files(trained)[0]
    copy = tmp_path / path.name
    copy.write_bytes(path.read_bytes())
    with h5py.File(copy, "r+") as f:
        f["data/demo_1"].attrs["init_fingerprint"] = init_fingerprints(SUITE, path.stem, [2])[0]
    write_demo_starts(run, [copy])
    copy.unlink()
    with pytest.raises(HeldOutError, match=rf"data/demo_1 starts on {SUITE}/{path.stem} init state 2"):
        check_held_out(run, [e for e in _plan() if e["task"] == path.stem])


def test_validation_stream_is_neither_benchmark_nor_demo(trained: Path, tmp_path: Path) -> None:
    """--init-stream validation: fresh placements disjoint from the benchmark's and the demos' starts; the
    scripted expert solves them through the harness."""
    import numpy as np

    from mindvla.evaluation.heldout import _demo_fingerprints, demo_files
    from mindvla.policies import ExpertPolicy
    from mindvla.sims import init_fingerprints

    plan = P.build_plan(SUITE, tasks=TASKS[:1], rollouts_per_task=3, init_stream="validation")
    assert all(e["init_stream"] == "validation" for e in plan) and [e["init_state"] for e in plan] == [0, 1, 2]
    assert P.plan_hash(plan) != P.plan_hash(P.build_plan(SUITE, tasks=TASKS[:1], rollouts_per_task=3))
    val = init_fingerprints(SUITE, TASKS[0], [0, 1, 2], P.VALIDATION_STREAM)
    bench = init_fingerprints(SUITE, TASKS[0], list(range(50)))
    demos = np.stack([fp for f in demo_files(trained) for _, fp, _ in _demo_fingerprints(f)
                      if f.stem == TASKS[0]])
    for other in (bench, demos):
        assert np.abs(val[:, None] - other[None]).max(-1).min() > 1e-6
    assert check_held_out(trained, plan)["overlaps"] == 0
    recs = run_plan(ExpertPolicy(), SUITE, plan, tmp_path / "v", plan_hash=P.plan_hash(plan), workers=0,
                    progress=False)
    assert all(r["success"] for r in recs) and {r["init_stream"] for r in recs} == {"validation"}


def test_skipping_unread_frames_changes_no_episode(tmp_path: Path) -> None:
    """With a one-step history the policy reads one frame per action chunk; the harness renders only those,
    and every episode (outcome, steps, executed actions) is the one it is with every frame rendered."""
    from mindvla.sims import make_env

    demos = tmp_path / "demos"
    record_demos(SUITE, TASKS, per_task=1, out_dir=demos, image_size=SIZE, progress=False)
    run = tmp_path / "run"
    train(make_config("test", "A0", ["model.history=1", "train.steps=2"]), demos, run)
    rendered: list[bool] = []

    class Counting:
        def __init__(self, env):
            self.env = env

        def __getattr__(self, name):
            return getattr(self.env, name)

        def __setattr__(self, name, value):
            if name == "env":
                object.__setattr__(self, name, value)
            else:
                setattr(self.env, name, value)

        def step(self, action):
            rendered.append(bool(self.env.cameras))
            return self.env.step(action)

    def factory(suite, task, **kw):
        return Counting(make_env(suite, task, **kw))

    plan = _plan()
    lines = {}
    for skip in (False, True):
        rendered.clear()
        run_plan(load_policy(run), SUITE, plan, tmp_path / f"skip{skip}", plan_hash=P.plan_hash(plan),
                 workers=0, progress=False, env_factory=factory, skip_unread_frames=skip)
        lines[skip] = (_lines(tmp_path / f"skip{skip}"), sum(rendered), len(rendered))
    (full, n_full, steps_full), (skipped, n_skip, steps_skip) = lines[False], lines[True]
    assert skipped == full and steps_skip == steps_full and n_full == steps_full
    chunk = load_policy(run).model.action_head.chunk
    assert n_skip <= steps_skip // chunk + 2 * len(plan)  # about one render per chunk
