"""Layer-wise linear probes (the seed's §IV-D): is the target's geometry linearly decodable from a layer?

    mindvla probe layerwise --runs runs/A0 runs/A6 --suite libero_object \\
        --demos demos/libero_object --supervision supervision/libero_object --out results/probe

Protocol, per run and per layer (each model frozen, eval mode):

- samples: frames of the suite's demos whose active target (temporal assignment ``m_t``) is the
  task's first target (``target="first"``; ``"active"`` uses every frame's active target); each frame's
  feature is the mean of the visual (image) tokens of the current step at that layer's output;
- target descriptor: the target's geometric teacher feature ``geo/<target>`` ``[J, D]`` from the
  supervision cache, each teacher layer L2-normalised, flattened to ``[J * D]``; one target id is one
  object (ids are geometry hashes, so tasks naming the same object share it);
- K-fold leave-one-object-out over the K target objects: a ridge probe (closed form) fitted on the
  frames of K-1 objects (each object weighing the same) predicts the descriptor of the held-out
  object's frames. The ridge strength is ``lambda = alpha * trace(G) / d`` (``G`` the centred Gram
  matrix of the training features) with
  ``alpha`` picked from ``ALPHAS`` by an inner cross-validation on the K-1 training objects only
  (``INNER_FOLDS`` = 3 held-out groups of objects; criterion: the inner decodability), or fixed with
  ``alpha=``. The linear algebra runs in torch float64 on ``device`` (one eigendecomposition of the
  d x d Gram matrix per fit; at d = 1024 about 90 s per layer on one busy CPU core, seconds on a GPU);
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

import csv
import io
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from mindvla.data.dataset import resize_images
from mindvla.errors import UserError
from mindvla.formats.hdf5 import STATE_KEYS, DemoFile, list_demo_files
from mindvla.policies.learned import load_policy
from mindvla.runs import atomic_path, atomic_write_text
from mindvla.supervision.store import SupervisionStore

# Ridge strengths, relative to trace(G)/d of the training features (inner CV picks one per fold).
ALPHAS: tuple[float, ...] = (1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)
INNER_FOLDS = 3  # held-out groups of training objects in the inner CV that picks alpha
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
#
# Each training object weighs the same in the fit (its frames weighted 1 / n_k), so the intercept is the
# training objects' mean descriptor c, the centre the scores use, and a probe that ignores its features
# scores exactly 0. The regression target is constant per object (every frame of object k has
# descriptor y_k): with per-object feature means m_k and Gram matrices, the centred weighted Gram is
# G = sum_k X_k^T X_k / n_k - K_tr mu mu^T (mu = mean of the m_k) and the cross-covariance is
# A @ Y_obj with A = [m_k - mu] (d x K_tr). A centred prediction is B @ (Y_tr - c) with
# B = (X - mu) (G + lam I)^-1 A (rows of B sum to 0), so every cosine needs only the K x K descriptor
# Gram matrix: no D-sized product.


class _GroupStats:
    """Per-object sufficient statistics of one layer's features (torch float64 on ``device``)."""

    def __init__(self, X: Any, labels: np.ndarray, n_objects: int, device: Any = "cpu"):

        X = torch.as_tensor(np.asarray(X), dtype=torch.float64, device=device)  # [N, d]
        lab = torch.as_tensor(labels, device=device)
        self.X, self.labels, self.d = X, labels, X.shape[1]
        n = torch.bincount(lab, minlength=n_objects).to(torch.float64).clamp(min=1)  # [K]
        s = torch.zeros(n_objects, self.d, dtype=torch.float64, device=device).index_add_(0, lab, X)
        self.m = s / n[:, None]  # [K, d] per-object feature means
        self.g = torch.stack([X[lab == k].T @ X[lab == k] / n[k] for k in range(n_objects)])  # [K, d, d]

    def solver(self, objects: Sequence[int]) -> _RidgeSolver:
        idx = list(objects)
        mu = self.m[idx].mean(0)  # [d]
        G = self.g[idx].sum(0) - len(idx) * torch_outer(mu, mu)  # centred, object-weighted Gram [d, d]
        A = (self.m[idx] - mu).T  # [d, K_tr]
        return _RidgeSolver(G, A, mu)


