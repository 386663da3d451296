"""Configs for Mind-VLA runs: dataclasses, presets, named variants, JSON I/O and --set overrides.

A run's ``config.json`` is the whole truth of that run. Fields a user most likely changes:
``train.steps``, ``train.batch_size``, ``train.lr``, ``objective.*`` (which losses), ``model.n_layer``/
``model.n_embd`` (size) and the ``model.*_path`` fields that point at local teacher/encoder weights.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from mindvla.errors import UserError


class ConfigError(UserError, ValueError):
    """A config value, key or file that cannot be used; the message is one line for the user."""


@dataclass
class ModelConfig:
    # --- backbone (GPT-2 style, block-causal over time) ---
    n_layer: int = 12  # transformer layers; must contain every index in align_layers
    n_head: int = 4  # attention heads
    n_embd: int = 128  # width
    dropout: float = 0.0  # dropout in the backbone
    gpt2_path: str | None = None  # optional local HF GPT-2 dir to initialise the backbone from
    # --- observation encoders ---
    image_size: int = 64  # side of the square camera images fed to the vision encoder
    cameras: tuple[str, ...] = ("agentview_rgb", "eye_in_hand_rgb")  # demo obs keys, in token order
    vision: str = "cnn"  # "cnn": small trainable conv encoder; "mae": frozen ViTMAEModel from vision_path
    vision_path: str | None = None  # local dir with a transformers ViTMAEModel (paper preset)
    vision_width: int = 64  # channels of the small conv encoder (vision="cnn")
    vision_readout: str = "mean"  # CLS of the conv encoder: "mean" of its cells | "keypoints" (spatial softmax)
    vision_norm: str = "layer"  # encoder features -> tokens: "layer" (per token) | "batch" (BatchNorm, see vision.py)
    n_resampler_latents: int = 4  # perceiver-resampler tokens per camera (paper: 16)
    resampler_depth: int = 1  # perceiver-resampler layers (paper: 3)
    text: str = "small"  # "small": trainable text encoder over a vocabulary built from the data; "clip"
    text_path: str | None = None  # local dir with a transformers CLIPTextModel (text="clip")
    max_text_tokens: int = 24  # instruction length after tokenisation
    history: int = 2  # observation steps in the window (paper: 7 LIBERO, 10 CALVIN)
    use_state: bool = True  # False: the state token gets zeros, not the proprio (a copycat shortcut on few demos)
    # --- query groups (appended per timestep) ---
    n_dream_queries: int = 4  # dream queries (future frame + dynamic regions)
    object_queries: bool = True  # False = the DreamVLA base model (no object-level queries)
    n_object_queries: int = 9  # object-level queries (Mind-VLA)
    n_action_queries: int = 3  # action queries
    future_offset: int = 3  # dream queries predict the frame at t + future_offset
    dream_patch: int = 16  # patch side of the MAE-style future-frame decoder
    dream_dec_width: int = 64  # future-frame decoder width
    dream_dec_depth: int = 1  # future-frame decoder transformer layers
    head_hidden: int = 0  # hidden width of the 2-layer latent / projection heads (0 = n_embd)
    # --- Mind-VLA supervision shapes ---
    latent_shape: tuple[int, int, int, int] = (3, 4, 7, 7)  # three-view latent [3, C, h, w]; targets area-pooled to it
    align_layers: tuple[int, ...] = (3, 6, 9, 11)  # VLA layers whose visual tokens are aligned (L_geo)
    teacher_layers: tuple[int, ...] = (4, 11, 17, 23)  # VGGT layers they are aligned to
    teacher_dim: int = 2048  # VGGT feature width (2 x 1024)
    # --- action head (DiT over the action chunk) ---
    chunk: int = 3  # actions predicted per step
    dit_layers: int = 2  # DiT blocks
    dit_width: int = 128  # DiT width
    dit_heads: int = 4  # DiT attention heads
    diffusion_train_steps: int = 100  # DDPM steps (squaredcos_cap_v2, epsilon prediction)
    diffusion_infer_steps: int = 10  # DDIM steps at inference
    diffusion_prediction: str = "epsilon"  # what the DiT predicts: "epsilon" (DreamVLA) or "sample" (the clean chunk)
    diffusion_t_bias: float = 1.0  # training timesteps t/T ~ Beta(a, 1): 1 = uniform (DDPM); > 1 favours noisy ones
    dit_cond_norm: str = "none"  # "batch": BatchNorm the action-query outputs before the DiT reads them (dit.py)
    dit_cond_skip: bool = False  # "sample" prediction: add a linear map of the condition to the clean chunk (dit.py)
    cond_dropout: float = 0.1  # classifier-free guidance: condition dropout while training
    cfg_scale: float = 1.5  # classifier-free guidance scale at inference
    temporal_ensemble: bool = False  # average overlapping chunks at inference


@dataclass
class ObjectiveConfig:
    use_act: bool = True  # L_act: diffusion loss on the action chunk
    use_pred: bool = True  # L_pred: future-frame prediction from the dream queries
    use_dyn: bool = True  # L_dyn: dynamic-region weighted reconstruction
    use_tri: bool = True  # L_tri: object queries predict the three-view VAE latents
    use_geo: bool = True  # L_geo: cosine alignment of visual tokens to VGGT features
    lambda_pred: float = 0.1  # weight of L_pred
    lambda_dyn: float = 0.1  # weight of L_dyn
    lambda_tri: float = 0.01  # weight of L_tri (the seed's value)
    lambda_geo: float = 0.1  # weight of L_geo (the seed's value)
    dyn_threshold: float = 0.05  # L_dyn without a dyn_mask: pixels whose colour changes by more are dynamic
    geo_target: str = "canonical"  # "canonical" target views | "scene" frame | "crop" of the target
    temporal_assignment: bool = True  # False: every step supervised by the first target (A5)


@dataclass
class TrainConfig:
    steps: int = 2000  # optimiser steps
    batch_size: int = 32  # windows per step (per process under DDP)
    lr: float = 3e-4  # peak learning rate
    weight_decay: float = 0.01  # AdamW weight decay
    betas: tuple[float, float] = (0.9, 0.95)  # AdamW betas
    warmup_steps: int = 100  # linear warm-up, then cosine to min_lr_ratio * lr
    min_lr_ratio: float = 0.1  # final learning rate as a fraction of lr
    grad_clip: float = 1.0  # max global grad norm
    ema_decay: float = 0.0  # > 0: checkpoints hold an EMA of the weights, decay 1 - (1 + step)^-0.75 capped here
    checkpoint_every: int = 500  # steps between checkpoints (and always at the end)
    log_every: int = 10  # steps between metrics.csv rows
    seed: int = 0  # seeds torch, numpy and the data order
    num_workers: int = 0  # threads that build the next batches while a step trains (at least 1)
    augment: bool = True  # random-shift augmentation of the images
    balance_tasks: bool = False  # draw every task's windows equally often (tasks with shorter demos oversampled)
    action_norm: str = "global"  # action min/max over all demos, or per "instruction" (data/normalize.py)
    bf16: bool = True  # bf16 autocast on GPU (ignored on CPU)
    threads: int = 0  # torch CPU threads (0 = torch default)


@dataclass
class Config:
    preset: str = "tiny"  # the preset this config started from
    variant: str = "A6"  # ablation variant name (A0..A6, TC)
    model: ModelConfig = field(default_factory=ModelConfig)
    objective: ObjectiveConfig = field(default_factory=ObjectiveConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


# ---------------------------------------------------------------- presets


def _paper() -> Config:
    """The seed's model: DreamVLA sizes (GPT-2 medium backbone, MAE ViT-B/16, CLIP text, DiT-B head)."""
    return Config(
        preset="paper",
        model=ModelConfig(
            n_layer=24, n_head=16, n_embd=1024, dropout=0.1, image_size=224, vision="mae",
            n_resampler_latents=16, text="clip", max_text_tokens=77, history=7, n_dream_queries=9,
            latent_shape=(3, 4, 28, 28), align_layers=(3, 6, 9, 11), dit_layers=12, dit_width=768,
            dit_heads=12, resampler_depth=3, dream_patch=16, dream_dec_width=512, dream_dec_depth=4,
            head_hidden=1024,
        ),
        train=TrainConfig(steps=100_000, batch_size=8, lr=1e-4, warmup_steps=2000, checkpoint_every=5000,
                          log_every=50, num_workers=4),
    )


