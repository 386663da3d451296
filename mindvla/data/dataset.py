"""Training windows over LIBERO-layout demos, joined with an optional supervision directory.

Everything is loaded into memory once (images as uint8, resized to ``model.image_size``); a sample is
the history window ending at step ``t`` of one demo, indexed by (file, demo, t). ``batch_for_step``
makes the batch of an optimiser step a pure function of (seed, step, rank): the data order is an
epoch-wise permutation seeded by (seed, epoch) and the augmentation is seeded by (seed, step, rank),
so a resumed run sees exactly the batches an uninterrupted one would.

Batch (B windows, T = model.history steps, torch tensors)::

    images        [B, T, n_cams, 3, H, W] float in [0, 1]   cameras in model.cameras order
    future_images [B, T, n_cams, 3, H, W]                   frame t + model.future_offset (clamped)
    dyn_mask      [B, T, n_cams, H, W] float 0/1            dynamic regions per camera (see below)
    state         [B, T, S] normalised                      concat(obs/ee_states, obs/gripper_states)
    text, text_mask [B, L] long / bool
    valid         [B, T] bool                               False = padding before the episode start
    actions       [B, T, chunk, A] normalised               the chunk starting at each step
    action_mask   [B, T, chunk] bool                        False past the episode end / on padding
  with supervision (and the matching objective switched on)
    tri_target [B, T, 3, C, h, w], tri_valid [B, T]        active target's VAE latent
    geo_target [B, T, J, D], geo_valid [B, T]              objective.geo_target features

Padding steps repeat the episode's first frame (valid False); chunk entries past the end repeat the
last action (action_mask False). The dynamic-region mask of ``cameras[0]`` is the supervision's ``dyn``
(resized, nearest) where present; every other camera, and every camera without supervision, uses a
frame-difference mask: mean absolute RGB difference between the future and the current frame above
``DYN_THRESHOLD`` (in [0, 1] units), dilated by a ``DYN_DILATE`` x ``DYN_DILATE`` max filter.
Random-shift augmentation (DrQ: replicate-pad by ``image_size // 16`` and crop back) moves the current
frame, the future frame and the mask of one camera by the same offset across the window.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from mindvla.config import Config
from mindvla.data.normalize import Stats, compute_stats
from mindvla.errors import UserError
from mindvla.formats.hdf5 import STATE_KEYS, DemoFile, DemoFileError, list_demo_files
from mindvla.model.text import WordTokenizer
from mindvla.model.text import make_tokenizer as make_text_tokenizer

DYN_THRESHOLD = 0.05  # frame-difference threshold of the fallback dynamic-region mask
DYN_DILATE = 5  # max-filter size that dilates it


class DatasetError(UserError, ValueError):
    """Demos and supervision that cannot be trained on together; one line for the user."""


# ---------------------------------------------------------------- images and text


def resize_images(images: np.ndarray, size: int, chunk: int = 256) -> np.ndarray:
    """``[N, H, W, 3]`` uint8 -> ``[N, size, size, 3]`` uint8 (bilinear, antialiased); training and
    the policy both use this, so a sim frame of any size is seen exactly as the demos were."""
    images = np.asarray(images)
    if images.shape[1] == size and images.shape[2] == size:
        return np.ascontiguousarray(images, dtype=np.uint8)
    out = np.empty((images.shape[0], size, size, 3), np.uint8)
    for i in range(0, images.shape[0], chunk):
        x = torch.from_numpy(np.ascontiguousarray(images[i:i + chunk])).permute(0, 3, 1, 2).float()
        y = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
        out[i:i + chunk] = y.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
    return out


def frame_difference_mask(frames: np.ndarray, offset: int) -> np.ndarray:
    """``[T, H, W, 3]`` uint8 -> ``[T, H, W]`` bool: |frame[t+offset] - frame[t]| > DYN_THRESHOLD, dilated."""
    x = torch.from_numpy(frames).float() / 255.0  # [T, H, W, 3]
    T = x.shape[0]
    fut = x[torch.clamp(torch.arange(T) + offset, max=T - 1)]
    diff = (fut - x).abs().mean(-1, keepdim=True).permute(0, 3, 1, 2)  # [T, 1, H, W]
    mask = (diff > DYN_THRESHOLD).float()
    mask = F.max_pool2d(mask, DYN_DILATE, stride=1, padding=DYN_DILATE // 2)
    return mask[:, 0].bool().numpy()


def make_tokenizer(cfg: Config, texts: Sequence[str]) -> Any:
    """WordTokenizer built from ``texts`` (model.text="small") or the local CLIP tokenizer (``"clip"``)."""
    return make_text_tokenizer(cfg.model.text, cfg.model.text_path, sorted(set(texts)))


def vocab_size(tokenizer: Any) -> int | None:
    """The vocabulary size the model's text embedding needs (None for CLIP, whose model brings its own)."""

    return tokenizer.vocab_size if isinstance(tokenizer, WordTokenizer) else None


