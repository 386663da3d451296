"""The training loop: AdamW + cosine warm-up, clipping, bf16 on GPU, checkpoints, resume, torchrun DDP.

Single process::

    mindvla train --preset tiny --demos demos/libero_object --supervision supervision/libero_object \\
        --run-dir runs/tiny_a6 --variant A6

Several processes (DistributedDataParallel; gloo on CPU, nccl on GPU; ``train.batch_size`` is per process)::

    torchrun --nproc-per-node 2 -m mindvla_cli train --preset tiny --demos ... --run-dir runs/tiny_a6_ddp

Determinism: the batch of step ``s`` on rank ``r`` is a pure function of (train.seed, s, r) (see
``WindowDataset.batch_for_step``), and the global torch RNG (diffusion noise and timesteps, condition
dropout) is reseeded from (seed, s, r) before every step. A checkpoint also stores the optimizer state,
the scheduler and the torch / numpy / python RNG states, so ``N steps + resume + M steps`` equals
``N + M`` steps bitwise on the CPU. Only rank 0 writes the run directory.

``train.ema_decay > 0`` keeps an exponential moving average of the trainable parameters (diffusers'
``EMAModel`` with its warm-up, power 3/4: the decay is ~0.998 after 4500 steps). A checkpoint's
``model.safetensors`` then holds the averaged weights, which evaluation, probes and ``--init`` read; the raw
weights the optimiser trains go to ``optim.safetensors`` (prefix ``raw.``) with the optimizer state.
"""

from __future__ import annotations

import math
import os
import random
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn
from tqdm import tqdm

from mindvla import config as C
from mindvla import runs
from mindvla.data.dataset import WindowDataset, build_dataset, vocab_size
from mindvla.data.normalize import load_stats, save_stats
from mindvla.evaluation.heldout import files_render, write_demo_starts
from mindvla.model.text import load_tokenizer
from mindvla.model.vla import MindVLA
from mindvla.objectives import compute_losses
from mindvla.runs import RunError
from mindvla.teachers.registry import teacher_labels

# ---------------------------------------------------------------- optimiser and schedule


def make_ema(model: nn.Module, decay: float, step: int = 0) -> Any:
    """diffusers' ``EMAModel`` over the trainable parameters (None when ``decay`` is 0)."""
    if decay <= 0:
        return None
    from diffusers.training_utils import EMAModel

    ema = EMAModel([p for p in model.parameters() if p.requires_grad], decay=decay, use_ema_warmup=True,
                   power=0.75, foreach=True)
    ema.optimization_step = step
    return ema


def averaged_tensors(model: nn.Module, ema: Any, tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``tensors`` (``model_tensors(model)``) with every trainable parameter replaced by its moving average."""
    names = [n for n, p in model.named_parameters() if p.requires_grad]
    return {**tensors, **{n: s.detach().to("cpu", copy=True) for n, s in zip(names, ema.shadow_params)}}


def param_groups(model: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """AdamW groups: decay for matrices (ndim >= 2), none for norms, biases and other vectors."""
    decay, no_decay = [], []
    for _, p in model.named_parameters():
        if p.requires_grad:
            (decay if p.ndim >= 2 else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def lr_factor(step: int, warmup: int, total: int, min_ratio: float) -> float:
    """Linear warm-up to 1 over ``warmup`` steps, then cosine from 1 to ``min_ratio`` at ``total``."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def make_optimizer(model: nn.Module, cfg: C.Config) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
    t = cfg.train
    groups = param_groups(model, t.weight_decay)
    # the fused kernel: on CPU torch's default is a per-tensor loop (~19 ms of a 0.17 s tiny step)
    fused = all(p.dtype == torch.float32 and p.device.type in ("cpu", "cuda") for g in groups for p in g["params"])
    opt = torch.optim.AdamW(groups, lr=t.lr, betas=tuple(t.betas), fused=fused)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: lr_factor(s, t.warmup_steps, t.steps, t.min_lr_ratio))
    return opt, sched


# ---------------------------------------------------------------- checkpoint (de)serialisation


def model_tensors(model: nn.Module) -> dict[str, torch.Tensor]:
    """The trainable state dict (frozen encoders load from their paths) as independent CPU tensors."""
    sd = model.trainable_state_dict() if hasattr(model, "trainable_state_dict") else model.state_dict()
    return {k: v.detach().to("cpu", copy=True) for k, v in sd.items()}


def optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Optimizer state as ``state/<param>/<name>`` tensors + the JSON-safe rest (param groups)."""
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    extra: dict[str, dict[str, Any]] = {}
    for pid, st in sd["state"].items():
        for name, v in st.items():
            if torch.is_tensor(v):
                tensors[f"state/{pid}/{name}"] = v.detach().to("cpu", copy=True)
            else:
                extra.setdefault(str(pid), {})[name] = v
    return tensors, {"param_groups": sd["param_groups"], "non_tensor_state": extra}


def optimizer_state_dict(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {}
    for key, v in tensors.items():
        if key.startswith("state/"):
            _, pid, name = key.split("/", 2)
            state.setdefault(int(pid), {})[name] = v
    for pid, d in meta.get("non_tensor_state", {}).items():
        state.setdefault(int(pid), {}).update(d)
    return {"state": state, "param_groups": meta["param_groups"]}


def rng_state() -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """torch CPU (and CUDA) generator states as uint8 tensors; numpy and python states as JSON."""
    tensors = {"rng/torch_cpu": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng/cuda_{i}"] = s
    name, keys, pos, has_gauss, cached = np.random.get_state()
    py = random.getstate()
    return tensors, {"numpy": [name, keys.tolist(), int(pos), int(has_gauss), float(cached)],
                     "python": [py[0], list(py[1]), py[2]]}


def set_rng_state(tensors: dict[str, torch.Tensor], state: dict[str, Any]) -> None:
    if "rng/torch_cpu" in tensors:
        torch.set_rng_state(tensors["rng/torch_cpu"])
    cuda = [tensors[k] for k in sorted(tensors) if k.startswith("rng/cuda_")]
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(cuda[: torch.cuda.device_count()])
    if "numpy" in state:
        name, keys, pos, has_gauss, cached = state["numpy"]
        np.random.set_state((name, np.array(keys, np.uint32), pos, has_gauss, cached))
    if "python" in state:
        v, internal, gauss = state["python"]
        random.setstate((v, tuple(internal), gauss))


def step_seed(seed: int, step: int, rank: int) -> int:
    """The torch seed of optimiser step ``step`` on ``rank``."""
    return int(np.random.SeedSequence([seed, step, rank, 2]).generate_state(1, np.uint64)[0] >> 1)


# ---------------------------------------------------------------- distributed


def dist_env() -> tuple[int, int, int]:
    """(rank, world size, local rank) from torchrun's environment (0, 1, 0 without it)."""
    return (int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)),
            int(os.environ.get("LOCAL_RANK", 0)))


class _Objective(nn.Module):
    """Wraps ``compute_losses`` so DistributedDataParallel sees one forward per step."""

    def __init__(self, model: nn.Module, objective: C.ObjectiveConfig):
        super().__init__()
        self.model = model
        self.objective = objective

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:

        return compute_losses(self.model, batch, self.objective)


# ---------------------------------------------------------------- run directory


def _check_run_dir(run_dir: Path, resume: bool, cfg: C.Config) -> None:
    if not resume:
        if run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
            raise RunError(f"{run_dir}: run directory already exists (pass --resume to continue it, or "
                           "choose a new --run-dir); nothing was overwritten")
        return
    cfg_file = run_dir / "config.json"
    if not cfg_file.exists():
        raise RunError(f"{cfg_file}: missing, nothing to resume (train without --resume to start a run)")
    saved = C.load_config(cfg_file)
    d = {k: v for k, v in C.diff(saved, cfg).items() if not k.startswith("infer.")}  # sampling is not training
    if d:
        items = "; ".join(f"{k}: run has {a!r}, given {b!r}" for k, (a, b) in d.items())
        raise RunError(f"{cfg_file}: resume refused, the config differs in {len(d)} key(s): {items}")


def build_model(cfg: C.Config, action_dim: int, state_dim: int, vocab: int | None) -> nn.Module:

    return MindVLA(cfg.model, action_dim, state_dim, vocab, infer=cfg.infer)


