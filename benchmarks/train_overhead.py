"""Training-step overhead of Mind-VLA: base, the grid's A0 (object queries), + L_tri + L_geo, online VGGT.

    mindvla bench train-overhead                          # tiny preset, CPU, small VGGT for the online row
    mindvla bench train-overhead --preset paper --vggt official --device cuda --json
    mindvla bench train-overhead --preset paper --batch 2 --repeats 3 --no-online-vggt   # CPU, ~15 GB
    mindvla bench train-overhead --preset paper --batch 1 --flops-only --no-online-vggt  # CPU, one row at a time

Three rows, same preset, batch and seed, timed side by side (interleaved step by step), and each row's
floating-point operations for one step (torch's FLOP counter, forward + backward; machine-independent):

- ``base``: DreamVLA objectives only (L_act + L_pred + L_dyn), no object queries.
- ``a0``: the ablation grid's A0: the object queries (read by the action queries, trained by L_act) and the
  DreamVLA objectives, no L_tri or L_geo. ``mindvla`` against it is what the two losses themselves cost;
  ``a0`` against ``base`` is what the queries cost as tokens of the backbone.
- ``mindvla``: + L_tri + L_geo with the teacher features read from the supervision cache (as training
  does: they are part of the batch, so the extra cost is the object queries and the heads).
- ``online-vggt``: Spatial-Forcing style: the scene-frame VGGT features are computed every batch by
  running the frozen VGGT aggregator on the batch's agentview frames, then L_geo as above.

``--vggt official`` uses the VGGT-1B aggregator size (random weights cost the same compute; 518²
input); ``--vggt small`` (default on CPU) a 24-layer, 256-wide aggregator at 224², which underestimates
the real cost — the ratio it prints is a lower bound for Spatial Forcing's overhead.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from typing import Any

import torch

from mindvla.config import make_config
from mindvla.model.vla import MindVLA
from mindvla.objectives import compute_losses
from mindvla.teachers.vggt import Aggregator, VGGTConfig

ACTION_DIM, STATE_DIM = 7, 8  # a LIBERO-sized robot (delta pose + gripper; joint and gripper state)


def _vggt_config(kind: str) -> VGGTConfig:
    if kind == "official":
        return VGGTConfig.official()
    if kind == "small":
        return VGGTConfig(img_size=224, embed_dim=256, depth=24, num_heads=4, dino_dim=256, dino_depth=4,
                          dino_heads=4)
    raise SystemExit(f"mindvla bench train-overhead: --vggt must be official or small, got {kind!r}")


def make_batch(cfg: Any, batch: int, action_dim: int, state_dim: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """A random training batch with the layout of ``mindvla.data.dataset`` (teacher features included)."""
    g = torch.Generator().manual_seed(seed)
    T, C, S, K = cfg.history, len(cfg.cameras), cfg.image_size, cfg.chunk
    L = cfg.max_text_tokens
    mask = torch.zeros(batch, L, dtype=torch.bool)
    mask[:, :12] = True
    return {
        "images": torch.rand(batch, T, C, 3, S, S, generator=g),
        "future_images": torch.rand(batch, T, C, 3, S, S, generator=g),
        "dyn_mask": (torch.rand(batch, T, 1, S, S, generator=g) > 0.8).float(),
        "state": torch.randn(batch, T, state_dim, generator=g),
        "text": torch.randint(1, 50, (batch, L), generator=g), "text_mask": mask,
        "valid": torch.ones(batch, T, dtype=torch.bool),
        "actions": torch.randn(batch, T, K, action_dim, generator=g).clamp(-1, 1),
        "action_mask": torch.ones(batch, T, K, dtype=torch.bool),
        "tri_target": torch.randn(batch, T, *cfg.latent_shape, generator=g),
        "tri_valid": torch.ones(batch, T, dtype=torch.bool),
        "geo_target": torch.randn(batch, T, len(cfg.teacher_layers), cfg.teacher_dim, generator=g),
        "geo_valid": torch.ones(batch, T, dtype=torch.bool),
    }


class Row:
    def __init__(self, name: str, cfg: Any, device: str, action_dim: int, state_dim: int,
                 vggt: Aggregator | None = None):
        torch.manual_seed(0)
        self.name, self.cfg, self.device, self.vggt = name, cfg, device, vggt
        vocab = None if cfg.model.text == "clip" else 64
        self.model = MindVLA(cfg.model, action_dim, state_dim, vocab).to(device).train()
        self.opt = torch.optim.AdamW([p for p in self.model.parameters() if p.requires_grad], lr=1e-4)
        self.times: list[float] = []

    def step(self, batch: dict[str, torch.Tensor]) -> float:
        sync = torch.cuda.synchronize if self.device.startswith("cuda") else (lambda: None)
        sync()
        t = time.perf_counter()
        batch = {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}
        if self.vggt is not None:
            batch["geo_target"] = self.online_features(batch["images"][:, :, 0])
        with torch.autocast("cuda", torch.bfloat16, enabled=self.device.startswith("cuda")):
            losses = compute_losses(self.model, batch, self.cfg.objective)
        self.opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        self.opt.step()
        sync()
        return (time.perf_counter() - t) * 1000.0

    @torch.no_grad()
    def online_features(self, frames: torch.Tensor) -> torch.Tensor:
        """[B, T, 3, H, W] agentview frames -> [B, T, J, 2C]: VGGT on each frame alone, patch-mean per layer."""
        B, T = frames.shape[:2]
        size = self.vggt.cfg.img_size
        x = torch.nn.functional.interpolate(frames.flatten(0, 1), size=(size, size), mode="bilinear",
                                            align_corners=False)[:, None]  # [B*T, 1, 3, s, s]
        with torch.autocast("cuda", torch.bfloat16, enabled=self.device.startswith("cuda")):
            outs = self.vggt(x, self.cfg.model.teacher_layers)
        start = self.vggt.cfg.patch_start_idx
        feats = torch.stack([o[:, 0, start:].mean(1) for o in outs], dim=1)  # [B*T, J, 2C]
        return feats.float().view(B, T, *feats.shape[1:])


def count_flops(row: Row, data: dict[str, torch.Tensor]) -> int:
    """Floating-point operations of one counted step (forward, backward, optimizer): machine-independent."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        row.step(data)
    return counter.get_total_flops()