def _tiny() -> Config:
    """CPU-trainable in minutes; the same structure as paper (12 layers so {3,6,9,11} exist)."""
    return Config(preset="tiny")


PRESETS = {"paper": _paper, "tiny": _tiny}

# Ablation variants (the seed's Table III). Each is the full set of objective switches the seed varies
# (L_tri on/off, L_geo on/off, L_geo's VGGT target, temporal target assignment); everything else --
# backbone, object queries, initial checkpoint, base objective (L_act, L_pred, L_dyn), optimiser and
# seed -- is shared, so ``diff(make_config(v), make_config("A6"))`` lists only these switches.
# The object queries are kept in every variant (A0, A2, A3 included): the grid then compares training
# signals on one architecture with one parameter set, and one initial checkpoint loads into all of
# them. Without L_tri the queries are ordinary learned tokens that the action queries may read (L_act
# trains them). The strict DreamVLA baseline of the main table is ``--variant A0 --set
# model.object_queries=false``.
VARIANTS: dict[str, dict[str, Any]] = {
    "A0": {"objective.use_tri": False, "objective.use_geo": False, "objective.geo_target": "canonical",
           "objective.temporal_assignment": True},
    "A1": {"objective.use_tri": True, "objective.use_geo": False, "objective.geo_target": "canonical",
           "objective.temporal_assignment": True},
    "A2": {"objective.use_tri": False, "objective.use_geo": True, "objective.geo_target": "scene",
           "objective.temporal_assignment": True},
    "A3": {"objective.use_tri": False, "objective.use_geo": True, "objective.geo_target": "canonical",
           "objective.temporal_assignment": True},
    "A4": {"objective.use_tri": True, "objective.use_geo": True, "objective.geo_target": "scene",
           "objective.temporal_assignment": True},
    "A5": {"objective.use_tri": True, "objective.use_geo": True, "objective.geo_target": "canonical",
           "objective.temporal_assignment": False},
    "A6": {"objective.use_tri": True, "objective.use_geo": True, "objective.geo_target": "canonical",
           "objective.temporal_assignment": True},
    "TC": {"objective.use_tri": True, "objective.use_geo": True, "objective.geo_target": "crop",
           "objective.temporal_assignment": True},
}