def torch_outer(a: Any, b: Any) -> Any:
    return a[:, None] * b[None, :]


class _RidgeSolver:
    """Closed-form ridge (targets constant per object) for every alpha from one eigendecomposition."""

    def __init__(self, G: Any, A: Any, mu: Any):

        evals, V = torch.linalg.eigh(G)
        self.evals = evals.clamp(min=0.0)  # [d]
        self.V = V  # [d, d]
        self.VtA = V.T @ A  # [d, K_tr]
        self.mu = mu
        self.scale = max(float(self.evals.sum()) / len(self.evals), 1e-12)  # trace(G)/d

    def centred_coefs(self, X: Any, alphas: Sequence[float]) -> list[Any]:
        """Per alpha ``[N, K_tr]`` coefficients B: the prediction centred by c is ``B @ (Y_tr - c)``."""
        Z = (X - self.mu) @ self.V  # [N, d]
        return [(Z / (self.evals + a * self.scale)) @ self.VtA for a in alphas]


def _centred_gram(YY: Any, train_objects: Sequence[int]) -> Any:
    """``(Y - c)(Y - c)^T`` [K, K] from ``YY = Y Y^T``, c = mean of the training objects' descriptors."""
    tr = list(train_objects)
    yc = YY[:, tr].mean(1)  # [K] = Y c
    return YY - yc[:, None] - yc[None, :] + YY[tr][:, tr].mean()


def _cosines(Bt: Any, M: Any, train_objects: Sequence[int]) -> Any:
    """``[N, K]`` cosines of the centred predictions ``Bt @ (Y_tr - c)`` with every centred descriptor."""

    tr = list(train_objects)
    num = Bt @ M[tr]  # [N, K]
    pn = ((Bt @ M[tr][:, tr]) * Bt).sum(1).clamp(min=0).sqrt()  # [N]
    yn = torch.diagonal(M).clamp(min=0).sqrt()  # [K]
    return num / (pn[:, None] * yn[None, :]).clamp(min=1e-12)


def score_fold(pred: np.ndarray, Y: np.ndarray, held_out: int, train_objects: Sequence[int]) -> tuple[float, float]:
    """(decodability, retrieval accuracy) of explicit predictions ``pred [N, D]`` of object ``held_out``.

    Descriptors and predictions are centred by the unweighted mean of the training objects' descriptors;
    retrieval is top-1 among all K rows of ``Y``. (The probe itself computes the same in K-space.)
    """
    c = Y[list(train_objects)].mean(0)
    a, b = pred - c, Y - c
    sims = (a @ b.T) / np.maximum(np.linalg.norm(a, axis=1, keepdims=True) * np.linalg.norm(b, axis=1)[None], 1e-12)
    return float(sims[:, held_out].mean()), float((sims.argmax(1) == held_out).mean())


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


def inner_groups(train_objects: Sequence[int], n_groups: int) -> list[list[int]]:
    """Training objects split round-robin into ``min(n_groups, K_tr)`` held-out groups for the inner CV."""
    g = max(1, min(n_groups, len(train_objects)))
    return [list(train_objects[i::g]) for i in range(g)]