# ---------------------------------------------------------------- loading and validation


@dataclass
class Episode:
    """One demo in memory, ready to cut windows from."""

    file: Path
    task: str  # file stem, the supervision task key
    demo: str  # data/<demo>
    language: str
    images: np.ndarray  # [n_cams, T, s, s, 3] uint8
    raw_actions: np.ndarray  # [T, A] float32 (raw units)
    raw_state: np.ndarray  # [T, S] float32
    actions: np.ndarray | None = None  # [T, A] normalised
    state: np.ndarray | None = None  # [T, S] normalised
    dyn: np.ndarray | None = None  # [n_cams, T, s, s] bool
    text_ids: torch.Tensor | None = None  # [L]
    text_mask: torch.Tensor | None = None  # [L]
    target_idx: np.ndarray | None = None  # [T] index into the dataset's target tables, -1 = none
    geo_frames: np.ndarray | None = None  # [T, J, D] float16 (geo_target scene / crop)
    geo_frame_ok: np.ndarray | None = None  # [T] bool
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.raw_actions.shape[0])


def _check_finite(path: Path, name: str, key: str, x: np.ndarray) -> None:
    if not np.isfinite(x).all():
        bad = np.argwhere(~np.isfinite(x))[0]
        raise DemoFileError(f"{path}: data/{name}/{key} has non-finite values (NaN/inf), first at step {bad[0]}")


def read_episodes(path: Path, cameras: Sequence[str], image_size: int,
                  state_keys: Sequence[str] = STATE_KEYS) -> list[Episode]:
    """Read and validate every demo of one task file."""
    with DemoFile(path) as f:
        names = f.demo_names()
        if not names:
            raise DemoFileError(f"{path}: data/ holds no demo_* groups")
        language = f.language
        out = []
        for name in names:
            g = f.data[name]
            if "obs" not in g:
                raise DemoFileError(f"{path}: data/{name} has no 'obs' group")
            actions = np.asarray(f.require(name, "actions"))
            if actions.ndim != 2 or actions.shape[0] < 1 or actions.dtype.kind not in "fiu":
                raise DemoFileError(f"{path}: data/{name}/actions must be a numeric [T, A] array, got "
                                    f"shape {list(actions.shape)} {actions.dtype}")
            _check_finite(path, name, "actions", actions)
            T = actions.shape[0]
            imgs = []
            for cam in cameras:
                if cam not in g["obs"]:
                    raise DemoFileError(f"{path}: data/{name}/obs has no '{cam}' (model.cameras wants "
                                        f"{', '.join(cameras)})")
                ds = g["obs"][cam]
                if ds.ndim != 4 or ds.shape[-1] != 3 or ds.dtype != np.uint8 or ds.shape[0] != T:
                    raise DemoFileError(f"{path}: data/{name}/obs/{cam} must be [T={T}, H, W, 3] uint8, got "
                                        f"{list(ds.shape)} {ds.dtype}")
                imgs.append(resize_images(f.frames(name, cam), image_size))
            parts = []
            for key in state_keys:
                if key not in g["obs"]:
                    raise DemoFileError(f"{path}: data/{name}/obs has no '{key}' (the state is "
                                        f"{' + '.join(state_keys)})")
                x = np.asarray(g["obs"][key])
                if x.shape[0] != T or x.dtype.kind not in "fiu":
                    raise DemoFileError(f"{path}: data/{name}/obs/{key} must be numeric with {T} steps, got "
                                        f"{list(x.shape)} {x.dtype}")
                _check_finite(path, name, f"obs/{key}", x)
                parts.append(x.reshape(T, -1).astype(np.float32))
            out.append(Episode(file=path, task=path.stem, demo=name, language=language,
                               images=np.stack(imgs), raw_actions=actions.astype(np.float32),
                               raw_state=np.concatenate(parts, -1)))
    return out


