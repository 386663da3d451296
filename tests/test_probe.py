"""Layer-wise probe: fold assignment, ridge probe math on hand-made features, instruction masking."""

from __future__ import annotations

import numpy as np
import pytest

from mindvla.experiments.probe import (
    ProbeError,
    descriptor,
    inner_groups,
    leave_one_object_out,
    mask_target_phrase,
    probe_layer,
    probe_layers,
    score_fold,
)


def _objects(seed: int, K: int = 10, frames: int = 16, desc_dim: int = 6, feat_dim: int = 24):
    """K descriptors in a low-dimensional space (so the K-1 training objects span it), frame labels."""
    rng = np.random.default_rng(seed)
    Y = rng.normal(size=(K, desc_dim))
    labels = np.repeat(np.arange(K), frames)
    return rng, Y, labels, feat_dim


@pytest.mark.parametrize("K", [3, 7, 10])
def test_each_object_is_left_out_exactly_once(K):
    folds = leave_one_object_out(K)
    assert sorted(f.held_out for f in folds) == list(range(K))
    for f in folds:
        assert f.held_out not in f.train_objects
        assert sorted(f.train_objects + (f.held_out,)) == list(range(K))


def test_inner_groups_partition_the_training_objects():
    train = [0, 1, 2, 4, 5, 6, 7, 8, 9]
    groups = inner_groups(train, 3)
    assert len(groups) == 3 and sorted(sum(groups, [])) == train
    assert inner_groups([1, 2], 3) == [[1], [2]]


def test_object_space_scores_equal_an_explicit_ridge():
    """The probe scores in K-space; an explicit D-dimensional ridge prediction must score the same."""
    rng = np.random.default_rng(5)
    K, d, D, lam_rel = 6, 8, 40, 0.3
    Y = rng.normal(size=(K, D))
    labels = np.repeat(np.arange(K), [5, 7, 6, 9, 4, 8])
    X = rng.normal(size=(len(labels), d)) + rng.normal(size=(K, d))[labels]
    r = probe_layer(X, labels, Y, alpha=lam_rel)
    n_k = np.bincount(labels)
    for fold, row in zip(leave_one_object_out(K), r.folds):
        tr = np.isin(labels, fold.train_objects)
        Xt, Yt, w = X[tr], Y[labels[tr]], 1.0 / n_k[labels[tr]]  # each object weighs the same
        mx, my = (w[:, None] * Xt).sum(0) / w.sum(), (w[:, None] * Yt).sum(0) / w.sum()
        G = (w[:, None] * (Xt - mx)).T @ (Xt - mx)
        W = np.linalg.solve(G + lam_rel * np.trace(G) / d * np.eye(d), (w[:, None] * (Xt - mx)).T @ (Yt - my))
        pred = (X[labels == fold.held_out] - mx) @ W + my
        dec, ret = score_fold(pred, Y, fold.held_out, fold.train_objects)
        assert row["decodability"] == pytest.approx(dec, abs=1e-8)
        assert row["retrieval"] == pytest.approx(ret, abs=1e-12)


def test_features_without_information_score_zero():
    _, Y, labels, d = _objects(6)
    labels = np.concatenate([labels, np.zeros(30, int)])  # unequal frame counts
    r = probe_layer(np.ones((len(labels), d)), labels, Y, alpha=1.0)
    assert r.decodability == 0.0 and r.retrieval <= 0.1


def test_too_few_objects_is_an_error():
    with pytest.raises(ProbeError):
        leave_one_object_out(2)


def test_linear_code_is_decodable_and_retrievable():
    rng, Y, labels, d = _objects(0)
    A = rng.normal(size=(Y.shape[1], d))
    X = Y[labels] @ A + 0.05 * rng.normal(size=(len(labels), d))  # features encode the descriptor linearly
    r = probe_layer(X, labels, Y, layer=3)
    assert r.layer == 3 and r.n_objects == 10 and r.chance == pytest.approx(0.1)
    assert r.decodability > 0.98
    assert r.retrieval == 1.0
    assert len(r.folds) == 10 and sorted(f["held_out"] for f in r.folds) == list(range(10))


