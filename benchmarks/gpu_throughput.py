"""Paper-preset training-step throughput and MFU in bf16 (run it when a GPU is lent).

    mindvla bench gpu-throughput [--batch 8] [--steps 20] [--json]

One process, one GPU, random weights of the paper sizes (GPT-2 24 x 1024 backbone, frozen ViT-B/16
MAE and CLIP text of the official sizes, DiT head), all five losses (L_act, L_pred, L_dyn, L_tri, L_geo)
with cached teacher features, AdamW, bf16 autocast. MFU = achieved model FLOP/s over the GPU's dense
bf16 peak; model FLOPs per step are counted as 6 x trainable params x tokens through them plus 2 x frozen
params x tokens through the frozen encoders (attention score FLOPs added for the backbone).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from typing import Any

import torch

# Dense bf16 peak FLOP/s (no sparsity) by device-name substring.
PEAK_BF16 = {"H200": 989e12, "H100": 989e12, "A100": 312e12, "L40S": 362e12, "A10": 125e12, "4090": 165e12}


def peak_flops(name: str) -> float | None:
    return next((v for k, v in PEAK_BF16.items() if k in name), None)


def model_flops(model: Any, cfg: Any, batch: int) -> float:
    """Approximate FLOPs of one training step (forward + backward)."""
    m = cfg.model
    T = m.history
    S = model.tokens_per_step
    n_tok = batch * T * S
    backbone = sum(p.numel() for p in model.backbone.parameters())
    attn = 2 * 2 * m.n_layer * (T * S) ** 2 * m.n_embd * batch  # QK^T and AV
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    frozen = sum(p.numel() for p in model.parameters() if not p.requires_grad)
    images = batch * T * len(m.cameras)
    patches = (m.image_size // 16) ** 2 + 1
    other = trainable - backbone
    return (6 * backbone * n_tok + 3 * attn + 6 * other * images * patches / 4
            + 2 * frozen * images * patches)


def measure(batch: int = 8, steps: int = 20, warmup: int = 5) -> dict[str, Any]:
    from benchmarks.latency import DEFAULT_ENCODERS, random_paper_encoders
    from benchmarks.train_overhead import make_batch
    from mindvla.config import make_config
    from mindvla.model.vla import MindVLA
    from mindvla.objectives import compute_losses

    if not torch.cuda.is_available():
        raise SystemExit("mindvla bench gpu-throughput: no CUDA device here (run it on a GPU machine)")
    paths = random_paper_encoders(DEFAULT_ENCODERS)
    cfg = make_config("paper", "A6", [f"model.vision_path={paths['vision_path']}",
                                      f"model.text_path={paths['text_path']}"])
    torch.manual_seed(0)
    model = MindVLA(cfg.model, 7, 8, None).cuda().train()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4, fused=True)
    data = {k: v.cuda() for k, v in make_batch(cfg.model, batch, 7, 8).items()}
    times = []
    for i in range(warmup + steps):
        torch.cuda.synchronize()
        t = time.perf_counter()
        with torch.autocast("cuda", torch.bfloat16):
            loss = compute_losses(model, data, cfg.objective)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        torch.cuda.synchronize()
        if i >= warmup:
            times.append(time.perf_counter() - t)
    step_s = statistics.median(times)
    name = torch.cuda.get_device_name(0)
    flops = model_flops(model, cfg, batch)
    peak = peak_flops(name)
    return {"device": name, "batch": batch, "step_ms": round(step_s * 1000, 2),
            "samples_per_s": round(batch / step_s, 2), "model_tflops_per_step": round(flops / 1e12, 3),
            "achieved_tflops": round(flops / step_s / 1e12, 2),
            "mfu": None if peak is None else round(flops / step_s / peak, 4),
            "max_mem_gib": round(torch.cuda.max_memory_allocated() / 2**30, 2),
            "params_trainable": sum(p.numel() for p in model.parameters() if p.requires_grad)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mindvla bench gpu-throughput", description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    r = measure(args.batch, args.steps, args.warmup)
    if args.json:
        print(json.dumps(r))
    else:
        for k, v in r.items():
            print(f"{k:<24} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