def load_episodes(demo_dir: str | Path, cameras: Sequence[str], image_size: int) -> list[Episode]:
    """All demos of every ``*.hdf5`` in ``demo_dir``, validated (one error line naming the file)."""
    files = list_demo_files(demo_dir)
    stems: dict[str, Path] = {}
    for p in files:
        if p.stem in stems:
            raise DemoFileError(f"{p}: task name {p.stem!r} also used by {stems[p.stem]} (task keys are file stems)")
        stems[p.stem] = p
    episodes: list[Episode] = []
    first: Episode | None = None
    for p in tqdm(files, desc="load demos", unit="file", disable=None, leave=False):
        eps = read_episodes(p, cameras, image_size)
        for ep in eps:
            if first is None:
                first = ep
            for what, a, b in (("action", ep.raw_actions, first.raw_actions),
                               ("state", ep.raw_state, first.raw_state)):
                if a.shape[1] != b.shape[1]:
                    raise DemoFileError(f"{p}: data/{ep.demo} has {what} dim {a.shape[1]}, but "
                                        f"{first.file.name} data/{first.demo} has {b.shape[1]}")
        episodes.extend(eps)
    return episodes


# ---------------------------------------------------------------- supervision join


def pool_latent(lat: np.ndarray, shape: Sequence[int], source: str) -> np.ndarray:
    """Area-pool a ``[3, C, h, w]`` latent to ``shape`` when the grid divides evenly, else DatasetError."""
    lat = np.asarray(lat, np.float32)
    v, c, h, w = shape
    if lat.ndim != 4 or lat.shape[0] != v or lat.shape[1] != c:
        raise DatasetError(f"{source}: latent shape {list(lat.shape)} does not match model.latent_shape "
                           f"{list(shape)} (views and channels must be equal)")
    H, W = lat.shape[2:]
    if (H, W) == (h, w):
        return lat
    if H % h or W % w:
        raise DatasetError(f"{source}: latent grid {H}x{W} cannot be area-pooled to model.latent_shape "
                           f"{h}x{w} (not an integer factor); set model.latent_shape={v},{c},{H},{W}")
    return lat.reshape(v, c, h, H // h, w, W // w).mean((3, 5))


def join_supervision(cfg: Config, episodes: list[Episode], store: Any) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Attach per-step target indices (and per-frame geo features) to ``episodes``.

    Returns the target tables ``(tri [N, 3, C, h, w] or None, geo [N, J, D] or None)``.
    """
    m, o = cfg.model, cfg.objective
    src = str(store.root)
    if store.teacher_layers and tuple(store.teacher_layers) != tuple(m.teacher_layers):
        raise DatasetError(f"{src}: features are from teacher layers {list(store.teacher_layers)}, "
                           f"model.teacher_layers is {list(m.teacher_layers)}")
    tasks = {ep.task for ep in episodes}
    known = {t for t in tasks if store.has(t)}
    if not known:
        raise DatasetError(f"{src}: supervises none of the demo tasks ({', '.join(sorted(tasks))})")
    if tasks - known:
        warnings.warn(f"{src}: no supervision for {', '.join(sorted(tasks - known))}; their steps get no "
                      "L_tri/L_geo", stacklevel=2)
    ids: dict[str, int] = {}
    tri_rows: list[np.ndarray] = []
    geo_rows: list[np.ndarray] = []
    J, D = len(m.teacher_layers), m.teacher_dim

    def target_index(tid: str) -> int:
        if tid not in ids:
            ids[tid] = len(ids)
            if o.use_tri:
                tri_rows.append(pool_latent(store.tri_latent(tid), m.latent_shape, f"{src} target {tid}"))
            if o.use_geo and o.geo_target == "canonical":
                g = np.asarray(store.geo_canonical(tid), np.float32)
                if g.shape != (J, D):
                    raise DatasetError(f"{src}: geo/{tid} is {list(g.shape)}, the model aligns [J={J}, D={D}]")
                geo_rows.append(g)
        return ids[tid]

    for ep in episodes:
        T = len(ep)
        ep.target_idx = np.full(T, -1, np.int64)
        if ep.task not in known:
            continue
        targets = store.targets(ep.task)
        if not targets:
            continue
        table = np.array([target_index(t) for t in targets], np.int64)
        ok = store.phase_ok(ep.task, ep.demo)
        try:
            assign = store.assignment(ep.task, ep.demo)
        except UserError:
            assign = None
            ok = False
        if assign is not None and assign.shape[0] != T:
            raise DatasetError(f"{src}/assignment/{ep.task}.safetensors: {ep.demo}/m has {assign.shape[0]} "
                               f"steps, the demo has {T}")
        if ok:
            if not o.temporal_assignment:
                ep.target_idx[:] = table[0]
            else:
                if assign.max(initial=-1) >= len(targets):
                    raise DatasetError(f"{src}/assignment/{ep.task}.safetensors: {ep.demo}/m indexes target "
                                       f"{int(assign.max())}, the task has {len(targets)}")
                act = assign >= 0
                ep.target_idx[act] = table[assign[act]]
        if o.use_geo and o.geo_target in ("scene", "crop"):
            frames = store.scene_geo(ep.task, ep.demo) if o.geo_target == "scene" else store.crop_geo(ep.task, ep.demo)
            if frames is None:
                if ok:
                    raise DatasetError(f"{src}/assignment/{ep.task}.safetensors: no '{ep.demo}/{o.geo_target}_geo' "
                                       f"(objective.geo_target={o.geo_target})")
                frames = np.zeros((T, J, D), np.float16)
            if frames.shape != (T, J, D):
                raise DatasetError(f"{src}/assignment/{ep.task}.safetensors: {ep.demo}/{o.geo_target}_geo is "
                                   f"{list(frames.shape)}, expected [{T}, {J}, {D}]")
            ep.geo_frames = np.asarray(frames, np.float16)
            # scene features exist for every frame; crop features only where a target is active
            ep.geo_frame_ok = np.full(T, ok) if o.geo_target == "scene" else (ep.target_idx >= 0)
        dyn = store.dyn_mask(ep.task, ep.demo)
        if dyn is not None:
            if dyn.ndim != 3 or dyn.shape[0] != T:
                raise DatasetError(f"{src}/assignment/{ep.task}.safetensors: {ep.demo}/dyn is "
                                   f"{list(dyn.shape)}, expected [{T}, h, w]")
            d = torch.from_numpy(np.asarray(dyn, np.float32))[:, None]
            d = F.interpolate(d, size=(m.image_size, m.image_size), mode="nearest")
            ep.dyn = _frame_masks(ep, m.future_offset)
            ep.dyn[0] = d[:, 0].numpy() > 0.5
    tri = np.stack(tri_rows) if tri_rows else None
    geo = np.stack(geo_rows) if geo_rows else None
    return tri, geo


def _frame_masks(ep: Episode, offset: int) -> np.ndarray:
    return np.stack([frame_difference_mask(cam, offset) for cam in ep.images])  # [n_cams, T, s, s]


# ---------------------------------------------------------------- the dataset


class WindowDataset:
    """History windows of every step of every demo; ``sample(indices)`` returns a training batch."""

    def __init__(self, cfg: Config, episodes: list[Episode], stats: Stats, tokenizer: Any,
                 store: Any = None):
        m = cfg.model
        self.cfg = cfg
        self.episodes = episodes
        self.stats = stats
        self.tokenizer = tokenizer
        self.store = store
        if stats.action_dim != episodes[0].raw_actions.shape[1] or stats.state_dim != episodes[0].raw_state.shape[1]:
            raise DatasetError(f"normalisation statistics are for action dim {stats.action_dim} / state dim "
                               f"{stats.state_dim}, the demos have {episodes[0].raw_actions.shape[1]} / "
                               f"{episodes[0].raw_state.shape[1]}")
        ids, mask = tokenizer.encode([ep.language for ep in episodes], m.max_text_tokens)
        for i, ep in enumerate(episodes):
            ep.actions = stats.action_for(ep.language).normalize(ep.raw_actions)
            ep.state = stats.state.normalize(ep.raw_state)
            ep.text_ids, ep.text_mask = ids[i], mask[i]
        self.tri_table = self.geo_table = None
        if store is not None:
            tri, geo = join_supervision(cfg, episodes, store)
            self.tri_table = torch.from_numpy(tri) if tri is not None else None
            self.geo_table = torch.from_numpy(geo) if geo is not None else None
        for ep in episodes:
            if ep.dyn is None:
                ep.dyn = _frame_masks(ep, m.future_offset)
        self.index = np.array([(e, t) for e, ep in enumerate(episodes) for t in range(len(ep))], np.int64)

    @property
    def action_dim(self) -> int:
        return self.stats.action_dim

    @property
    def state_dim(self) -> int:
        return self.stats.state_dim

    @property
    def supervised(self) -> bool:
        return self.store is not None

    def __len__(self) -> int:
        return int(self.index.shape[0])

    # --- data order
    def indices_for_step(self, step: int, batch_size: int, seed: int, rank: int = 0, world: int = 1) -> np.ndarray:
        """Window indices of rank ``rank`` at optimiser step ``step``: positions ``step*B*world + rank*B ...``
        of the sequence of epoch-wise permutations of the windows seeded by (seed, epoch)."""
        N = len(self)
        start = (step * world + rank) * batch_size
        pos = np.arange(start, start + batch_size)
        out = np.empty(batch_size, np.int64)
        for epoch in np.unique(pos // N):
            perm = np.random.default_rng([seed, int(epoch)]).permutation(N)
            sel = pos // N == epoch
            out[sel] = perm[pos[sel] % N]
        return out

    def batch_for_step(self, step: int, batch_size: int, seed: int, rank: int = 0,
                       world: int = 1) -> dict[str, torch.Tensor]:
        """The batch of optimiser step ``step`` on rank ``rank``: a pure function of its arguments."""
        idx = self.indices_for_step(step, batch_size, seed, rank, world)
        rng = np.random.default_rng([seed, step, rank, 1]) if self.cfg.train.augment else None
        return self.sample(idx, rng)

    # --- one batch
    def sample(self, indices: Sequence[int], rng: np.random.Generator | None = None) -> dict[str, torch.Tensor]:
        m, o = self.cfg.model, self.cfg.objective
        T, K = m.history, m.chunk
        cols: dict[str, list[Any]] = {k: [] for k in ("images", "future", "dyn", "state", "valid", "actions",
                                                       "amask", "text", "tmask", "tidx", "geo", "geo_ok")}
        for i in indices:
            e, t = self.index[int(i)]
            ep = self.episodes[e]
            L = len(ep)
            steps = np.arange(t - T + 1, t + 1)
            valid = steps >= 0
            frames = np.maximum(steps, 0)
            fut = np.minimum(frames + m.future_offset, L - 1)
            ci = frames[:, None] + np.arange(K)[None]  # [T, K]
            amask = valid[:, None] & (ci < L)
            cols["images"].append(ep.images[:, frames])
            cols["future"].append(ep.images[:, fut])
            cols["dyn"].append(ep.dyn[:, frames])
            cols["state"].append(ep.state[frames])
            cols["valid"].append(valid)
            cols["actions"].append(ep.actions[np.minimum(ci, L - 1)])
            cols["amask"].append(amask)
            cols["text"].append(ep.text_ids)
            cols["tmask"].append(ep.text_mask)
            if ep.target_idx is not None:
                cols["tidx"].append(np.where(valid, ep.target_idx[frames], -1))
            if ep.geo_frames is not None:
                cols["geo"].append(ep.geo_frames[frames])
                cols["geo_ok"].append(valid & ep.geo_frame_ok[frames])
        # [B, n_cams, T, s, s, 3] uint8 -> [B, T, n_cams, 3, s, s] float
        imgs = torch.from_numpy(np.stack(cols["images"])).permute(0, 2, 1, 5, 3, 4).float().div_(255.0)
        fut = torch.from_numpy(np.stack(cols["future"])).permute(0, 2, 1, 5, 3, 4).float().div_(255.0)
        dyn = torch.from_numpy(np.stack(cols["dyn"])).float().transpose(1, 2)  # [B, T, n_cams, s, s]
        if rng is not None:
            imgs, fut, dyn = random_shift(imgs, fut, dyn, rng, max(1, m.image_size // 16))
        batch = {
            "images": imgs, "future_images": fut, "dyn_mask": dyn,
            "state": torch.from_numpy(np.stack(cols["state"])),
            "valid": torch.from_numpy(np.stack(cols["valid"])),
            "actions": torch.from_numpy(np.stack(cols["actions"])),
            "action_mask": torch.from_numpy(np.stack(cols["amask"])),
            "text": torch.stack(cols["text"]), "text_mask": torch.stack(cols["tmask"]),
        }
        if self.store is not None:
            tidx = torch.from_numpy(np.stack(cols["tidx"]))  # [B, T]
            ok = tidx >= 0
            safe = tidx.clamp(min=0)
            if o.use_tri and self.tri_table is not None:
                batch["tri_target"] = self.tri_table[safe]
                batch["tri_valid"] = ok
            elif o.use_tri:  # no task had a target: nothing to supervise
                batch["tri_target"] = torch.zeros(*tidx.shape, *m.latent_shape)
                batch["tri_valid"] = torch.zeros_like(ok)
            if o.use_geo:
                if o.geo_target == "canonical":
                    if self.geo_table is not None:
                        batch["geo_target"] = self.geo_table[safe]
                    else:
                        batch["geo_target"] = torch.zeros(*tidx.shape, len(m.teacher_layers), m.teacher_dim)
                    batch["geo_valid"] = ok
                else:
                    B = tidx.shape[0]
                    J, D = len(m.teacher_layers), m.teacher_dim
                    geo = torch.zeros(B, T, J, D)
                    gok = torch.zeros(B, T, dtype=torch.bool)
                    r = 0
                    for b, i in enumerate(indices):
                        ep = self.episodes[self.index[int(i)][0]]
                        if ep.geo_frames is not None:
                            geo[b] = torch.from_numpy(cols["geo"][r].astype(np.float32))
                            gok[b] = torch.from_numpy(cols["geo_ok"][r])
                            r += 1
                    batch["geo_target"], batch["geo_valid"] = geo, gok
        return batch


def random_shift(imgs: torch.Tensor, fut: torch.Tensor, dyn: torch.Tensor, rng: np.random.Generator,
                 pad: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """DrQ random shift: per (sample, camera) one offset for the whole window and all three inputs."""
    B, T, n, C, H, W = imgs.shape
    off = rng.integers(0, 2 * pad + 1, size=(B, n, 2))

    def shift(x: torch.Tensor) -> torch.Tensor:  # [B, T, n, c, H, W]
        flat = x.reshape(B, T * n * x.shape[3], H, W)
        p = F.pad(flat, (pad, pad, pad, pad), mode="replicate")
        p = p.reshape(B, T, n, x.shape[3], H + 2 * pad, W + 2 * pad)
        out = torch.empty_like(x)
        for b in range(B):
            for c in range(n):
                dy, dx = off[b, c]
                out[b, :, c] = p[b, :, c, :, dy:dy + H, dx:dx + W]
        return out

    return shift(imgs), shift(fut), shift(dyn[:, :, :, None])[:, :, :, 0]


def build_dataset(cfg: Config, demo_dir: str | Path, supervision: str | Path | None = None,
                  stats: Stats | None = None, tokenizer: Any = None) -> WindowDataset:
    """Load ``demo_dir`` (+ supervision) for ``cfg``; stats/tokenizer are computed from the demos unless given.

    Asking for L_tri / L_geo without a supervision directory is a DatasetError.
    """
    o = cfg.objective
    if supervision is None and (o.use_tri or o.use_geo):
        wanted = [n for n, on in (("L_tri", o.use_tri), ("L_geo", o.use_geo)) if on]
        raise DatasetError(f"{' and '.join(wanted)} need a supervision directory (--supervision DIR, built by "
                           "mindvla supervise build); without one use --variant A0 or --set "
                           "objective.use_tri=false --set objective.use_geo=false")
    store = None
    if supervision is not None:
        from mindvla.supervision.store import SupervisionStore

        store = SupervisionStore(supervision)
    episodes = load_episodes(demo_dir, cfg.model.cameras, cfg.model.image_size)
    if stats is None:
        per_instruction = cfg.train.action_norm == "instruction"
        stats = compute_stats([ep.raw_actions for ep in episodes], [ep.raw_state for ep in episodes],
                              [ep.language for ep in episodes] if per_instruction else None)
    if tokenizer is None:
        tokenizer = make_tokenizer(cfg, [ep.language for ep in episodes])
    return WindowDataset(cfg, episodes, stats, tokenizer, store)
