"""Layer-wise linear probes (the seed's §IV-D): is the target's geometry linearly decodable from a layer?

    mindvla probe layerwise --runs runs/A0 runs/A6 --suite libero_object \\
        --demos demos/libero_object --supervision supervision/libero_object --out results/probe

Protocol, per run and per layer (each model frozen, eval mode):

- samples: frames of the suite's demos whose active target (temporal assignment ``m_t``) is the
  task's first target (``target="first"``; ``"active"`` uses every frame's active target); each frame's
  feature is the mean of the visual (image) tokens of the current step at that layer's output;
- target descriptor: the target's geometric teacher feature ``geo/<target>`` ``[J, D]`` from the
  supervision cache, each teacher layer L2-normalised, flattened to ``[J * D]``; targets with the same
  object name are one object (their descriptors averaged);
- K-fold leave-one-object-out over the K target objects: a ridge probe (closed form) fitted on the
  frames of K-1 objects predicts the descriptor of the held-out object's frames. The ridge strength is
  ``lambda = alpha * trace(G) / d`` (``G`` the centred Gram matrix of the training features) with
  ``alpha`` picked from ``ALPHAS`` by an inner leave-one-object-out over the K-1 training objects
  (criterion: the inner decodability), or fixed with ``alpha=``;
- geometry decodability: cosine between prediction and the held-out descriptor, both centred by the
  mean descriptor of the K-1 training objects, averaged over the held-out frames;
- target association: K-way top-1 retrieval among all K (centred) descriptors, chance 1/K;
- mean +- 1 s.e.m. over the K folds. A prediction lies in the span of the training objects' centred
  descriptors, so decodability is bounded by how well that span explains the held-out descriptor
  (``ceiling`` column); for the same reason the retrieval null of uninformative features sits at or
  below 1/K;
- control: the same frames with the target phrase in the instruction replaced by "the object".

Outputs: ``<out>/layerwise.csv`` (one row per run, condition and layer), ``<out>/<run>.csv`` (that
run's rows), ``<out>/layerwise_folds.csv`` (every fold), ``<out>/layerwise.png`` (two panels, bands
= +-1 s.e.m., stars on the layers aligned by L_geo, dashed lines = control).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mindvla.errors import UserError

# Ridge strengths, relative to trace(G)/d of the training features (inner CV picks one per fold).
ALPHAS: tuple[float, ...] = (1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)
CONTROL_PHRASE = "the object"
CONDITIONS = ("instruction", "control")


class ProbeError(UserError):
    """Probe input that cannot be used (too few objects, missing supervision...); one line."""


# ---------------------------------------------------------------- folds


@dataclass(frozen=True)
class Fold:
    held_out: int  # index of the held-out object
    train_objects: tuple[int, ...]  # indices of the K-1 training objects


def leave_one_object_out(n_objects: int) -> list[Fold]:
    """K folds; fold k holds out object k and trains on the others (each object left out exactly once)."""
    if n_objects < 3:
        raise ProbeError(f"leave-one-object-out needs at least 3 target objects, got {n_objects}")
    return [Fold(k, tuple(j for j in range(n_objects) if j != k)) for k in range(n_objects)]


# ---------------------------------------------------------------- ridge over object groups


class _GroupStats:
    """Per-object sufficient statistics of one layer's features: counts, sums and Gram matrices."""

    def __init__(self, X: np.ndarray, labels: np.ndarray, n_objects: int):
        X = np.asarray(X, np.float64)  # [N, d]
        self.d = X.shape[1]
        self.n = np.bincount(labels, minlength=n_objects).astype(np.float64)  # [K]
        self.s = np.zeros((n_objects, self.d))  # [K, d] feature sums
        self.g = np.zeros((n_objects, self.d, self.d))  # [K, d, d] uncentred Gram
        for k in range(n_objects):
            Xk = X[labels == k]
            self.s[k] = Xk.sum(0)
            self.g[k] = Xk.T @ Xk

    def solver(self, objects: Sequence[int]) -> _RidgeSolver:
        idx = list(objects)
        n = self.n[idx].sum()
        mu = self.s[idx].sum(0) / n  # [d]
        G = self.g[idx].sum(0) - n * np.outer(mu, mu)  # centred Gram [d, d]
        A = (self.s[idx] - self.n[idx, None] * mu).T  # [d, K_tr]: C_xy = A @ Y_obj
        return _RidgeSolver(G, A, mu)


