"""Training windows: padding, chunks, normalisation, data order, augmentation, supervision join."""

import numpy as np
import pytest
import torch
from conftest import make_demo, write_demo_dir, write_supervision_dir

from mindvla.config import make_config
from mindvla.data.dataset import DatasetError, build_dataset, pool_latent
from mindvla.data.normalize import Stats, compute_stats, load_stats, save_stats
from mindvla.errors import UserError
from mindvla.formats.hdf5 import DemoFileError, DemoWriter
from mindvla.supervision.store import SupervisionStore


def cfg_for(variant="A0", *more):
    return make_config("test", variant, ["train.augment=false", *more])


def at(ds, e, t):
    return int(np.where((ds.index[:, 0] == e) & (ds.index[:, 1] == t))[0][0])


@pytest.fixture(scope="module")
def base(demo_dir):
    return build_dataset(cfg_for("A0"), demo_dir)


def test_windows_pad_before_start_and_mask_past_end(base):
    ep = base.episodes[0]
    L = len(ep)
    assert len(base) == sum(len(e) for e in base.episodes)
    b = base.sample([at(base, 0, 0), at(base, 0, L - 1), at(base, 0, 4)])
    assert b["valid"].tolist() == [[False, True], [True, True], [True, True]]
    assert torch.equal(b["images"][0, 0], b["images"][0, 1])  # padding repeats the first frame
    raw0 = torch.from_numpy(ep.images[:, 0]).permute(0, 3, 1, 2).float() / 255
    assert torch.equal(b["images"][0, 1], raw0)
    assert b["images"].shape == (3, 2, 2, 3, 32, 32) and 0 <= b["images"].min() and b["images"].max() <= 1
    assert b["action_mask"][0].tolist() == [[False] * 3, [True] * 3]
    assert b["action_mask"][1, 1].tolist() == [True, False, False]  # chunk runs past the end
    assert b["action_mask"][1, 0].tolist() == [True, True, False]
    np.testing.assert_array_equal(b["actions"][2, 1].numpy(), ep.actions[4:7])
    np.testing.assert_array_equal(b["state"][2].numpy(), ep.state[3:5])
    fut = torch.from_numpy(ep.images[:, min(4 + 3, L - 1)]).permute(0, 3, 1, 2).float() / 255
    assert torch.equal(b["future_images"][2, 1], fut)
    last = torch.from_numpy(ep.images[:, L - 1]).permute(0, 3, 1, 2).float() / 255
    assert torch.equal(b["future_images"][1, 1], last)  # clamped to the end
    assert b["dyn_mask"].shape == (3, 2, 2, 32, 32) and b["dyn_mask"].sum() > 0
    assert b["text"].shape == (3, 12) and b["text_mask"][:, 0].all()
    assert "tri_target" not in b


def test_normalisation_to_unit_range(base):
    acts = np.concatenate([e.actions for e in base.episodes])
    states = np.concatenate([e.state for e in base.episodes])
    varying = acts.max(0) > acts.min(0)
    np.testing.assert_allclose(acts.max(0)[varying], 1, atol=1e-6)
    np.testing.assert_allclose(acts.min(0)[varying], -1, atol=1e-6)
    assert (acts[:, ~varying] == 0).all() and np.abs(states).max() <= 1 + 1e-6
    raw = np.concatenate([e.raw_actions for e in base.episodes])
    np.testing.assert_allclose(base.stats.action.unnormalize(acts), raw, atol=1e-5)