def probe_layer(X: np.ndarray, labels: np.ndarray, Y: np.ndarray, layer: int = 0,
                alphas: Sequence[float] = ALPHAS, alpha: float | None = None, inner_folds: int = INNER_FOLDS,
                device: Any = "cpu") -> LayerProbe:
    """Leave-one-object-out ridge probe of descriptors ``Y [K, D]`` from features ``X [N, d]``.

    ``labels [N]`` gives each frame's object index in ``0..K-1``. ``alpha`` fixes the ridge strength;
    otherwise it is chosen per fold by an inner cross-validation over the K-1 training objects, split
    into ``inner_folds`` held-out groups (``inner_folds >= K-1``: inner leave-one-object-out).
    """

    X = np.asarray(X)
    Y = np.asarray(Y, np.float64)
    labels = np.asarray(labels, np.int64)
    K = Y.shape[0]
    if X.ndim != 2 or labels.shape != (X.shape[0],):
        raise ProbeError(f"features must be [N, d] with N labels, got {X.shape} and {labels.shape}")
    missing = sorted(set(range(K)) - set(labels.tolist()))
    if missing:
        raise ProbeError(f"objects {missing} have no frames")
    stats = _GroupStats(X, labels, K, device)
    Yt = torch.as_tensor(Y, dtype=torch.float64, device=stats.X.device)
    YY = Yt @ Yt.T  # [K, K]
    rows = []
    for fold in leave_one_object_out(K):
        if alpha is not None:
            a = float(alpha)
        elif len(alphas) == 1:
            a = float(alphas[0])
        else:
            a = _inner_alpha(stats, YY, fold.train_objects, alphas, inner_folds)
        test = torch.as_tensor(labels == fold.held_out, device=stats.X.device)
        Bt = stats.solver(fold.train_objects).centred_coefs(stats.X[test], [a])[0]
        sims = _cosines(Bt, _centred_gram(YY, fold.train_objects), fold.train_objects)  # [n, K]
        rows.append({"held_out": fold.held_out, "decodability": float(sims[:, fold.held_out].mean()),
                     "retrieval": float((sims.argmax(1) == fold.held_out).double().mean()), "alpha": a,
                     "ceiling": decodability_ceiling(Y, fold.held_out, fold.train_objects)})
    dec = [r["decodability"] for r in rows]
    ret = [r["retrieval"] for r in rows]
    return LayerProbe(layer=layer, decodability=float(np.mean(dec)), decodability_sem=_sem(dec),
                      retrieval=float(np.mean(ret)), retrieval_sem=_sem(ret), chance=1.0 / K, n_objects=K,
                      n_frames=int(X.shape[0]), alpha=float(np.median([r["alpha"] for r in rows])),
                      ceiling=float(np.mean([r["ceiling"] for r in rows])), folds=rows)


def _inner_alpha(stats: _GroupStats, YY: Any, train_objects: Sequence[int], alphas: Sequence[float],
                 inner_folds: int) -> float:
    """The alpha with the best mean inner decodability (over held-out objects) on ``train_objects``."""

    scores = np.zeros(len(alphas))
    for group in inner_groups(list(train_objects), inner_folds):
        inner = [j for j in train_objects if j not in group]
        if len(inner) < 2:
            continue
        M = _centred_gram(YY, inner)
        test = torch.as_tensor(np.isin(stats.labels, group), device=stats.X.device)
        lab = torch.as_tensor(stats.labels, device=stats.X.device)[test]
        for i, Bt in enumerate(stats.solver(inner).centred_coefs(stats.X[test], alphas)):
            sims = _cosines(Bt, M, inner)
            scores[i] += sum(float(sims[lab == k, k].mean()) for k in group)
    return float(alphas[int(np.argmax(scores))])