class _RidgeSolver:
    """Closed-form ridge for targets that are constant per object: W = (G + lam I)^-1 A Y_obj."""

    def __init__(self, G: np.ndarray, A: np.ndarray, mu: np.ndarray):
        evals, V = np.linalg.eigh(G)
        self.evals = np.clip(evals, 0.0, None)  # [d]
        self.V = V  # [d, d]
        self.VtA = V.T @ A  # [d, K_tr]
        self.mu = mu
        self.scale = max(float(self.evals.sum()) / len(self.evals), 1e-12)  # trace(G)/d

    def object_weights(self, X: np.ndarray, alpha: float) -> np.ndarray:
        """``[N, K_tr]`` coefficients B so that the prediction is ``B @ Y_obj + mean_y``."""
        Z = (np.asarray(X, np.float64) - self.mu) @ self.V  # [N, d]
        return (Z / (self.evals + alpha * self.scale)) @ self.VtA


def _predict(solver: _RidgeSolver, stats: _GroupStats, objects: Sequence[int], X: np.ndarray,
             Y: np.ndarray, alpha: float) -> np.ndarray:
    """Ridge prediction ``[N, D]`` of the descriptors for features ``X`` (fitted on ``objects``)."""
    idx = list(objects)
    mean_y = (stats.n[idx, None] * Y[idx]).sum(0) / stats.n[idx].sum()  # frame-weighted intercept
    return solver.object_weights(X, alpha) @ Y[idx] + mean_y