def measure_flops(preset: str = "paper", batch: int = 1, device: str = "cpu", vggt_kind: str = "small",
                  online: bool = False) -> dict[str, Any]:
    """FLOPs of one step per row, building one row at a time (a paper-preset row and its optimizer state
    alone, not four side by side: what fits beside other work on a CPU machine); no timing."""
    cfgs, vcfg = _configs(preset, vggt_kind)
    data = make_batch(cfgs["mindvla"].model, batch, ACTION_DIM, STATE_DIM)
    flops = {}
    for name in ("base", "a0", "mindvla") + (("online-vggt",) if online else ()):
        vggt = Aggregator(vcfg).to(device).eval().requires_grad_(False) if name == "online-vggt" else None
        row = Row(name, cfgs[name], device, ACTION_DIM, STATE_DIM, vggt)
        flops[name] = count_flops(row, data)
        del row, vggt
    out = {"preset": preset, "device": device, "batch": batch, "vggt": vggt_kind, "flops_only": True,
           **{f"gflops_{k.replace('-', '_')}": round(v / 1e9, 2) for k, v in flops.items()},
           "a0_flops_ratio": round(flops["a0"] / flops["base"], 4),
           "mindvla_flops_ratio": round(flops["mindvla"] / flops["base"], 4),
           "losses_flops_ratio": round(flops["mindvla"] / flops["a0"], 4)}
    if online:
        out["online_vggt_flops_ratio"] = round(flops["online-vggt"] / flops["base"], 4)
    return out


def time_row(preset: str, name: str = "mindvla", batch: int = 32, device: str = "cpu", warmup: int = 1,
             repeats: int = 2) -> float:
    """Median ms of one training step of one row (``base``, ``a0`` or ``mindvla``), that row alone in memory."""
    cfgs, _ = _configs(preset, "small")
    row = Row(name, cfgs[name], device, ACTION_DIM, STATE_DIM)
    data = make_batch(cfgs["mindvla"].model, batch, ACTION_DIM, STATE_DIM)
    times = [row.step(data) for _ in range(warmup + repeats)][warmup:]
    return statistics.median(times)


def _configs(preset: str, vggt_kind: str) -> tuple[dict[str, Any], VGGTConfig]:
    """The four rows' configs (base, a0, mindvla, online-vggt) and the VGGT the heads map to."""
    enc: list[str] = []
    if preset == "paper":  # frozen encoders of the official sizes, random weights (same compute)
        from benchmarks.latency import DEFAULT_ENCODERS, random_paper_encoders

        paths = random_paper_encoders(DEFAULT_ENCODERS)
        enc = [f"model.vision_path={paths['vision_path']}", f"model.text_path={paths['text_path']}"]
    cfgs = {"base": make_config(preset, None, enc + ["model.object_queries=false", "objective.use_tri=false",
                                                      "objective.use_geo=false"]),
            "a0": make_config(preset, "A0", enc), "mindvla": make_config(preset, "A6", enc),
            "online-vggt": make_config(preset, "A2", enc)}
    vcfg = _vggt_config(vggt_kind)
    for cfg in cfgs.values():  # the projection heads map to this VGGT's width
        cfg.model.teacher_dim = 2 * vcfg.embed_dim
    return cfgs, vcfg