def test_shuffled_features_are_at_chance():
    rng, Y, labels, d = _objects(1)
    A = rng.normal(size=(Y.shape[1], d))
    X = Y[labels] @ A + 0.05 * rng.normal(size=(len(labels), d))
    Xs = X[rng.permutation(len(X))]  # frames no longer belong to their object's descriptor
    r = probe_layer(Xs, labels, Y)
    assert abs(r.decodability) < 0.25
    assert r.retrieval <= 0.3  # chance is 0.1 (the leave-one-out null sits at or below it)
    assert r.decodability_sem > 0


def test_fixed_alpha_and_layers():
    rng, Y, labels, d = _objects(2)
    A = rng.normal(size=(Y.shape[1], d))
    good = Y[labels] @ A
    noise = rng.normal(size=good.shape)
    feats = np.stack([noise, good], 1)  # [N, 2 layers, d]
    out = probe_layers(feats, labels, Y, layers=[5, 9], alpha=1e-3)
    assert [r.layer for r in out] == [5, 9]
    assert all(r.alpha == 1e-3 for r in out)
    assert out[1].decodability > out[0].decodability + 0.5
    assert out[1].retrieval > out[0].retrieval


def test_descriptor_normalises_each_teacher_layer():
    g = np.array([[3.0, 4.0], [0.0, 10.0]])
    np.testing.assert_allclose(descriptor(g), [0.6, 0.8, 0.0, 1.0])


def test_object_without_frames_is_an_error():
    _, Y, labels, d = _objects(3)
    X = np.zeros((len(labels), d))
    with pytest.raises(ProbeError):
        probe_layer(X[labels != 4], labels[labels != 4], Y)


@pytest.mark.parametrize("instruction,phrase,expected", [
    ("pick up the alphabet soup and place it in the basket", "alphabet soup",
     "pick up the object and place it in the basket"),
    ("Pick up the Alphabet Soup and place it in the basket", "the alphabet soup",
     "Pick up the object and place it in the basket"),
    ("open the drawer", "the cabinet", "open the drawer"),
])
def test_mask_target_phrase(instruction, phrase, expected):
    assert mask_target_phrase(instruction, phrase) == expected


def test_ceiling_is_one_inside_the_span_and_lower_outside():
    _, Y, labels, d = _objects(4)  # 6-dim descriptors, 9 training objects: the span covers them
    X = np.random.default_rng(0).normal(size=(len(labels), d))
    assert probe_layer(X, labels, Y, alpha=1.0).ceiling == pytest.approx(1.0)
    Yhi = np.random.default_rng(1).normal(size=(10, 64))  # 64-dim: a new object is mostly off the span
    assert probe_layer(X, labels, Yhi, alpha=1.0).ceiling < 0.6


# ---------------------------------------------------------------- the command on a trained tiny model

OBJECTS = ["alphabet soup", "cream cheese", "ketchup", "milk"]


@pytest.fixture(scope="module")
def probe_data(tmp_path_factory):
    """Four pick-and-place tasks (one target object each), supervision, and a 2-step A6 run."""
    from conftest import make_demo

    from mindvla.config import make_config
    from mindvla.formats.hdf5 import DemoFile, DemoWriter, list_demo_files
    from mindvla.supervision.store import SupervisionWriter
    from mindvla.train import train

    root = tmp_path_factory.mktemp("probe")
    rng = np.random.default_rng(0)
    for k, obj in enumerate(OBJECTS):
        language = f"pick up the {obj} and place it in the basket"
        with DemoWriter(root / "demos" / f"task_{k}.hdf5", language=language) as w:
            for d in range(2):
                w.add(make_demo(rng, 12 + d, 32))
    w = SupervisionWriter(root / "sup", teachers={"vae": "test", "vggt": "test"}, latent_shape=(3, 2, 4, 4),
                          teacher_layers=(4, 11))
    for path in list_demo_files(root / "demos"):
        k = int(path.stem.split("_")[1])
        tid = f"{path.stem}__t0"
        w.add_target(tid, {"phrase": OBJECTS[k], "name": OBJECTS[k].replace(" ", "_") + "_1"},
                     tri=rng.normal(size=(3, 2, 4, 4)).astype(np.float32),
                     geo=rng.normal(size=(2, 16)).astype(np.float32))
        per_demo, demos = {}, {}
        with DemoFile(path) as f:
            for name in f.demo_names():
                T = f.length(name)
                m = np.zeros(T, np.int16)
                m[-3:] = -1  # the last steps have no active target
                per_demo[name] = {"m": m}
                demos[name] = {"phase_ok": name != "demo_1" or k != 0, "length": T}
            w.add_task(path.stem, {"language": f.language, "targets": [tid], "phrases": [OBJECTS[k]],
                                   "demos": demos}, per_demo)
    cfg = make_config("test", "A6", ["train.steps=2"])
    train(cfg, root / "demos", root / "runs" / "A6", supervision=root / "sup")
    return root