def _cos(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cosine of ``a [N, D]`` against ``b [M, D]`` -> ``[N, M]`` (0 where a norm is 0)."""
    na = np.linalg.norm(a, axis=1, keepdims=True)
    nb = np.linalg.norm(b, axis=1, keepdims=True)
    return (a @ b.T) / np.maximum(na * nb.T, 1e-12)


def score_fold(pred: np.ndarray, Y: np.ndarray, held_out: int, train_objects: Sequence[int]) -> tuple[float, float]:
    """(decodability, retrieval accuracy) of one fold's predictions ``pred [N, D]`` of object ``held_out``.

    Descriptors and predictions are centred by the unweighted mean of the training objects' descriptors;
    retrieval is top-1 among all K rows of ``Y``.
    """
    c = Y[list(train_objects)].mean(0)
    sims = _cos(pred - c, Y - c)  # [N, K]
    decod = float(sims[:, held_out].mean())
    retr = float((sims.argmax(1) == held_out).mean())
    return decod, retr


def decodability_ceiling(Y: np.ndarray, held_out: int, train_objects: Sequence[int]) -> float:
    """The best decodability any linear probe trained on ``train_objects`` can reach for ``held_out``.

    A ridge prediction lies in the span of the centred training descriptors, so its cosine with the
    held-out centred descriptor is at most that of the descriptor's projection onto that span.
    """
    c = Y[list(train_objects)].mean(0)
    B = (Y[list(train_objects)] - c).T  # [D, K_tr]
    y = Y[held_out] - c
    coef, *_ = np.linalg.lstsq(B, y, rcond=None)
    proj = B @ coef
    return float(proj @ y / max(np.linalg.norm(proj) * np.linalg.norm(y), 1e-12))


# ---------------------------------------------------------------- one layer


@dataclass
class LayerProbe:
    layer: int
    decodability: float  # mean over folds
    decodability_sem: float  # 1 s.e.m. over folds
    retrieval: float  # mean over folds (fraction)
    retrieval_sem: float
    chance: float  # 1 / K
    n_objects: int
    n_frames: int
    alpha: float  # median alpha over folds
    ceiling: float  # mean over folds of decodability_ceiling (what a perfect linear code would reach)
    folds: list[dict[str, Any]] = field(default_factory=list)  # held_out, decodability, retrieval, alpha


def _sem(x: Sequence[float]) -> float:
    x = np.asarray(x, np.float64)
    return float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else float("nan")


def probe_layer(X: np.ndarray, labels: np.ndarray, Y: np.ndarray, layer: int = 0,
                alphas: Sequence[float] = ALPHAS, alpha: float | None = None) -> LayerProbe:
    """Leave-one-object-out ridge probe of descriptors ``Y [K, D]`` from features ``X [N, d]``.

    ``labels [N]`` gives each frame's object index in ``0..K-1``. ``alpha`` fixes the ridge strength;
    otherwise it is chosen per fold by inner leave-one-object-out over the training objects.
    """
    X = np.asarray(X, np.float64)
    Y = np.asarray(Y, np.float64)
    labels = np.asarray(labels, np.int64)
    K = Y.shape[0]
    if X.ndim != 2 or labels.shape != (X.shape[0],):
        raise ProbeError(f"features must be [N, d] with N labels, got {X.shape} and {labels.shape}")
    missing = sorted(set(range(K)) - set(labels.tolist()))
    if missing:
        raise ProbeError(f"objects {missing} have no frames")
    stats = _GroupStats(X, labels, K)
    rows = []
    for fold in leave_one_object_out(K):
        a = alpha if alpha is not None else _inner_alpha(stats, X, labels, Y, fold.train_objects, alphas)
        solver = stats.solver(fold.train_objects)
        test = labels == fold.held_out
        pred = _predict(solver, stats, fold.train_objects, X[test], Y, a)
        d, r = score_fold(pred, Y, fold.held_out, fold.train_objects)
        rows.append({"held_out": fold.held_out, "decodability": d, "retrieval": r, "alpha": a,
                     "ceiling": decodability_ceiling(Y, fold.held_out, fold.train_objects)})
    dec = [r["decodability"] for r in rows]
    ret = [r["retrieval"] for r in rows]
    return LayerProbe(layer=layer, decodability=float(np.mean(dec)), decodability_sem=_sem(dec),
                      retrieval=float(np.mean(ret)), retrieval_sem=_sem(ret), chance=1.0 / K, n_objects=K,
                      n_frames=int(X.shape[0]), alpha=float(np.median([r["alpha"] for r in rows])),
                      ceiling=float(np.mean([r["ceiling"] for r in rows])), folds=rows)


def _inner_alpha(stats: _GroupStats, X: np.ndarray, labels: np.ndarray, Y: np.ndarray,
                 train_objects: Sequence[int], alphas: Sequence[float]) -> float:
    """The alpha with the best mean decodability over an inner leave-one-object-out on ``train_objects``."""
    if len(alphas) == 1:
        return float(alphas[0])
    scores = np.zeros(len(alphas))
    for held in train_objects:
        inner = [j for j in train_objects if j != held]
        solver = stats.solver(inner)
        test = labels == held
        for i, a in enumerate(alphas):
            pred = _predict(solver, stats, inner, X[test], Y, a)
            c = Y[inner].mean(0)
            scores[i] += float(_cos(pred - c, (Y[held] - c)[None])[:, 0].mean())
    return float(alphas[int(np.argmax(scores))])


def probe_layers(feats: np.ndarray, labels: np.ndarray, Y: np.ndarray, layers: Sequence[int] | None = None,
                 alphas: Sequence[float] = ALPHAS, alpha: float | None = None) -> list[LayerProbe]:
    """``probe_layer`` for each layer of ``feats [N, L, d]`` (layer numbers default to 0..L-1)."""
    from tqdm import tqdm

    layers = list(range(feats.shape[1])) if layers is None else list(layers)
    return [probe_layer(feats[:, i], labels, Y, layer=lay, alphas=alphas, alpha=alpha)
            for i, lay in enumerate(tqdm(layers, desc="probe layers", disable=None, leave=False))]


def descriptor(geo: np.ndarray) -> np.ndarray:
    """The probe's target descriptor of teacher features ``[J, D]``: each row L2-normalised, flattened."""
    geo = np.asarray(geo, np.float64)
    geo = geo.reshape(1, -1) if geo.ndim == 1 else geo.reshape(geo.shape[0], -1)
    return (geo / np.maximum(np.linalg.norm(geo, axis=1, keepdims=True), 1e-12)).reshape(-1)


def mask_target_phrase(instruction: str, phrase: str, replacement: str = CONTROL_PHRASE) -> str:
    """The instruction with the target phrase (and a leading article) replaced by ``replacement``.

    ``mask_target_phrase("pick up the alphabet soup and place it in the basket", "alphabet soup")``
    gives ``"pick up the object and place it in the basket"``. An absent phrase leaves it unchanged.
    """
    core = re.sub(r"^(the|a|an)\s+", "", phrase.strip(), flags=re.I)
    if not core:
        return instruction
    pattern = r"\b(?:(?:the|a|an)\s+)?" + r"\s+".join(re.escape(w) for w in core.split()) + r"\b"
    return re.sub(pattern, replacement, instruction, count=1, flags=re.I)