def probe_layers(feats: np.ndarray, labels: np.ndarray, Y: np.ndarray, layers: Sequence[int] | None = None,
                 alphas: Sequence[float] = ALPHAS, alpha: float | None = None, inner_folds: int = INNER_FOLDS,
                 device: Any = "cpu") -> list[LayerProbe]:
    """``probe_layer`` for each layer of ``feats [N, L, d]`` (layer numbers default to 0..L-1)."""

    layers = list(range(feats.shape[1])) if layers is None else list(layers)
    return [probe_layer(feats[:, i], labels, Y, layer=lay, alphas=alphas, alpha=alpha, inner_folds=inner_folds,
                        device=device)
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


# ---------------------------------------------------------------- samples: demo frames and their targets


@dataclass
class ProbeEpisode:
    task: str
    demo: str
    language: str
    control_language: str  # the target phrase replaced by CONTROL_PHRASE
    images: np.ndarray  # [n_cams, T, s, s, 3] uint8
    raw_state: np.ndarray  # [T, S]
    frames: np.ndarray  # [n] frame indices used as samples
    labels: np.ndarray  # [n] object index of each sample


@dataclass
class ProbeSamples:
    """The probe's frames: episodes, per-sample object labels, object names and descriptors."""

    episodes: list[ProbeEpisode]
    objects: list[str]  # K object names
    descriptors: np.ndarray  # [K, J * D]

    @property
    def labels(self) -> np.ndarray:
        return np.concatenate([ep.labels for ep in self.episodes])

    @property
    def n_frames(self) -> int:
        return int(sum(len(ep.frames) for ep in self.episodes))


def object_name(store: Any, target_id: str) -> str:
    """The probe's object identity of a target: its id (supervision ids are content hashes of the target's
    geometry, so one object named by several tasks, or identical instances, share one id)."""
    return target_id


def target_phrase(store: Any, task: str, index: int, target_id: str) -> str | None:
    """The instruction phrase naming target ``index`` of ``task`` (task ``phrases`` or target ``phrase``)."""
    phrases = store.task(task).get("phrases")
    if isinstance(phrases, list) and index < len(phrases) and isinstance(phrases[index], str):
        return phrases[index]
    info = store.index["targets"].get(target_id, {})
    return info.get("phrase") if isinstance(info.get("phrase"), str) else None


def collect_samples(demo_dir: str | Path, supervision: str | Path, cameras: Sequence[str], image_size: int,
                    target: str = "first", stride: int = 2, demos_per_task: int | None = 10,
                    max_frames_per_object: int | None = 400, seed: int = 0) -> ProbeSamples:
    """The suite's demo frames whose active target is the task's first (``"active"``: any) target.

    Demos that fail the phase-consistency check (or lack an assignment) are skipped. Frames are every
    ``stride``-th step; an object with more than ``max_frames_per_object`` frames keeps an evenly
    spaced subset. Each object's descriptor is ``descriptor(geo_canonical(target))``.
    """

    if target not in ("first", "active"):
        raise ProbeError(f"target must be 'first' or 'active', got {target!r}")
    if stride < 1:
        raise ProbeError(f"stride must be >= 1, got {stride}")
    store = SupervisionStore(supervision)
    objects: dict[str, list[str]] = {}  # object name -> target ids
    raw: list[tuple[str, str, str, str, np.ndarray, np.ndarray, np.ndarray, list[str]]] = []
    for path in list_demo_files(demo_dir):
        task = path.stem
        if not store.has(task) or not store.targets(task):
            continue
        tids = store.targets(task)
        phrase = target_phrase(store, task, 0, tids[0])
        with DemoFile(path) as f:
            language = f.language
            control = mask_target_phrase(language, phrase) if phrase else language
            for name in f.demo_names()[:demos_per_task]:
                if not store.phase_ok(task, name):
                    continue
                try:
                    m = store.assignment(task, name)
                except UserError:
                    continue
                steps = np.arange(0, len(m), stride)
                keep = steps[m[steps] == 0] if target == "first" else steps[m[steps] >= 0]
                if not len(keep):
                    continue
                g = f.data[name]
                imgs = np.stack([resize_images(f.frames(name, c), image_size) for c in cameras])
                state = np.concatenate([np.asarray(g["obs"][k]).reshape(len(m), -1) for k in STATE_KEYS], -1)
                idx = m[keep]
                names = [object_name(store, tids[int(i)]) for i in idx]
                for i in np.unique(idx):
                    objects.setdefault(object_name(store, tids[int(i)]), [])
                    if tids[int(i)] not in objects[object_name(store, tids[int(i)])]:
                        objects[object_name(store, tids[int(i)])].append(tids[int(i)])
                raw.append((task, name, language, control, imgs, state.astype(np.float32), keep, names))
    if not raw:
        raise ProbeError(f"{supervision}: no demo frame of {demo_dir} has an active target to probe")
    order = sorted(objects)
    if len(order) < 3:
        raise ProbeError(f"{supervision}: the probe needs at least 3 distinct target objects, the demos have "
                         f"{len(order)} ({', '.join(order)})")
    index = {o: k for k, o in enumerate(order)}
    Y = np.stack([np.mean([descriptor(store.geo_canonical(t)) for t in objects[o]], 0) for o in order])
    episodes = [ProbeEpisode(task, name, lang, ctl, imgs, state, keep, np.array([index[n] for n in names]))
                for task, name, lang, ctl, imgs, state, keep, names in raw]
    if max_frames_per_object:
        _cap_frames(episodes, len(order), max_frames_per_object)
    return ProbeSamples([ep for ep in episodes if len(ep.frames)], order, Y)


def _cap_frames(episodes: list[ProbeEpisode], K: int, cap: int) -> None:
    """Keep an evenly spaced subset of at most ``cap`` frames per object (in episode order)."""
    for k in range(K):
        pos = [(e, i) for e, ep in enumerate(episodes) for i in np.flatnonzero(ep.labels == k)]
        if len(pos) <= cap:
            continue
        keep = {pos[j] for j in np.linspace(0, len(pos) - 1, cap).round().astype(int)}
        for e, ep in enumerate(episodes):
            sel = np.array([ep.labels[i] != k or (e, i) in keep for i in range(len(ep.frames))], bool)
            ep.frames, ep.labels = ep.frames[sel], ep.labels[sel]


# ---------------------------------------------------------------- features: mean visual token per layer


def visual_token_means(model: Any, batch: dict[str, Any]) -> Any:
    """``[B, n_layer, E]``: per block output, the mean of the last window step's visual tokens.

    Visual tokens are the camera latents and CLS tokens of ``step_layout``'s ``visual`` slice, the tokens
    L_geo pools; block j's output is ``hidden_states[j + 1]``.
    """

    with torch.no_grad():
        out = model(batch, heads=False)
    B, T = batch["images"].shape[:2]
    S, vis = model.tokens_per_step, model.slices["visual"]
    return torch.stack([h.view(B, T, S, -1)[:, -1, vis].float().mean(1) for h in out.hidden_states[1:]], 1)


def _windows(policy: Any, ep: ProbeEpisode, frames: np.ndarray, control: bool) -> dict[str, Any]:
    """The model inputs for the windows ending at ``frames`` of ``ep`` (as in training and the policy)."""

    T = policy.config.model.history
    steps = frames[:, None] - T + 1 + np.arange(T)[None]  # [n, T]
    valid = steps >= 0
    steps = np.maximum(steps, 0)
    imgs = torch.from_numpy(ep.images[:, steps]).permute(1, 2, 0, 5, 3, 4).float().div_(255.0)  # [n, T, C, 3, s, s]
    state = torch.from_numpy(policy.stats.state.normalize(ep.raw_state)[steps]).float()
    ids, mask = policy.tokenizer.encode([ep.control_language if control else ep.language],
                                        policy.config.model.max_text_tokens)
    n = len(frames)
    batch = {"images": imgs, "state": state, "valid": torch.from_numpy(valid),
             "text": ids.expand(n, -1), "text_mask": mask.expand(n, -1)}
    return {k: v.to(policy.device) for k, v in batch.items()}


def extract_features(policy: Any, samples: ProbeSamples, control: bool = False, batch_size: int = 32) -> np.ndarray:
    """``[N, n_layer, E]`` float32 features of every sample (frozen model, eval mode, no gradients)."""

    model = policy.model.eval()
    feats = []
    total = samples.n_frames
    with tqdm(total=total, desc="probe features" + (" (control)" if control else ""), unit="frame",
              disable=None, leave=False) as bar:
        for ep in samples.episodes:
            for i in range(0, len(ep.frames), batch_size):
                fr = ep.frames[i:i + batch_size]
                feats.append(visual_token_means(model, _windows(policy, ep, fr, control)).cpu().numpy())
                bar.update(len(fr))
    return np.concatenate(feats, 0).astype(np.float32)


# ---------------------------------------------------------------- the command


ROW_FIELDS = ("run", "condition", "layer", "aligned", "decodability", "decodability_sem", "retrieval",
              "retrieval_sem", "chance", "ceiling", "alpha", "n_objects", "n_frames")
FOLD_FIELDS = ("run", "condition", "layer", "held_out", "decodability", "retrieval", "alpha", "ceiling")


def run_labels(run_dirs: Sequence[str | Path]) -> list[str]:
    """Short unique names: the run dir's name, with its parent's where two names collide."""
    paths = [Path(r).resolve() for r in run_dirs]
    names = [p.name for p in paths]
    return [f"{p.parent.name}/{p.name}" if names.count(p.name) > 1 else p.name for p in paths]


def probe_run(run_dir: str | Path, demos: str | Path, supervision: str | Path, *, label: str | None = None,
              device: str = "cpu", samples: ProbeSamples | None = None, target: str = "first", stride: int = 2,
              demos_per_task: int | None = 10, max_frames_per_object: int | None = 400, alpha: float | None = None,
              batch_size: int = 32) -> tuple[list[dict[str, Any]], list[dict[str, Any]], ProbeSamples]:
    """Probe one run's frozen model in both conditions: (rows per condition and layer, fold rows, samples)."""

    policy = load_policy(run_dir, device=device)
    m = policy.config.model
    if samples is None:
        samples = collect_samples(demos, supervision, m.cameras, m.image_size, target=target, stride=stride,
                                  demos_per_task=demos_per_task, max_frames_per_object=max_frames_per_object)
    label = label or Path(run_dir).name
    aligned = set(m.align_layers) if policy.config.objective.use_geo else set()
    labels = samples.labels
    rows, folds = [], []
    for condition in CONDITIONS:
        feats = extract_features(policy, samples, control=condition == "control", batch_size=batch_size)
        for r in probe_layers(feats, labels, samples.descriptors, alpha=alpha, device=device):
            rows.append({"run": label, "condition": condition, "layer": r.layer, "aligned": int(r.layer in aligned),
                         "decodability": r.decodability, "decodability_sem": r.decodability_sem,
                         "retrieval": r.retrieval, "retrieval_sem": r.retrieval_sem, "chance": r.chance,
                         "ceiling": r.ceiling, "alpha": r.alpha, "n_objects": r.n_objects, "n_frames": r.n_frames})
            for f in r.folds:
                folds.append({"run": label, "condition": condition, "layer": r.layer,
                              "held_out": samples.objects[f["held_out"]], "decodability": f["decodability"],
                              "retrieval": f["retrieval"], "alpha": f["alpha"], "ceiling": f["ceiling"]})
    return rows, folds, samples


def probe_layerwise(runs: Sequence[str | Path], suite: str, demos: str | Path, supervision: str | Path,
                    out: str | Path | None = None, *, device: str = "cpu", target: str = "first", stride: int = 2,
                    demos_per_task: int | None = 10, max_frames_per_object: int | None = 400,
                    alpha: float | None = None, batch_size: int = 32) -> dict[str, Path]:
    """``mindvla probe layerwise``: probe every run, write the CSVs and the figure; returns their paths.

    ``out`` defaults to ``RUN/probe/<suite>`` for a single run.
    """

    if not runs:
        raise ProbeError("no runs to probe")
    if out is None:
        if len(runs) > 1:
            raise ProbeError("probing several runs needs --out DIR")
        out = Path(runs[0]) / "probe" / suite
    out = Path(out)
    # a parent dir holding <suite>/ (demos/, supervision/ of several suites) resolves to the suite's dir
    demos = Path(demos) / suite if (Path(demos) / suite).is_dir() else Path(demos)
    supervision = Path(supervision) / suite if (Path(supervision) / suite).is_dir() else Path(supervision)
    labels = run_labels(runs)
    rows: list[dict[str, Any]] = []
    folds: list[dict[str, Any]] = []
    cache: dict[tuple[Any, ...], ProbeSamples] = {}
    paths: dict[str, Path] = {}
    for run, label in zip(runs, labels):
        from mindvla.config import load_config

        m = load_config(Path(run) / "config.json").model
        key = (tuple(m.cameras), m.image_size)
        r_rows, r_folds, samples = probe_run(
            run, demos, supervision, label=label, device=device, samples=cache.get(key), target=target,
            stride=stride, demos_per_task=demos_per_task, max_frames_per_object=max_frames_per_object,
            alpha=alpha, batch_size=batch_size)
        cache[key] = samples
        rows += r_rows
        folds += r_folds
        paths[label] = out / f"{label.replace('/', '_')}.csv"
        atomic_write_text(paths[label], _csv(r_rows, ROW_FIELDS))
    paths["csv"] = out / "layerwise.csv"
    paths["folds"] = out / "layerwise_folds.csv"
    paths["png"] = out / "layerwise.png"
    atomic_write_text(paths["csv"], _csv(rows, ROW_FIELDS))
    atomic_write_text(paths["folds"], _csv(folds, FOLD_FIELDS))
    plot_layerwise(rows, paths["png"], title=f"{suite}: {len(samples.objects)} objects, leave-one-object-out")
    return paths


def _csv(rows: Sequence[dict[str, Any]], fields: Sequence[str]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fields, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items() if k in fields})
    return buf.getvalue()


