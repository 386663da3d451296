"""Action-chunk latency: the base model (no object queries) vs Mind-VLA (object queries retained).

    mindvla bench latency                       # tiny preset, CPU
    mindvla bench latency --presets tiny,paper --repeats 10 --json
    python -m benchmarks.latency --device cuda --presets paper

Both models are built from the same preset with the same seed; the only difference is
``model.object_queries`` (the 9 object queries stay at inference: the action queries attend to them).
Nothing of L_tri / L_geo runs at inference. One timed call = encode the observation window and sample
one action chunk (DDIM 10 steps with classifier-free guidance), batch 1. Warm-up calls first, then the
median of ``repeats`` calls; the two models alternate call by call so drift hits both alike.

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
    from transformers.models.clip.tokenization_clip import bytes_to_unicode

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


def _timed(model: MindVLA, obs: dict[str, torch.Tensor], device: str) -> float:
    gen = torch.Generator(device=device).manual_seed(0)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    t = time.perf_counter()
    model.sample_actions(obs, generator=gen)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    return (time.perf_counter() - t) * 1000.0


def measure(preset: str, device: str = "cpu", warmup: int = 3, repeats: int = 20,
            encoders: Path = DEFAULT_ENCODERS) -> dict[str, Any]:
    base, mind, cfg = build_models(preset, device, encoders)
    obs = make_obs(cfg, device)
    with torch.inference_mode():
        for _ in range(warmup):
            _timed(base, obs, device)
            _timed(mind, obs, device)
        tb, tm = [], []
        for _ in range(repeats):
            tb.append(_timed(base, obs, device))
            tm.append(_timed(mind, obs, device))
    b, m = statistics.median(tb), statistics.median(tm)
    n_params = lambda mod: sum(p.numel() for p in mod.parameters())  # noqa: E731
    return {"preset": preset, "device": device, "base_ms": round(b, 3), "mindvla_ms": round(m, 3),
            "ratio": round(m / b, 4), "repeats": repeats, "warmup": warmup,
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
        print(f"{'preset':<8} {'device':<6} {'base ms':>9} {'Mind-VLA ms':>12} {'ratio':>7}  tokens/step")
        for r in rows:
            print(f"{r['preset']:<8} {r['device']:<6} {r['base_ms']:>9.2f} {r['mindvla_ms']:>12.2f} "
                  f"{r['ratio']:>7.3f}  {r['tokens_per_step_base']} -> {r['tokens_per_step_mindvla']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
