"""Run directories: atomic writes, checkpoints, metrics.csv, provenance."""

import json

import pytest
import torch

from mindvla import runs


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path):
    p = tmp_path / "a" / "x.json"
    runs.atomic_write_json(p, {"a": 1})
    runs.atomic_write_json(p, {"a": 2})
    assert json.loads(p.read_text()) == {"a": 2}
    assert [q.name for q in p.parent.iterdir()] == ["x.json"]


def test_atomic_path_failure_keeps_the_old_file(tmp_path):
    p = tmp_path / "x.txt"
    p.write_text("old")
    with pytest.raises(RuntimeError), runs.atomic_path(p) as tmp:
        tmp.write_text("half")
        raise RuntimeError("boom")
    assert p.read_text() == "old" and [q.name for q in tmp_path.iterdir()] == ["x.txt"]


def test_atomic_path_replaces_a_directory(tmp_path):
    d = tmp_path / "ckpt"
    for text in ("one", "two"):
        with runs.atomic_path(d) as tmp:
            tmp.mkdir()
            (tmp / "f").write_text(text)
    assert (d / "f").read_text() == "two" and [q.name for q in tmp_path.iterdir()] == ["ckpt"]


def test_checkpoint_round_trip(tmp_path):
    g = torch.Generator().manual_seed(0)
    tensors = {"w": torch.randn(3, 4, generator=g), "b": torch.arange(5)}
    optim = {"state/0/exp_avg": torch.randn(3, generator=g), "state/0/step": torch.tensor(3.0),
             "rng/torch_cpu": torch.get_rng_state()}
    assert runs.latest_checkpoint(tmp_path) is None
    runs.save_checkpoint(tmp_path, 5, tensors, {"scheduler": {"last_epoch": 5}}, optim)
    path = runs.save_checkpoint(tmp_path, 10, tensors, {"scheduler": {"last_epoch": 10}}, optim)
    assert runs.latest_checkpoint(tmp_path) == path and path.name == "step_10"
    t2, state, o2 = runs.load_checkpoint(path, with_optim=True)
    assert state["step"] == 10 and state["scheduler"] == {"last_epoch": 10}
    assert all(torch.equal(tensors[k], t2[k]) for k in tensors)
    assert all(torch.equal(optim[k], o2[k]) for k in optim)


def test_corrupt_checkpoints_are_one_line_errors(tmp_path):
    path = runs.save_checkpoint(tmp_path, 1, {"w": torch.ones(64, 64)}, {})
    data = (path / "model.safetensors").read_bytes()
    (path / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(runs.RunError, match="corrupt checkpoint") as e:
        runs.load_checkpoint(path)
    assert "\n" not in str(e.value)
    with pytest.raises(runs.RunError, match="missing optimizer state"):
        runs.load_checkpoint(runs.save_checkpoint(tmp_path, 2, {"w": torch.ones(2)}, {}), with_optim=True)
    (tmp_path / "last").write_text("step_99\n")
    with pytest.raises(runs.RunError, match="not a checkpoint directory"):
        runs.latest_checkpoint(tmp_path)
    with pytest.raises(runs.RunError, match="missing checkpoint weights"):
        runs.load_checkpoint(tmp_path / "nothing")


def test_metrics_writer_appends_and_truncates(tmp_path):
    m = runs.MetricsWriter(tmp_path / "metrics.csv")
    for s in range(1, 6):
        m.write({"step": s, "loss": 1.0 / s})
    m.truncate_after(3)
    m2 = runs.MetricsWriter(tmp_path / "metrics.csv")
    m2.write({"step": 4, "loss": 9.0, "ignored": 1})
    lines = (tmp_path / "metrics.csv").read_text().splitlines()
    assert lines[0] == "step,loss" and [ln.split(",")[0] for ln in lines[1:]] == ["1", "2", "3", "4"]
    assert lines[-1] == "4,9.0"


def test_provenance_records_versions_and_seed():
    p = runs.provenance(seed=3, teachers={"vae": "x"})
    assert p["seed"] == 3 and p["teachers"] == {"vae": "x"} and p["versions"]["torch"]
    assert {"git_sha", "host", "started", "python"} <= set(p)


def test_pool_processes_exit_when_their_parent_is_killed(tmp_path):
    """A killed command must not leave its pool processes running (spawn_pool: exit_with_parent)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    pid_file = tmp_path / "child.pid"
    script = f"""
import os, time
from mindvla.runs import spawn_pool

def job(path):
    open(path, "w").write(str(os.getpid()))
    time.sleep(60)

if __name__ == "__main__":
    with spawn_pool(1) as pool:
        pool.submit(job, {str(pid_file)!r}).result()
"""
    (tmp_path / "pool.py").write_text(script)  # spawn re-imports __main__, so a file, not -c
    parent = subprocess.Popen([sys.executable, str(tmp_path / "pool.py")])
    try:
        deadline = time.time() + 60
        while not (pid_file.exists() and pid_file.read_text()) and time.time() < deadline:
            time.sleep(0.1)
        child = int(pid_file.read_text())
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.time() + 10
        alive = True
        while alive and time.time() < deadline:
            try:
                os.kill(child, 0)
                time.sleep(0.1)
            except ProcessLookupError:
                alive = False
        assert not alive, "the pool process outlived its killed parent"
    finally:
        parent.kill()