def test_samples_follow_the_assignment(probe_data):
    from mindvla.experiments.probe import collect_samples

    s = collect_samples(probe_data / "demos", probe_data / "sup", ("agentview_rgb", "eye_in_hand_rgb"), 32, stride=1)
    assert s.objects == [f"task_{k}__t0" for k in range(4)]
    assert s.descriptors.shape == (4, 32)
    assert len(s.episodes) == 7  # task_0/demo_1 failed the phase check
    for ep in s.episodes:
        assert ep.frames.max() < ep.images.shape[1] - 3  # frames without an active target are left out
        assert ep.control_language == "pick up the object and place it in the basket"
    assert np.bincount(s.labels).tolist() == [9, 19, 19, 19]  # steps with m_t = 0: T - 3 per demo (T = 12, 13)


def test_control_instruction_changes_the_features(probe_data):
    from mindvla.experiments.probe import collect_samples, extract_features
    from mindvla.policies.learned import load_policy

    policy = load_policy(probe_data / "runs" / "A6")
    s = collect_samples(probe_data / "demos", probe_data / "sup", policy.config.model.cameras, 32, stride=4)
    a = extract_features(policy, s)
    b = extract_features(policy, s, control=True)
    assert a.shape == (s.n_frames, policy.config.model.n_layer, policy.config.model.n_embd)
    assert np.isfinite(a).all() and not np.allclose(a, b)
    np.testing.assert_allclose(extract_features(policy, s, batch_size=3), a, rtol=1e-4, atol=1e-5)


def test_probe_layerwise_command(probe_data, tmp_path, capsys):
    import csv

    from mindvla_cli.__main__ import main

    out = tmp_path / "probe"
    rc = main(["probe", "layerwise", "--runs", str(probe_data / "runs" / "A6"), "--suite", "libero_object",
               "--demos", str(probe_data / "demos"), "--supervision", str(probe_data / "sup"), "--out", str(out),
               "--stride", "3"])
    assert rc == 0, capsys.readouterr().err
    rows = list(csv.DictReader(open(out / "layerwise.csv")))
    assert [(r["condition"], int(r["layer"])) for r in rows] == [(c, j) for c in ("instruction", "control")
                                                                  for j in range(4)]
    assert [int(r["aligned"]) for r in rows[:4]] == [0, 1, 0, 1]  # model.align_layers=1,3 in the test config
    assert all(float(r["chance"]) == 0.25 and int(r["n_objects"]) == 4 for r in rows)
    assert (out / "A6.csv").read_text() == (out / "layerwise.csv").read_text()
    assert len(list(csv.DictReader(open(out / "layerwise_folds.csv")))) == 2 * 4 * 4
    assert (out / "layerwise.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_probe_errors_are_one_line(probe_data, tmp_path, capsys):
    from mindvla_cli.__main__ import main

    rc = main(["probe", "layerwise", "--runs", str(tmp_path / "nope"), "--suite", "libero_object",
               "--demos", str(probe_data / "demos"), "--supervision", str(probe_data / "sup"), "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 1 and len(err.strip().splitlines()) == 1
    rc = main(["probe", "layerwise", "--runs", str(probe_data / "runs" / "A6"), "--suite", "libero_object",
               "--demos", str(probe_data / "demos"), "--supervision", str(tmp_path / "nosup"), "--out", str(tmp_path)])
    assert rc == 1 and "targets.json" in capsys.readouterr().err