VARIANT_DESCRIPTIONS = {
    "A0": "base (DreamVLA objectives only)",
    "A1": "+ L_tri only",
    "A2": "matched Spatial-Forcing reimplementation: L_geo to scene-frame VGGT, no L_tri",
    "A3": "L_geo only, canonical target views",
    "A4": "L_tri + scene-VGGT control",
    "A5": "Mind-VLA without temporal target assignment (first target throughout)",
    "A6": "full Mind-VLA",
    "TC": "target-crop control: L_geo to the target's crop",
}


def make_config(preset: str = "tiny", variant: str | None = None, overrides: list[str] | None = None) -> Config:
    """A validated config from a preset, an optional variant and ``key=value`` overrides."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; valid: {', '.join(PRESETS)}")
    cfg = PRESETS[preset]()
    if variant is not None:
        if variant not in VARIANTS:
            raise ConfigError(f"unknown variant {variant!r}; valid: {', '.join(VARIANTS)}")
        cfg.variant = variant
        for key, value in VARIANTS[variant].items():
            set_value(cfg, key, value)
    for item in overrides or []:
        apply_override(cfg, item)
    validate(cfg)
    return cfg


# ---------------------------------------------------------------- overrides and (de)serialisation


def _resolve(cfg: Config, key: str) -> tuple[Any, dataclasses.Field]:
    obj: Any = cfg
    parts = key.split(".")
    for i, name in enumerate(parts):
        by_name = {f.name: f for f in fields(obj)}
        if name not in by_name:
            where = ".".join(parts[:i]) or "config"
            raise ConfigError(f"unknown config key {key!r}: {where} has {', '.join(by_name)}")
        f = by_name[name]
        if i == len(parts) - 1:
            return obj, f
        obj = getattr(obj, name)
        if not dataclasses.is_dataclass(obj):
            raise ConfigError(f"unknown config key {key!r}: {'.'.join(parts[: i + 1])} is not a section")
    raise ConfigError(f"empty config key {key!r}")


def _coerce(value: Any, annotation: Any, key: str) -> Any:
    hints = annotation
    origin = typing.get_origin(hints)
    args = typing.get_args(hints)
    if origin in (typing.Union, types.UnionType):
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            if type(None) in args:
                return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], key)
    if origin is tuple:
        if isinstance(value, str):
            value = json.loads(value) if value.strip().startswith("[") else [v for v in value.split(",") if v]
        if not isinstance(value, list | tuple):
            raise ConfigError(f"config key {key!r} needs a list, got {value!r}")
        elem = args[0] if args else str
        return tuple(_coerce(v, elem, key) for v in value)
    try:
        if hints is bool:
            if isinstance(value, str):
                if value.lower() in ("1", "true", "yes", "on"):
                    return True
                if value.lower() in ("0", "false", "no", "off"):
                    return False
                raise ValueError
            if isinstance(value, bool):
                return value
            raise ValueError
        if hints is int:
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError
            return int(value)
        if hints is float:
            if isinstance(value, bool):
                raise ValueError
            return float(value)
        if hints is str:
            if not isinstance(value, str):
                raise ValueError
            return value
    except (TypeError, ValueError):
        raise ConfigError(f"config key {key!r} needs {getattr(hints, '__name__', hints)}, got {value!r}") from None
    return value


def set_value(cfg: Config, key: str, value: Any) -> None:
    obj, f = _resolve(cfg, key)
    if dataclasses.is_dataclass(getattr(obj, f.name)):
        raise ConfigError(f"config key {key!r} is a section, set one of its fields")
    hints = typing.get_type_hints(type(obj))
    setattr(obj, f.name, _coerce(value, hints[f.name], key))


def apply_override(cfg: Config, item: str) -> None:
    """Apply one ``section.key=value`` override."""
    if "=" not in item:
        raise ConfigError(f"override {item!r} is not key=value")
    key, value = item.split("=", 1)
    set_value(cfg, key.strip(), value.strip())


def to_dict(cfg: Config) -> dict[str, Any]:
    return asdict(cfg)


def from_dict(data: dict[str, Any], source: str = "config") -> Config:
    """Inverse of to_dict; unknown keys are an error naming ``source``."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a JSON object")
    # keys the file leaves out take the values of its preset (a paper config.json stays paper-sized)
    preset = data.get("preset", "tiny")
    cfg = PRESETS[preset]() if isinstance(preset, str) and preset in PRESETS else Config()
    for key, value in data.items():
        if key in ("model", "objective", "train"):
            if not isinstance(value, dict):
                raise ConfigError(f"{source}: section {key!r} must be an object")
            for sub, v in value.items():
                try:
                    set_value(cfg, f"{key}.{sub}", v)
                except ConfigError as e:
                    raise ConfigError(f"{source}: {e}") from None
        else:
            try:
                set_value(cfg, key, value)
            except ConfigError as e:
                raise ConfigError(f"{source}: {e}") from None
    validate(cfg)
    return cfg


