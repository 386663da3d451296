"""The policy API: a saved run gives identical actions, windows match training, bad runs fail clearly."""

import shutil

import numpy as np
import pytest
import torch

from mindvla import runs
from mindvla.config import make_config
from mindvla.data.dataset import build_dataset
from mindvla.errors import UserError
from mindvla.formats.hdf5 import DemoFile
from mindvla.policies.learned import PolicyError, load_policy
from mindvla.train import train


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, demo_dir, sup_dir):
    run = tmp_path_factory.mktemp("policy") / "run"
    cfg = make_config("test", "A6", ["train.steps=4", "train.checkpoint_every=2"])
    train(cfg, demo_dir, run, sup_dir)
    return run


def demo_obs(demo_dir, t, size=None):
    with DemoFile(sorted(demo_dir.glob("*.hdf5"))[0]) as f:
        d = f.read("demo_0")
        lang = f.language
    obs = {k: d.obs[k][t] for k in ("agentview_rgb", "eye_in_hand_rgb")}
    if size:  # a sim camera at another resolution
        obs = {k: np.kron(v, np.ones((size, size, 1), np.uint8)) for k, v in obs.items()}
    return {**obs, "state": d.state_vector()[t], "language": lang}


def test_saved_run_gives_identical_actions(run_dir, demo_dir):
    a, b = load_policy(run_dir), load_policy(run_dir)
    assert a.checkpoint_hash == runs.file_sha256(run_dir / "checkpoints/step_4/model.safetensors")
    assert (a.action_dim, a.state_dim, a.run_dir, a.config.model.history) == (7, 8, run_dir, 2)
    out = []
    for p in (a, b):
        p.reset(2)
        out.append(np.stack([p.act([demo_obs(demo_dir, t), demo_obs(demo_dir, t + 1)]) for t in range(5)]))
    assert out[0].shape == (5, 2, 7) and out[0].dtype == np.float32
    np.testing.assert_array_equal(out[0], out[1])
    lo, hi = a.stats.action.lo, a.stats.action.hi
    assert (out[0] >= lo - 1e-5).all() and (out[0] <= hi + 1e-5).all()
    older = load_policy(run_dir, checkpoint="step_2")
    assert older.checkpoint_hash != a.checkpoint_hash


def test_actions_use_the_instruction_range(run_dir, demo_dir):
    """With per-instruction statistics each environment's actions are unnormalised with its instruction's range."""
    from mindvla.data.normalize import Normalizer

    p = load_policy(run_dir)
    obs = [demo_obs(demo_dir, 0), {**demo_obs(demo_dir, 0), "language": "another instruction"}]
    p.reset(2)
    base = p.act(obs)
    g = p.stats.action
    p.stats.by_instruction[obs[0]["language"]] = Normalizer(g.lo * 2 + 1.0, g.hi * 2 + 1.0)
    p.reset(2)
    shifted = p.act(obs)
    varying = ~g.const
    np.testing.assert_allclose(shifted[0, varying], base[0, varying] * 2 + 1.0, atol=1e-5)
    np.testing.assert_array_equal(shifted[1], base[1])  # an instruction without its own range: the global one


def test_policy_window_matches_training_window(run_dir, demo_dir):
    p = load_policy(run_dir)
    p.reset(1)
    cfg = p.config
    cfg_noaug = make_config("test", "A0", ["train.augment=false"])
    ds = build_dataset(cfg_noaug, demo_dir, stats=p.stats, tokenizer=p.tokenizer)
    e = [i for i, ep in enumerate(ds.episodes) if ep.task == "task_0" and ep.demo == "demo_0"][0]
    for t in range(3):
        p.observe(p.slots[0], demo_obs(demo_dir, t, size=2 if t == 2 else None))  # a 64x64 camera is resized
        win = p._window(p.slots[:1])
        ref = ds.sample([int(np.where((ds.index[:, 0] == e) & (ds.index[:, 1] == t))[0][0])])
        for k in ("valid", "state", "text", "text_mask"):
            assert torch.equal(win[k], ref[k]), k
        if t < 2:
            assert torch.equal(win["images"], ref["images"])
        else:
            assert win["images"].shape == ref["images"].shape  # resized; only edges blur
            assert (win["images"] - ref["images"]).abs().mean() < 0.02
    assert cfg.model.history == 2


def test_chunks_are_executed_then_replanned(run_dir, demo_dir):
    p = load_policy(run_dir)
    calls = []
    orig = p.model.sample_actions
    p.model.sample_actions = lambda batch, **kw: calls.append(len(batch["valid"])) or orig(batch, **kw)
    p.reset(1)
    for t in range(7):
        p.act([demo_obs(demo_dir, t)])
    assert calls == [1, 1, 1]  # chunk 3: steps 0, 3, 6
    obs = demo_obs(demo_dir, 7)
    p.act([{**obs, "language": "another instruction"}])  # a new instruction re-plans at once
    assert len(calls) == 4
    p.config.infer.temporal_ensemble = True
    p.reset(2)
    acts = [p.act([demo_obs(demo_dir, t)] * 2) for t in range(4)]
    assert calls[4:] == [1] * 8 and all(np.isfinite(a).all() for a in acts)  # every step, one row at a time (CPU)
    p.row_invariant = False  # one forward pass for both environments
    p.reset(2)
    p.act([demo_obs(demo_dir, 0)] * 2)
    assert calls[-1] == 2


def test_row_invariant_actions_do_not_depend_on_the_batch(run_dir, demo_dir):
    """Slot 0's actions are the same whether it runs alone or beside another environment (same seed)."""
    def actions(n_envs):
        p = load_policy(run_dir)
        p.reset(n_envs)
        for i in range(n_envs):
            p.reset_env(i, seed=7 + i)
        return np.stack([p.act([demo_obs(demo_dir, t)] + [demo_obs(demo_dir, t + 1)] * (n_envs - 1))[0]
                         for t in range(6)])

    assert np.array_equal(actions(1), actions(3))


def test_bad_observations(run_dir, demo_dir):
    p = load_policy(run_dir)
    p.reset(1)
    obs = demo_obs(demo_dir, 0)
    with pytest.raises(PolicyError, match="no 'eye_in_hand_rgb'"):
        p.act([{k: v for k, v in obs.items() if k != "eye_in_hand_rgb"}])
    with pytest.raises(PolicyError, match="state has 3 dims"):
        p.act([{**obs, "state": np.zeros(3)}])
    with pytest.raises(PolicyError, match="act got 2 observations"):
        p.act([obs, obs])


def test_broken_runs_fail_with_one_line(run_dir, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(run_dir, bad)
    (bad / "stats.json").unlink()
    with pytest.raises(UserError, match="missing normalisation statistics") as e:
        load_policy(bad)
    assert "\n" not in str(e.value)
    shutil.copy(run_dir / "stats.json", bad / "stats.json")
    weights = bad / "checkpoints/step_4/model.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    with pytest.raises(runs.RunError, match="corrupt checkpoint"):
        load_policy(bad)
    with pytest.raises(runs.RunError, match="no such checkpoint"):
        load_policy(bad, checkpoint="step_77")
    with pytest.raises(runs.RunError, match="no such run directory"):
        load_policy(tmp_path / "nothing")
