"""Open-loop action fit: per-task MSE against the demo chunk next to that dimension's variance."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mindvla.config import make_config
from mindvla.evaluation.openloop import format_fit, main, open_loop_fit
from mindvla.formats.hdf5 import DemoFile
from mindvla.model.vla import MindVLA
from mindvla.train import train


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, demo_dir):
    run = tmp_path_factory.mktemp("openloop") / "run"
    train(make_config("test", "A0", ["train.steps=2"]), demo_dir, run)
    return run


def test_fit_reports_every_task_and_dimension(run_dir, demo_dir):
    fit = open_loop_fit(run_dir, demo_dir, windows=30)
    tasks = sorted(p.stem for p in demo_dir.glob("*.hdf5"))
    assert sorted(fit) == tasks
    with DemoFile(sorted(demo_dir.glob("*.hdf5"))[0]) as f:
        A = f.read(f.demo_names()[0]).actions.shape[-1]
    for r in fit.values():
        assert len(r["mse"]) == len(r["var"]) == A
        assert all(np.isfinite(r["mse"])) and min(r["var"]) >= 0
    assert sum(r["n"][0] for r in fit.values()) == 30
    assert fit == open_loop_fit(run_dir, demo_dir, windows=30)  # seeded: the same windows and samples
    assert format_fit(fit).count("\n") == len(fit) + 1


def test_a_constant_predictor_scores_no_better_than_the_variance(run_dir, demo_dir, monkeypatch):
    """With every sampled action 0 (the normalised mid-range), MSE = variance + mean² >= variance."""
    def zeros(self, batch, generator=None, cfg_scale=None):
        return torch.zeros(batch["images"].shape[0], self.cfg.chunk, self.action_dim)

    monkeypatch.setattr(MindVLA, "sample_actions", zeros)
    fit = open_loop_fit(run_dir, demo_dir, windows=40)
    for r in fit.values():
        assert all(m >= v - 1e-6 for m, v in zip(r["mse"], r["var"]))  # no better than the mean


def test_cli_prints_the_table_and_a_bad_run_is_one_line(run_dir, demo_dir, tmp_path, capsys):
    assert main(["--run", str(run_dir), "--demos", str(demo_dir), "--windows", "10"]) == 0
    assert "| task | n | MSE per action dim" in capsys.readouterr().out
    assert main(["--run", str(tmp_path / "nope"), "--demos", str(demo_dir)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nope" in err