def load_config(path: str | Path) -> Config:
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    return from_dict(data, source=str(path))


def save_config(cfg: Config, path: str | Path) -> None:
    from mindvla.runs import atomic_write_text

    atomic_write_text(path, json.dumps(to_dict(cfg), indent=2) + "\n")


def diff(a: Config, b: Config) -> dict[str, tuple[Any, Any]]:
    """Flat ``{key: (a, b)}`` of the fields where two configs differ."""
    out: dict[str, tuple[Any, Any]] = {}

    def walk(x: Any, y: Any, prefix: str) -> None:
        for f in fields(x):
            vx, vy = getattr(x, f.name), getattr(y, f.name)
            key = f"{prefix}{f.name}"
            if dataclasses.is_dataclass(vx):
                walk(vx, vy, key + ".")
            elif vx != vy:
                out[key] = (vx, vy)

    walk(a, b, "")
    return out


def validate(cfg: Config) -> None:
    m, o = cfg.model, cfg.objective
    if cfg.preset not in PRESETS:
        raise ConfigError(f"preset must be one of {', '.join(PRESETS)}, got {cfg.preset!r}")
    if m.n_embd % m.n_head:
        raise ConfigError(f"model.n_embd ({m.n_embd}) must be divisible by model.n_head ({m.n_head})")
    if any(not 0 <= j < m.n_layer for j in m.align_layers):
        raise ConfigError(f"model.align_layers {list(m.align_layers)} must lie in [0, {m.n_layer})")
    if len(m.align_layers) != len(m.teacher_layers):
        raise ConfigError("model.align_layers and model.teacher_layers must have the same length")
    if m.vision == "cnn" and (m.vision_width < 16 or m.vision_width % 16):
        raise ConfigError(f"model.vision_width must be a positive multiple of 16 (GroupNorm of 8 groups on "
                          f"width/2), got {m.vision_width}")
    if m.diffusion_prediction not in ("epsilon", "sample"):
        raise ConfigError(f"model.diffusion_prediction must be 'epsilon' or 'sample', got {m.diffusion_prediction!r}")
    if m.vision_readout not in ("mean", "keypoints"):
        raise ConfigError(f"model.vision_readout must be 'mean' or 'keypoints', got {m.vision_readout!r}")
    if m.diffusion_t_bias < 1.0:
        raise ConfigError(f"model.diffusion_t_bias must be >= 1 (1 = uniform timesteps), got {m.diffusion_t_bias}")
    if m.dit_cond_norm not in ("none", "batch"):
        raise ConfigError(f"model.dit_cond_norm must be 'none' or 'batch', got {m.dit_cond_norm!r}")
    if m.dit_cond_skip and m.diffusion_prediction != "sample":
        raise ConfigError("model.dit_cond_skip needs model.diffusion_prediction=sample (it adds to the clean chunk)")
    if m.vision_norm not in ("layer", "batch"):
        raise ConfigError(f"model.vision_norm must be 'layer' or 'batch', got {m.vision_norm!r}")
    if m.vision not in ("cnn", "mae"):
        raise ConfigError(f"model.vision must be 'cnn' or 'mae', got {m.vision!r}")
    if m.text not in ("small", "clip"):
        raise ConfigError(f"model.text must be 'small' or 'clip', got {m.text!r}")
    if o.geo_target not in ("canonical", "scene", "crop"):
        raise ConfigError(f"objective.geo_target must be canonical, scene or crop, got {o.geo_target!r}")
    if o.use_tri and not m.object_queries:
        raise ConfigError("objective.use_tri needs model.object_queries=true (L_tri is read from the object queries)")
    for name in ("history", "chunk", "n_action_queries", "image_size", "n_resampler_latents"):
        if getattr(m, name) < 1:
            raise ConfigError(f"model.{name} must be >= 1")
    if m.image_size % m.dream_patch:
        raise ConfigError(f"model.image_size ({m.image_size}) must be a multiple of model.dream_patch "
                          f"({m.dream_patch})")
    if m.dit_width % m.dit_heads:
        raise ConfigError(f"model.dit_width ({m.dit_width}) must be divisible by model.dit_heads ({m.dit_heads})")
    if len(m.latent_shape) != 4:
        raise ConfigError("model.latent_shape must be [views, C, h, w]")
    t = cfg.train
    if t.steps < 1 or t.batch_size < 1:
        raise ConfigError("train.steps and train.batch_size must be >= 1")
    if t.action_norm not in ("global", "instruction"):
        raise ConfigError(f"train.action_norm must be 'global' or 'instruction', got {t.action_norm!r}")
    if not 0.0 <= m.cond_dropout < 1.0:
        raise ConfigError("model.cond_dropout must lie in [0, 1)")
