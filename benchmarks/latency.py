"""Action-chunk latency: the base model (no object queries) vs Mind-VLA (object queries retained).

    mindvla bench latency                       # tiny preset, CPU
    mindvla bench latency --presets tiny,paper --repeats 10 --json
    python -m benchmarks.latency --device cuda --presets paper

Both models are built from the same preset with the same seed; the only difference is
``model.object_queries`` (the 9 object queries stay at inference: the action queries attend to them).
Nothing of L_tri / L_geo runs at inference. One timed call = encode the observation window and sample
one action chunk (DDIM 10 steps with classifier-free guidance), batch 1. Warm-up calls first, then the
median of ``repeats`` calls; the models alternate call by call so drift hits all alike. Inference computes
no query of a past window step (``MindVLA.last_action_cond``); the ``full_window`` legs time the path
that did (every step's queries, as training needs), same models and condition, for the before/after.
Each leg's floating-point operations (torch's FLOP counter) are reported too: on a shared CPU the paper
preset's wall clock varies by more than the difference being measured.

The paper preset's frozen encoders (ViTMAE ViT-B/16, CLIP text) need local weights; for timing they are
random ViT-B/16 MAE and CLIP-B/32 text models of the official sizes, saved once to a cache dir
(``--encoders``), which costs the same compute as the real weights.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch

from mindvla.config import make_config
from mindvla.model.vla import MindVLA

DEFAULT_ENCODERS = Path.home() / ".cache" / "mindvla" / "bench-encoders"


def random_paper_encoders(root: Path) -> dict[str, str]:
    """Random-weight ViTMAE (ViT-B/16, 224²) and CLIP text (B/32) dirs of the official sizes."""
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer, ViTMAEConfig, ViTMAEModel

    mae, clip = root / "vitmae-base-random", root / "clip-text-b32-random"
    if not (mae / "config.json").exists():
        torch.manual_seed(0)
        ViTMAEModel(ViTMAEConfig(mask_ratio=0.0)).save_pretrained(mae)
    if not (clip / "config.json").exists():
        torch.manual_seed(0)
        CLIPTextModel(CLIPTextConfig()).save_pretrained(clip)
        _write_tiny_clip_tokenizer(clip)
    CLIPTokenizer.from_pretrained(clip)  # fails loudly if the dir is incomplete
    return {"vision_path": str(mae), "text_path": str(clip)}


def _write_tiny_clip_tokenizer(path: Path) -> None:
    """A byte-level BPE vocabulary covering lowercase words (enough to tokenise instructions)."""
    try:  # transformers < 5 kept it with the CLIP tokenizer
        from transformers.models.clip.tokenization_clip import bytes_to_unicode
    except ImportError:
        from transformers.convert_slow_tokenizer import bytes_to_unicode

    chars = sorted(set(bytes_to_unicode().values()))
    vocab = {c: i for i, c in enumerate(chars)}
    vocab.update({c + "</w>": len(vocab) + i for i, c in enumerate(chars)})
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    (path / "vocab.json").write_text(json.dumps(vocab))
    (path / "merges.txt").write_text("#version: 0.2\n")


def build_models(preset: str, device: str, encoders: Path) -> tuple[MindVLA, MindVLA, Any]:
    overrides = []
    if preset == "paper":
        paths = random_paper_encoders(encoders)
        overrides = [f"model.vision_path={paths['vision_path']}", f"model.text_path={paths['text_path']}"]
    models = []
    for queries in (False, True):  # the base model has no object queries at all
        cfg = make_config(preset, None, overrides + [f"model.object_queries={queries}", f"objective.use_tri={queries}"])
        torch.manual_seed(0)
        vocab = None if cfg.model.text == "clip" else 64
        model = MindVLA(cfg.model, action_dim=7, state_dim=8, vocab_size=vocab, infer=cfg.infer)
        models.append(model.to(device).eval())
    return models[0], models[1], models[1].cfg


def make_obs(cfg: Any, device: str, batch: int = 1, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    T, C, S = cfg.history, len(cfg.cameras), cfg.image_size
    L = cfg.max_text_tokens
    text = torch.randint(1, 50, (batch, L), generator=g)
    mask = torch.zeros(batch, L, dtype=torch.bool)
    mask[:, :12] = True
    return {
        "images": torch.rand(batch, T, C, 3, S, S, generator=g).to(device),
        "state": torch.randn(batch, T, 8, generator=g).to(device),
        "text": text.to(device), "text_mask": mask.to(device),
        "valid": torch.ones(batch, T, dtype=torch.bool, device=device),
    }


def _timed(model: MindVLA, obs: dict[str, torch.Tensor], device: str, full_window: bool = False) -> float:
    """One action chunk; ``full_window``: the earlier inference path, which also computed every past step's
    queries (no token reads them; the condition is the same)."""
    gen = torch.Generator(device=device).manual_seed(0)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    t = time.perf_counter()
    if full_window:
        model.action_head.sample(model(obs, heads=False).action_cond[:, -1], generator=gen)
    else:
        model.sample_actions(obs, generator=gen)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    return (time.perf_counter() - t) * 1000.0


def _flops(model: MindVLA, obs: dict[str, torch.Tensor], device: str, full_window: bool = False) -> int:
    """Floating-point operations of one timed call (torch's FLOP counter: matmuls, convolutions,
    attention), a machine-independent figure beside the noisy wall clock."""
    from torch.utils.flop_counter import FlopCounterMode

    flags = [p.requires_grad for p in model.parameters()]
    model.requires_grad_(False)  # the counter's module tracker hooks tensors that require grad
    try:
        with FlopCounterMode(display=False) as counter:
            _timed(model, obs, device, full_window)
    finally:
        for p, f in zip(model.parameters(), flags):
            p.requires_grad_(f)
    return int(counter.get_total_flops())


def measure(preset: str, device: str = "cpu", warmup: int = 3, repeats: int = 20,
            encoders: Path = DEFAULT_ENCODERS) -> dict[str, Any]:
    base, mind, cfg = build_models(preset, device, encoders)
    obs = make_obs(cfg, device)
    legs = {"base": (base, False), "mindvla": (mind, False), "base_full": (base, True), "mindvla_full": (mind, True)}
    times: dict[str, list[float]] = {k: [] for k in legs}
    with torch.inference_mode():
        for i in range(warmup + repeats):
            for k, (model, full) in legs.items():
                ms = _timed(model, obs, device, full)
                if i >= warmup:
                    times[k].append(ms)
    with torch.no_grad():  # the FLOP counter does not run under inference_mode
        flops = {k: _flops(model, obs, device, full) for k, (model, full) in legs.items()}
    med = {k: statistics.median(v) for k, v in times.items()}
    b, m = med["base"], med["mindvla"]
    n_params = lambda mod: sum(p.numel() for p in mod.parameters())  # noqa: E731
    return {"preset": preset, "device": device, "base_ms": round(b, 3), "mindvla_ms": round(m, 3),
            "ratio": round(m / b, 4), "base_full_window_ms": round(med["base_full"], 3),
            "mindvla_full_window_ms": round(med["mindvla_full"], 3),
            "ratio_full_window": round(med["mindvla_full"] / med["base_full"], 4),
            "gflops_base": round(flops["base"] / 1e9, 3), "gflops_mindvla": round(flops["mindvla"] / 1e9, 3),
            "flops_ratio": round(flops["mindvla"] / flops["base"], 4),
            "flops_ratio_full_window": round(flops["mindvla_full"] / flops["base_full"], 4), "repeats": repeats,
            "warmup": warmup,
            "tokens_per_step_base": base.tokens_per_step, "tokens_per_step_mindvla": mind.tokens_per_step,
            "history": cfg.history, "params_base": n_params(base), "params_mindvla": n_params(mind),
            "threads": torch.get_num_threads()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mindvla bench latency", description=__doc__.splitlines()[0])
    p.add_argument("--presets", default="tiny", help="comma-separated presets (tiny, paper)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = default)")
    p.add_argument("--encoders", type=Path, default=DEFAULT_ENCODERS, help="cache dir for random paper encoders")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = [measure(pr.strip(), args.device, args.warmup, args.repeats, args.encoders)
            for pr in args.presets.split(",") if pr.strip()]
    if args.json:
        print(json.dumps(rows[0] if len(rows) == 1 else {"rows": rows}))
    else:
        print(f"{'preset':<8} {'device':<6} {'base ms':>9} {'Mind-VLA ms':>12} {'ratio':>7}  "
              f"{'(past queries computed: base, Mind-VLA, ratio)':>48}  tokens/step")
        for r in rows:
            print(f"{r['preset']:<8} {r['device']:<6} {r['base_ms']:>9.2f} {r['mindvla_ms']:>12.2f} "
                  f"{r['ratio']:>7.3f}  {r['base_full_window_ms']:>20.2f} {r['mindvla_full_window_ms']:>12.2f} "
                  f"{r['ratio_full_window']:>7.3f}     {r['tokens_per_step_base']} -> {r['tokens_per_step_mindvla']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
