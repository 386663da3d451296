"""The training loop: overfitting, run-dir contents, bitwise resume, config refusal, 2-process DDP."""

import csv
import json
import os
import socket
import subprocess
import sys

import pytest
import torch

from mindvla import runs
from mindvla.config import make_config
from mindvla.data.dataset import build_dataset, vocab_size
from mindvla.objectives import compute_losses
from mindvla.train import build_model, lr_factor, param_groups, train


def test_tiny_model_overfits_a_small_batch(demo_dir):
    torch.manual_seed(0)
    cfg = make_config("test", "A0", ["train.augment=false", "model.cond_dropout=0"])
    ds = build_dataset(cfg, demo_dir)
    batch = ds.sample(list(range(0, len(ds), len(ds) // 8))[:8])
    model = build_model(cfg, ds.action_dim, ds.state_dim, vocab_size(ds.tokenizer))
    opt = torch.optim.AdamW(param_groups(model, 0.0), lr=2e-3)

    def loss(seed=123):
        torch.manual_seed(seed)  # the same diffusion noise and timesteps for every evaluation
        return compute_losses(model, batch, cfg.objective)

    with torch.no_grad():
        before = {k: float(v) for k, v in loss().items()}
    for step in range(40):
        torch.manual_seed(step)
        out = compute_losses(model, batch, cfg.objective)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
    with torch.no_grad():
        after = {k: float(v) for k, v in loss().items()}
    assert after["loss"] < 0.5 * before["loss"], (before, after)
    assert after["loss_pred"] < 0.5 * before["loss_pred"]


def test_lr_schedule_and_no_decay_groups():
    assert lr_factor(0, 10, 100, 0.1) == pytest.approx(0.1) and lr_factor(9, 10, 100, 0.1) == 1.0
    assert lr_factor(100, 10, 100, 0.1) == pytest.approx(0.1)
    assert lr_factor(55, 10, 100, 0.1) == pytest.approx(0.55)
    m = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.LayerNorm(4))
    decay, no_decay = param_groups(m, 0.1)
    assert [p.ndim for p in decay["params"]] == [2] and no_decay["weight_decay"] == 0.0
    assert len(no_decay["params"]) == 3


def _cfg(*more):
    return make_config("test", "A6", ["train.steps=20", "train.checkpoint_every=10", *more])


def _rows(run_dir):
    with open(run_dir / "metrics.csv", newline="") as f:
        return [{k: v for k, v in r.items() if k != "step_time"} for r in csv.DictReader(f)]


def test_resume_equals_uninterrupted_bitwise(tmp_path, demo_dir, sup_dir):
    torch.set_num_threads(1)
    full = tmp_path / "full"
    train(_cfg(), demo_dir, full, sup_dir)
    part = tmp_path / "part"
    train(_cfg(), demo_dir, part, sup_dir, stop_at=10)
    assert runs.latest_checkpoint(part).name == "step_10" and len(_rows(part)) == 10
    train(_cfg(), demo_dir, part, sup_dir, resume=True)
    for name in ("model.safetensors", "optim.safetensors"):
        a = (full / "checkpoints/step_20" / name).read_bytes()
        assert a == (part / "checkpoints/step_20" / name).read_bytes(), name
    assert _rows(full) == _rows(part) and [r["step"] for r in _rows(part)] == [str(s) for s in range(1, 21)]
    rows = _rows(full)
    assert {"lr", "loss", "loss_act", "loss_pred", "loss_dyn", "loss_tri", "loss_geo", "grad_norm"} <= set(rows[0])
    meta = json.loads((part / "meta.json").read_text())
    assert meta["teachers"] == {"vae": "test:random", "vggt": "test:random"} and meta["seed"] == 0
    assert meta["resumed"][0]["step"] == 10 and meta["action_dim"] == 7 and meta["state_dim"] == 8
    for f in ("config.json", "stats.json", "tokenizer.json", "last"):
        assert (part / f).exists()
    state = json.loads((part / "checkpoints/step_20/state.json").read_text())
    assert state["step"] == 20 and state["scheduler"]["last_epoch"] == 20
    assert state["data"]["samples_seen"] == 20 * 8 and len(state["rng"]["numpy"][1]) == 624


@pytest.mark.slow
def test_weight_average_is_what_checkpoints_hold_and_resumes_bitwise(tmp_path, demo_dir, sup_dir):
    from safetensors.torch import load_file

    torch.set_num_threads(1)
    plain, full, part = tmp_path / "plain", tmp_path / "full", tmp_path / "part"
    train(_cfg(), demo_dir, plain, sup_dir)
    train(_cfg("train.ema_decay=0.99"), demo_dir, full, sup_dir)
    train(_cfg("train.ema_decay=0.99"), demo_dir, part, sup_dir, stop_at=10)
    train(_cfg("train.ema_decay=0.99"), demo_dir, part, sup_dir, resume=True)
    for name in ("model.safetensors", "optim.safetensors"):
        a = (full / "checkpoints/step_20" / name).read_bytes()
        assert a == (part / "checkpoints/step_20" / name).read_bytes(), name
    assert _rows(plain) == _rows(full)  # the average does not change what the optimiser does
    ref = load_file(str(plain / "checkpoints/step_20/model.safetensors"))
    avg = load_file(str(full / "checkpoints/step_20/model.safetensors"))
    optim = load_file(str(full / "checkpoints/step_20/optim.safetensors"))
    raw = {k[4:]: v for k, v in optim.items() if k.startswith("raw.")}
    assert raw.keys() == ref.keys() == avg.keys() and all(torch.equal(raw[k], ref[k]) for k in ref)
    moved = [k for k in ref if not torch.equal(avg[k], ref[k])]
    assert len(moved) > 0.8 * len([k for k in ref if k.endswith("weight")])  # buffers (BN statistics) stay raw
    # with decay ~0.9 over 20 steps the average trails the raw weights: it sits nearer the step-10 ones
    mid = {k[4:]: v for k, v in load_file(str(full / "checkpoints/step_10/optim.safetensors")).items()
           if k.startswith("raw.")}
    near = [float((avg[k] - mid[k]).norm()) < float((ref[k] - mid[k]).norm()) for k in moved]
    assert sum(near) > 0.8 * len(moved)
    assert json.loads((full / "checkpoints/step_20/state.json").read_text())["ema_step"] == 20


def test_resume_refuses_a_different_config_and_existing_dirs(tmp_path, demo_dir, sup_dir):
    run = tmp_path / "run"
    train(_cfg("train.steps=2"), demo_dir, run, sup_dir)
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    with pytest.raises(runs.RunError, match=r"differs in 2 key\(s\): model.chunk: run has 3, given 4; train.lr"):
        train(_cfg("train.steps=2", "model.chunk=4", "train.lr=1e-3"), demo_dir, run, sup_dir, resume=True)
    with pytest.raises(runs.RunError, match="already exists"):
        train(_cfg("train.steps=2"), demo_dir, run, sup_dir)
    with pytest.raises(runs.RunError, match="already trained 2"):
        train(_cfg("train.steps=2"), demo_dir, run, sup_dir, resume=True)
    with pytest.raises(runs.RunError, match="already trained 2"):  # sampling settings are not a different run
        train(_cfg("train.steps=2", "infer.ddim_steps=7", "infer.cfg_scale=1.0"), demo_dir, run, sup_dir, resume=True)
    assert before == {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_process_gloo_ddp(tmp_path, demo_dir):
    run = tmp_path / "ddp"
    sets = ["--preset", "test", "--set", "train.steps=3", "--set", "train.batch_size=4"]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-addr", "127.0.0.1",
           "--master-port", str(_free_port()), "-m", "mindvla_cli", "train", "--variant", "A0",
           "--demos", str(demo_dir), "--run-dir", str(run), *sets]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TQDM_DISABLE": "1"}
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert p.returncode == 0, p.stderr[-3000:]
    meta = json.loads((run / "meta.json").read_text())
    assert meta["world_size"] == 2
    assert runs.latest_checkpoint(run).name == "step_3" and len(_rows(run)) == 3
    state = json.loads((run / "checkpoints/step_3/state.json").read_text())
    assert state["data"]["samples_seen"] == 3 * 4 * 2