def plot_layerwise(rows: Sequence[dict[str, Any]], path: str | Path, title: str = "") -> Path:
    """Two panels (decodability, retrieval by layer): one colour per run, dashed = control, bands = +-1 s.e.m.,
    stars on the layers aligned by L_geo, a dotted line at retrieval chance."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker


    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    runs = list(dict.fromkeys(r["run"] for r in rows))
    colours = plt.get_cmap("tab10")
    panels = (("decodability", "geometry decodability (centred cosine)"),
              ("retrieval", "target association (top-1 retrieval)"))
    for ax, (metric, ylabel) in zip(axes, panels):
        for i, run in enumerate(runs):
            for condition, style in zip(CONDITIONS, ("-", "--")):
                rs = sorted((r for r in rows if r["run"] == run and r["condition"] == condition),
                            key=lambda r: r["layer"])
                if not rs:
                    continue
                x = np.array([r["layer"] for r in rs])
                y = np.array([r[metric] for r in rs])
                e = np.nan_to_num(np.array([r[f"{metric}_sem"] for r in rs]))
                name = run if condition == "instruction" else f"{run} (target masked)"
                ax.plot(x, y, style, color=colours(i % 10), label=name)
                ax.fill_between(x, y - e, y + e, color=colours(i % 10), alpha=0.15, linewidth=0)
                star = np.array([bool(r["aligned"]) for r in rs])
                if condition == "instruction" and star.any():
                    ax.plot(x[star], y[star], "*", color=colours(i % 10), markersize=11)
        if metric == "retrieval" and rows:
            ax.axhline(rows[0]["chance"], color="grey", linestyle=":", linewidth=1, label="chance")
        ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
        ax.set_xlabel("layer (block index)")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title + "  (* = layer aligned by L_geo)")
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return path