def _to(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def _loss_row(losses: dict[str, torch.Tensor]) -> dict[str, float]:
    keys = ["loss"] + sorted(k for k in losses if k != "loss")
    return {k: float(losses[k].detach().float()) for k in keys if k in losses}


# ---------------------------------------------------------------- the loop


def train(cfg: C.Config, demos: str | Path, run_dir: str | Path, supervision: str | Path | None = None,
          resume: bool = False, *, stop_at: int | None = None, device: str | None = None,
          init: str | Path | None = None) -> Path:
    """Train ``cfg`` on ``demos`` (+ ``supervision``) into ``run_dir``; returns the last checkpoint dir.

    ``stop_at`` ends the run after that step (checkpointed), as a time-limited job would; continue it
    with ``resume=True``. ``device`` defaults to cuda (LOCAL_RANK under torchrun) when available.
    ``init`` (a checkpoint dir, or a run dir = its last checkpoint) gives the weights a fresh run starts
    from (every key must fit); a resumed run takes its weights from its own checkpoint instead.
    """
    run_dir = Path(run_dir)
    t = cfg.train
    C.validate(cfg)
    rank, world, local_rank = dist_env()
    if t.threads:
        torch.set_num_threads(t.threads)
    if device is None:
        device = f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)

    # every check and all loading happen before any process group exists, so a bad input fails each
    # rank the same way with one line, and nothing is written
    _check_run_dir(run_dir, resume, cfg)
    stats = load_stats(run_dir / "stats.json") if resume else None
    tokenizer = load_tokenizer(cfg.model, run_dir) if resume else None
    data = build_dataset(cfg, demos, supervision, stats=stats, tokenizer=tokenizer)
    ckpt = runs.latest_checkpoint(run_dir) if resume else None
    if ckpt is not None:  # read (and so validate) the checkpoint before building the model
        tensors, state, optim = runs.load_checkpoint(ckpt, with_optim=True)
    torch.manual_seed(t.seed)
    np.random.seed(t.seed)
    random.seed(t.seed)
    model = build_model(cfg, data.action_dim, data.state_dim, vocab_size(data.tokenizer)).to(dev)
    opt, sched = make_optimizer(model, cfg)
    start = 0
    if ckpt is None:
        if init is not None:
            _load_init(model, Path(init))
        ema = make_ema(model, t.ema_decay)
    else:
        model.load_trainable_state_dict(tensors, source=str(ckpt / "model.safetensors"))
        ema = None
        if t.ema_decay > 0:  # model.safetensors holds the average, optim.safetensors the raw weights
            ema = make_ema(model, t.ema_decay, int(state["ema_step"]))
            raw = {k[4:]: v for k, v in optim.items() if k.startswith("raw.")}
            model.load_trainable_state_dict(raw, source=str(ckpt / "optim.safetensors"))
            optim = {k: v for k, v in optim.items() if not k.startswith("raw.")}
        try:
            opt.load_state_dict(optimizer_state_dict(optim, state["optimizer"]))
            sched.load_state_dict(state["scheduler"])
        except (KeyError, RuntimeError, ValueError) as e:
            raise RunError(f"{ckpt}: checkpoint does not fit this model ({str(e).splitlines()[0]})") from None
        set_rng_state(optim, state.get("rng", {}))
        start = int(state["step"])
    if start >= t.steps:
        raise RunError(f"{run_dir}: already trained {start} of train.steps={t.steps}; nothing to resume")

    if world > 1:
        backend = "nccl" if dev.type == "cuda" else "gloo"
        dist.init_process_group(backend, rank=rank, world_size=world)
    try:
        return _loop(cfg, data, model, ema, opt, sched, run_dir, dev, start, resume, supervision, demos,
                     rank, world, stop_at)
    finally:
        if world > 1 and dist.is_initialized():
            dist.destroy_process_group()


def _load_init(model: nn.Module, init: Path) -> None:
    """Load the initial weights of a fresh run from a checkpoint dir or a run dir's last checkpoint."""
    path = init
    if not (path / "model.safetensors").exists() and (path / "last").exists():
        path = runs.latest_checkpoint(path)
    tensors, _, _ = runs.load_checkpoint(path)
    model.load_trainable_state_dict(tensors, source=str(path / "model.safetensors"))


def _write_run_files(cfg: C.Config, data: WindowDataset, run_dir: Path, demos: str | Path,
                     supervision: str | Path | None, world: int, dev: torch.device, n_params: int) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    C.save_config(cfg, run_dir / "config.json")
    save_stats(data.stats, run_dir / "stats.json")
    if hasattr(data.tokenizer, "save"):
        data.tokenizer.save(run_dir / "tokenizer.json")
    files = sorted({str(ep.file) for ep in data.episodes})
    write_demo_starts(run_dir, [Path(f) for f in files])  # the held-out check, also once the demos are gone

    runs.atomic_write_json(run_dir / "meta.json", runs.provenance(
        seed=cfg.train.seed, demos=str(demos), demo_files=files, render=files_render([Path(f) for f in files]),
        n_demos=len(data.episodes),
        n_windows=len(data), supervision=None if supervision is None else str(supervision),
        teachers=data.store.teachers if data.store is not None else None,
        teacher_labels=teacher_labels(data.store.teachers) if data.store is not None else None,
        action_dim=data.action_dim, state_dim=data.state_dim, n_params=n_params, world_size=world,
        device=str(dev), resumed=[]))