def measure(preset: str = "tiny", batch: int = 32, device: str = "cpu", vggt_kind: str = "small",
            warmup: int = 2, repeats: int = 10, online: bool = True) -> dict[str, Any]:
    cfgs, vcfg = _configs(preset, vggt_kind)
    base_cfg, a0_cfg, mind_cfg, sf_cfg = (cfgs[k] for k in ("base", "a0", "mindvla", "online-vggt"))
    torch.manual_seed(0)
    vggt = Aggregator(vcfg).to(device).eval().requires_grad_(False)
    rows = [Row("base", base_cfg, device, ACTION_DIM, STATE_DIM), Row("a0", a0_cfg, device, ACTION_DIM, STATE_DIM),
            Row("mindvla", mind_cfg, device, ACTION_DIM, STATE_DIM)]
    if online:
        rows.append(Row("online-vggt", sf_cfg, device, ACTION_DIM, STATE_DIM, vggt))
    data = make_batch(mind_cfg.model, batch, ACTION_DIM, STATE_DIM)
    flops = {r.name: count_flops(r, data) for r in rows}
    for i in range(warmup + repeats):
        for r in rows:
            ms = r.step(data)
            if i >= warmup:
                r.times.append(ms)
    med = {r.name: statistics.median(r.times) if r.times else float("nan") for r in rows}
    return {"preset": preset, "device": device, "batch": batch, "vggt": vggt_kind, "repeats": repeats,
            "base_ms": round(med["base"], 2), "a0_ms": round(med["a0"], 2), "mindvla_ms": round(med["mindvla"], 2),
            "online_vggt_ms": round(med["online-vggt"], 2) if online else None,
            "mindvla_ratio": round(med["mindvla"] / med["base"], 4), "a0_ratio": round(med["a0"] / med["base"], 4),
            "losses_ratio": round(med["mindvla"] / med["a0"], 4),
            "gflops_base": round(flops["base"] / 1e9, 2), "gflops_a0": round(flops["a0"] / 1e9, 2),
            "gflops_mindvla": round(flops["mindvla"] / 1e9, 2),
            "mindvla_flops_ratio": round(flops["mindvla"] / flops["base"], 4),
            "losses_flops_ratio": round(flops["mindvla"] / flops["a0"], 4),
            "online_vggt_ratio": round(med["online-vggt"] / med["base"], 4) if online else None,
            "threads": torch.get_num_threads()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mindvla bench train-overhead", description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="tiny")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--vggt", default="small", help="official (VGGT-1B size) or small")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--no-online-vggt", action="store_true", help="time base and Mind-VLA only")
    p.add_argument("--flops-only", action="store_true",
                   help="count each row's FLOPs, one row in memory at a time; no timing")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.flops_only:
        r = measure_flops(args.preset, args.batch, args.device, args.vggt, online=not args.no_online_vggt)
        if args.json:
            print(json.dumps(r))
        else:
            print(f"preset {r['preset']}, batch {r['batch']}, GFLOPs of one step (forward + backward)")
            print(f"base {r['gflops_base']}, a0 {r['gflops_a0']} (x{r['a0_flops_ratio']} base), "
                  f"mindvla {r['gflops_mindvla']} (x{r['mindvla_flops_ratio']} base, x{r['losses_flops_ratio']} a0)")
        return 0
    r = measure(args.preset, args.batch, args.device, args.vggt, args.warmup, args.repeats,
                online=not args.no_online_vggt)
    if args.json:
        print(json.dumps(r))
    else:
        print(f"preset {r['preset']}, {r['device']}, batch {r['batch']}, VGGT {r['vggt']}, median of {r['repeats']}")
        print(f"{'row':<12} {'ms/step':>9} {'x base':>7} {'x a0':>7}")
        print(f"{'base':<12} {r['base_ms']:>9.1f} {1.0:>7.3f}")
        print(f"{'a0':<12} {r['a0_ms']:>9.1f} {r['a0_ratio']:>7.3f} {1.0:>7.3f}")
        print(f"{'mindvla':<12} {r['mindvla_ms']:>9.1f} {r['mindvla_ratio']:>7.3f} {r['losses_ratio']:>7.3f}")
        if r["online_vggt_ms"] is not None:
            print(f"{'online-vggt':<12} {r['online_vggt_ms']:>9.1f} {r['online_vggt_ratio']:>7.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