def test_stats_round_trip_and_missing(tmp_path):
    s = compute_stats([np.array([[0.0, 1.0], [2.0, 1.0]])], [np.array([[1.0], [3.0]])])
    save_stats(s, tmp_path / "stats.json")
    s2 = load_stats(tmp_path / "stats.json")
    assert isinstance(s2, Stats) and s2.action_dim == 2 and s2.state_dim == 1
    np.testing.assert_array_equal(s2.action.normalize(np.array([1.0, 1.0])), [0.0, 0.0])
    np.testing.assert_array_equal(s2.action.unnormalize(np.array([1.0, 0.3])), [2.0, 1.0])
    with pytest.raises(UserError, match="missing normalisation statistics"):
        load_stats(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text('{"action": {"min": [0]}}')
    with pytest.raises(UserError, match="corrupt normalisation statistics"):
        load_stats(tmp_path / "bad.json")


def test_per_instruction_action_ranges(demo_dir, tmp_path):
    ds = build_dataset(cfg_for("A0", "train.action_norm=instruction"), demo_dir)
    langs = sorted({ep.language for ep in ds.episodes})
    assert len(langs) == 2 and sorted(ds.stats.by_instruction) == langs
    for lang in langs:
        eps = [ep for ep in ds.episodes if ep.language == lang]
        acts, raw = np.concatenate([e.actions for e in eps]), np.concatenate([e.raw_actions for e in eps])
        varying = raw.max(0) > raw.min(0)
        np.testing.assert_allclose(acts.max(0)[varying], 1, atol=1e-6)  # each instruction spans [-1, 1]
        np.testing.assert_allclose(acts.min(0)[varying], -1, atol=1e-6)
        np.testing.assert_allclose(ds.stats.action_for(lang).unnormalize(acts), raw, atol=1e-5)
    assert not np.array_equal(ds.stats.action_for(langs[0]).lo, ds.stats.action_for(langs[1]).lo)
    assert ds.stats.action_for("never seen") is ds.stats.action  # an unseen instruction: the global range
    save_stats(ds.stats, tmp_path / "stats.json")
    back = load_stats(tmp_path / "stats.json")
    for lang in langs:
        np.testing.assert_array_equal(back.action_for(lang).hi, ds.stats.action_for(lang).hi)
    assert build_dataset(cfg_for("A0"), demo_dir).stats.by_instruction == {}  # the default is global
    with pytest.raises(UserError, match="train.action_norm"):
        cfg_for("A0", "train.action_norm=task")


def test_data_order_is_a_function_of_seed_and_step(demo_dir):
    ds = build_dataset(cfg_for("A0", "train.augment=true"), demo_dir)
    a, b = ds.batch_for_step(3, 8, seed=0), ds.batch_for_step(3, 8, seed=0)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["images"], ds.batch_for_step(4, 8, seed=0)["images"])
    N = len(ds)
    seen = np.concatenate([ds.indices_for_step(s, 6, 0) for s in range(N // 6)])
    assert len(set(seen.tolist())) == len(seen)  # an epoch visits each window once
    r0, r1 = ds.indices_for_step(2, 4, 0, rank=0, world=2), ds.indices_for_step(2, 4, 0, rank=1, world=2)
    assert not set(r0.tolist()) & set(r1.tolist())


def test_random_shift_moves_images_consistently(demo_dir):
    ds = build_dataset(cfg_for("A0", "train.augment=true"), demo_dir)
    idx = ds.indices_for_step(0, 8, 0)
    plain = ds.sample(idx)
    aug = ds.batch_for_step(0, 8, seed=0)
    assert not torch.equal(plain["images"], aug["images"])
    assert torch.equal(plain["actions"], aug["actions"]) and torch.equal(plain["state"], aug["state"])
    assert 0 <= aug["images"].min() and aug["images"].max() <= 1
    assert aug["images"].shape == plain["images"].shape and aug["dyn_mask"].shape == plain["dyn_mask"].shape


def test_supervision_join(demo_dir, sup_dir):
    ds = build_dataset(cfg_for("A6"), demo_dir, sup_dir)
    store = SupervisionStore(sup_dir)
    ep = ds.episodes[0]
    L = len(ep)
    b = ds.sample([at(ds, 0, 1), at(ds, 0, L - 1)])
    t0, t1 = store.targets(ep.task)
    lat0 = pool_latent(store.tri_latent(t0), (3, 2, 4, 4), "x")
    lat1 = pool_latent(store.tri_latent(t1), (3, 2, 4, 4), "x")
    assert b["tri_valid"][0].tolist() == [False, True]  # m_0 = -1
    np.testing.assert_allclose(b["tri_target"][0, 1].numpy(), lat0)
    np.testing.assert_allclose(b["tri_target"][1, 1].numpy(), lat1)  # second half: target 1
    np.testing.assert_allclose(b["geo_target"][1, 1].numpy(), store.geo_canonical(t1))
    assert b["geo_valid"].tolist() == b["tri_valid"].tolist()
    full = store.tri_latent(t0)  # area pooling: mean of 2x2 blocks
    np.testing.assert_allclose(lat0[0, 0, 0, 0], full[0, 0, :2, :2].mean(), rtol=1e-6)


def test_a5_uses_the_first_target_everywhere(demo_dir, sup_dir):
    ds = build_dataset(cfg_for("A5"), demo_dir, sup_dir)
    store = SupervisionStore(sup_dir)
    L = len(ds.episodes[0])
    b = ds.sample([at(ds, 0, 1), at(ds, 0, L - 1)])
    first = pool_latent(store.tri_latent(store.targets(ds.episodes[0].task)[0]), (3, 2, 4, 4), "x")
    assert b["tri_valid"].all()
    for i in range(2):
        for t in range(2):
            np.testing.assert_allclose(b["tri_target"][i, t].numpy(), first)


def test_phase_failures_get_no_supervision(tmp_path, demo_dir):
    sup = write_supervision_dir(tmp_path / "sup", demo_dir, phase_fail=("task_0", "demo_1"))
    ds = build_dataset(cfg_for("A6"), demo_dir, sup)
    e = [i for i, ep in enumerate(ds.episodes) if (ep.task, ep.demo) == ("task_0", "demo_1")][0]
    L = len(ds.episodes[e])
    b = ds.sample([at(ds, e, t) for t in range(L)])
    assert not b["tri_valid"].any() and not b["geo_valid"].any()
    assert b["valid"][:, 1].all()


def test_scene_and_crop_geo_targets(demo_dir, sup_dir):
    store = SupervisionStore(sup_dir)
    for variant, key in (("A2", "scene_geo"), ("TC", "crop_geo")):
        ds = build_dataset(cfg_for(variant), demo_dir, sup_dir)
        b = ds.sample([at(ds, 1, 0), at(ds, 1, 5)])
        frames = getattr(store, key)(ds.episodes[1].task, ds.episodes[1].demo)
        np.testing.assert_array_equal(b["geo_target"][1].numpy(), frames[4:6].astype(np.float32))
        assert b["geo_valid"][0].tolist() == [False, variant == "A2"]  # crop: no target at m_0 = -1


def test_supervision_shape_errors(tmp_path, demo_dir):
    sup = write_supervision_dir(tmp_path / "odd", demo_dir, latent_shape=(3, 2, 6, 6))
    with pytest.raises(DatasetError, match="cannot be area-pooled"):
        build_dataset(cfg_for("A6"), demo_dir, sup)
    sup = write_supervision_dir(tmp_path / "dim", demo_dir, D=8)
    with pytest.raises(DatasetError, match="geo/.* is \\[2, 8\\]"):
        build_dataset(cfg_for("A6"), demo_dir, sup)


def test_supervised_objectives_need_supervision(demo_dir):
    with pytest.raises(DatasetError, match="L_tri and L_geo need a supervision directory"):
        build_dataset(cfg_for("A6"), demo_dir)
    with pytest.raises(DatasetError, match="L_geo need"):
        build_dataset(cfg_for("A3"), demo_dir)


def _write(path, demo, lang="x"):
    with DemoWriter(path, language=lang) as w:
        w.add(demo)


def test_bad_demo_files(tmp_path):
    rng = np.random.default_rng(0)
    cfg = cfg_for("A0")
    d = tmp_path / "nan"
    _write(d / "t.hdf5", make_demo(rng, 6, 16, nan=True))
    with pytest.raises(DemoFileError, match=r"t.hdf5: data/demo_0/actions has non-finite values.*step 3"):
        build_dataset(cfg, d)
    bad = make_demo(rng, 6, 16)
    bad.obs["agentview_rgb"] = bad.obs["agentview_rgb"].astype(np.float32)
    _write(tmp_path / "img" / "t.hdf5", bad)
    with pytest.raises(DemoFileError, match=r"obs/agentview_rgb must be \[T=6, H, W, 3\] uint8, got"):
        build_dataset(cfg, tmp_path / "img")
    mixed = write_demo_dir(tmp_path / "mixed", n_tasks=1, n_demos=1)
    _write(mixed / "z.hdf5", make_demo(rng, 6, 16, action_dim=4))
    with pytest.raises(DemoFileError, match=r"z.hdf5: data/demo_0 has action dim 4, but task_0.hdf5"):
        build_dataset(cfg, mixed)