def _loop(cfg: C.Config, data: WindowDataset, model: nn.Module, ema: Any, opt: torch.optim.Optimizer,
          sched: torch.optim.lr_scheduler.LambdaLR, run_dir: Path, dev: torch.device, start: int, resume: bool,
          supervision: str | Path | None, demos: str | Path, rank: int, world: int,
          stop_at: int | None) -> Path:
    t = cfg.train
    objective: nn.Module = _Objective(model, cfg.objective)
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        objective = DDP(objective, device_ids=[dev.index] if dev.type == "cuda" else None,
                        find_unused_parameters=True)
    n_params = sum(p.numel() for p in model.parameters())
    metrics = None
    if rank == 0:
        if not resume or not (run_dir / "config.json").exists():
            _write_run_files(cfg, data, run_dir, demos, supervision, world, dev, n_params)
        else:
            meta = runs.read_json(run_dir / "meta.json", "run metadata")
            meta.setdefault("resumed", []).append({"step": start, "world_size": world, "git_sha": runs.git_sha(),
                                                   "at": runs.provenance()["started"]})
            runs.atomic_write_json(run_dir / "meta.json", meta)
        metrics = runs.MetricsWriter(run_dir / "metrics.csv")
        metrics.truncate_after(start)
    end = min(t.steps, stop_at) if stop_at is not None else t.steps
    model.train()
    last = runs.latest_checkpoint(run_dir) if rank == 0 else None
    bar = tqdm(range(start, end), initial=start, total=t.steps, desc="train", unit="step",
               disable=None if rank == 0 else True, dynamic_ncols=True)
    # batches are a pure function of the step, so threads can build the next ones while this one trains
    ahead = max(1, t.num_workers)
    pool = ThreadPoolExecutor(max_workers=ahead, thread_name_prefix="batches")
    pending = {s: pool.submit(data.batch_for_step, s, t.batch_size, t.seed, rank, world)
               for s in range(start, min(end, start + ahead))}
    try:
        last = _steps(cfg, data, model, ema, objective, opt, sched, run_dir, dev, bar, pool, pending, ahead,
                      end, rank, world, metrics, last)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    bar.close()
    return last if last is not None else runs.checkpoint_dir(run_dir, end)


def _steps(cfg: C.Config, data: WindowDataset, model: nn.Module, ema: Any, objective: nn.Module,
           opt: torch.optim.Optimizer, sched: torch.optim.lr_scheduler.LambdaLR, run_dir: Path,
           dev: torch.device, bar: Any, pool: ThreadPoolExecutor, pending: dict[int, Any], ahead: int, end: int,
           rank: int, world: int, metrics: runs.MetricsWriter | None, last: Path | None) -> Path | None:
    t = cfg.train
    use_bf16 = t.bf16 and dev.type == "cuda"
    averaged = [p for p in model.parameters() if p.requires_grad] if ema is not None else []  # ema's order
    for step in bar:
        t0 = time.perf_counter()
        batch = _to(pending.pop(step).result(), dev)
        if step + ahead < end:
            pending[step + ahead] = pool.submit(data.batch_for_step, step + ahead, t.batch_size, t.seed, rank, world)
        torch.manual_seed(step_seed(t.seed, step, rank))
        with torch.autocast(device_type=dev.type, dtype=torch.bfloat16, enabled=use_bf16):
            losses = objective(batch)
        loss = losses["loss"]
        if not torch.isfinite(loss):
            raise RunError(f"{run_dir}: loss became {float(loss)} at step {step} (lower train.lr?)")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), t.grad_clip)
        opt.step()
        if ema is not None:
            ema.step(averaged)
        lr = opt.param_groups[0]["lr"]
        sched.step()
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        dt = time.perf_counter() - t0
        done = step + 1
        if done % t.log_every == 0 or done == end:
            row = _loss_row(losses)
            if world > 1:
                vals = torch.tensor(list(row.values()), dtype=torch.float64, device=dev)
                dist.all_reduce(vals)
                row = dict(zip(row, (vals / world).tolist()))
            if rank == 0:
                metrics.write({"step": done, "lr": lr, **row, "grad_norm": float(gnorm), "step_time": dt})
                bar.set_postfix({k: f"{v:.4f}" for k, v in row.items()}, refresh=False)
        if done % t.checkpoint_every == 0 or done == end:
            if rank == 0:
                last = _save(run_dir, done, model, ema, opt, sched, data, t.batch_size, world)
            if world > 1:
                dist.barrier()
    return last


def _save(run_dir: Path, step: int, model: nn.Module, ema: Any, opt: torch.optim.Optimizer,
          sched: torch.optim.lr_scheduler.LambdaLR, data: WindowDataset, batch_size: int, world: int) -> Path:
    otensors, ometa = optimizer_tensors(opt)
    rtensors, rmeta = rng_state()
    consumed = step * batch_size * world
    state = {"optimizer": ometa, "scheduler": sched.state_dict(), "rng": rmeta,
             "data": {"windows": len(data), "samples_seen": consumed, "epoch": consumed // max(1, len(data)),
                      "batch_size": batch_size, "world_size": world}}
    weights, raw = model_tensors(model), {}
    if ema is not None:
        state["ema_step"] = ema.optimization_step
        weights, raw = averaged_tensors(model, ema, weights), {f"raw.{k}": v for k, v in weights.items()}
    return runs.save_checkpoint(run_dir, step, weights, state, {**otensors, **rtensors, **raw})
