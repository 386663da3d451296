"""Layer-wise probe: fold assignment, ridge probe math on hand-made features, instruction masking."""

from __future__ import annotations

import numpy as np
import pytest

from mindvla.probe import (
    ProbeError,
    descriptor,
    leave_one_object_out,
    mask_target_phrase,
    probe_layer,
    probe_layers,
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
