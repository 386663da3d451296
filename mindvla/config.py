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
from typing import Any, Literal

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
    vision: Literal["cnn", "mae"] = "cnn"  # small trainable conv encoder | frozen ViTMAEModel from vision_path
    vision_path: str | None = None  # local dir with a transformers ViTMAEModel (paper preset)
    vision_width: int = 64  # channels of the small conv encoder (vision="cnn")
    # CLS of the conv encoder: "mean" of its cells | "keypoints" (spatial softmax)
    vision_readout: Literal["mean", "keypoints"] = "mean"
    # encoder features -> tokens: "layer" (per token) | "batch" (BatchNorm, see vision.py)
    vision_norm: Literal["layer", "batch"] = "layer"
    n_resampler_latents: int = 4  # perceiver-resampler tokens per camera (paper: 16)
    resampler_depth: int = 1  # perceiver-resampler layers (paper: 3)
    # "small": trainable text encoder over a vocabulary built from the data; "clip"
    text: Literal["small", "clip"] = "small"
    text_path: str | None = None  # local dir with a transformers CLIPTextModel (text="clip")
    max_text_tokens: int = 24  # instruction length after tokenisation
    history: int = 2  # observation steps in the window (paper: 7 LIBERO, 10 CALVIN)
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
    # what the DiT predicts: "epsilon" (DreamVLA) or "sample" (the clean chunk)
    diffusion_prediction: Literal["epsilon", "sample"] = "epsilon"
    diffusion_t_bias: float = 1.0  # training timesteps t/T ~ Beta(a, 1): 1 = uniform (DDPM); > 1 favours noisy ones
    # "batch": BatchNorm the action-query outputs before the DiT reads them (dit.py)
    dit_cond_norm: Literal["none", "batch"] = "none"
    dit_cond_skip: bool = False  # "sample" prediction: add a linear map of the condition to the clean chunk (dit.py)
    cond_dropout: float = 0.1  # classifier-free guidance: condition dropout while training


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
    # "canonical" target views | "scene" frame | "crop" of the target
    geo_target: Literal["canonical", "scene", "crop"] = "canonical"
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
    # action min/max over all demos, or per "instruction" (data/normalize.py)
    action_norm: Literal["global", "instruction"] = "global"
    bf16: bool = True  # bf16 autocast on GPU (ignored on CPU)
    threads: int = 0  # torch CPU threads (0 = torch default)


@dataclass
class InferConfig:
    """How a trained model is sampled; not part of what was trained (resume ignores it, eval may change it)."""

    ddim_steps: int = 10  # DDIM steps per action chunk
    cfg_scale: float = 1.5  # classifier-free guidance scale (1.0: no guidance, one forward pass per step)
    temporal_ensemble: bool = False  # average overlapping chunks (predicts every step instead of every chunk)


@dataclass
class Config:
    preset: str = "tiny"  # the preset this config started from
    variant: str = "A6"  # ablation variant name (A0..A6, TC)
    model: ModelConfig = field(default_factory=ModelConfig)
    objective: ObjectiveConfig = field(default_factory=ObjectiveConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    infer: InferConfig = field(default_factory=InferConfig)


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


def _quick() -> Config:
    """The quick scale's model (``mindvla bench --scale quick``): tiny narrowed to train two variants side by
    side in ~15 min on two cores. Each setting was chosen from the measurement beside it (results/NOTES.md),
    made before evaluation was held out (on the demos' own init states); none was tuned on the held-out plan."""
    return Config(
        preset="quick",
        model=ModelConfig(
            # a narrow 4-layer backbone whose four layers are the aligned ones, one observation step (~0.16 s
            # per training step instead of 1.6 s)
            n_layer=4, n_embd=64, dit_width=64, align_layers=(0, 1, 2, 3), image_size=64, history=1,
            # x0 prediction: the epsilon head, all else equal, fit the demos less after 1800 steps than this
            # one after 600
            diffusion_prediction="sample",
            # spatial-softmax keypoints as each camera's summary token
            vision_readout="keypoints",
            # BatchNorm where per-token norms kept a 2-px goal a 0.2% ripple on every token (vision.py, dit.py):
            # in reach-v3 probes the action then read the goal; before, it ignored it
            vision_norm="batch", dit_cond_norm="batch",
            # DiT training timesteps t/T ~ Beta(3, 1): A0 on the five tasks, reach-v3 13/20 vs 6/20 with uniform
            # ones (Beta(1.5, 1): 6/20); pick-place 3/20 vs 2/20
            diffusion_t_bias=3.0,
            # clean chunk = DiT + a linear map of the condition: reach-v3 / pick-place-v3 16/20 and 7/20 at
            # guidance 1.0 (1.5: 16/20 and 3/20); without the skip, at 1.5, 13/20 and 3/20
            dit_cond_skip=True,
        ),
        train=TrainConfig(
            steps=6500, batch_size=16,
            # each instruction's actions span [-1, 1]: reach-v3 alone, 1500 steps, 13/20 (seed 1: 9/20) with its
            # own range, 6/20 (4/20) with the five tasks' range
            action_norm="instruction",
            # an EMA of the weights, 6500 steps: reach-v3 / pick-place-v3 17/20 and 13/20 for A0, 17/20 and
            # 14/20 for A6 (seed 1); the raw weights of A0 17/20 and 10/20
            ema_decay=0.999,
            # no shift augmentation: it moves a 2-4 px goal by as much as the goal itself moves; lr 3e-4 (1e-3
            # with a 300-step warm-up fit the demos a little better, 0.023 vs 0.026, and solved no more reach
            # episodes: 7/20 and 4/20 for A0 / A6 against 8/20 and 6/20)
            augment=False, lr=3e-4, warmup_steps=100, checkpoint_every=900, log_every=50,
        ),
        # 5 DDIM steps: on A6's 80 easy + reach episodes of the 2c709f6 run, the same successes as 10
        # (window-close one more) at ~2/3 of the cost per chunk; guidance 1.0, which the skip's chunk no longer needs
        infer=InferConfig(ddim_steps=5, cfg_scale=1.0),
    )


def _test() -> Config:
    """The unit tests' model: every part present, seconds per run on one CPU thread."""
    return Config(
        preset="test",
        model=ModelConfig(
            n_layer=4, n_head=2, n_embd=32, image_size=32, vision_width=16, n_resampler_latents=2,
            max_text_tokens=12, history=2, n_dream_queries=2, n_object_queries=3, align_layers=(1, 3),
            teacher_layers=(4, 11), teacher_dim=16, latent_shape=(3, 2, 4, 4), dit_layers=1, dit_width=32,
            dit_heads=2, dream_dec_width=32,
        ),
        train=TrainConfig(batch_size=8, warmup_steps=2, log_every=1, threads=1),
        infer=InferConfig(ddim_steps=3),
    )


# name -> the function that builds it; a config.json names its preset, and keys it leaves out take the preset's values
PRESETS = {"paper": _paper, "tiny": _tiny, "quick": _quick, "test": _test}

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
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"config key {key!r} must be one of {', '.join(map(str, args))}, got {value!r}")
        return value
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


# keys of older config.json files: renamed ones are read under their new name, removed ones at their only value
RENAMED = {"model.diffusion_infer_steps": "infer.ddim_steps", "model.cfg_scale": "infer.cfg_scale",
           "model.temporal_ensemble": "infer.temporal_ensemble"}
REMOVED = {"model.use_state": True, "train.balance_tasks": False}


def set_value(cfg: Config, key: str, value: Any) -> None:
    if key in RENAMED:
        raise ConfigError(f"config key {key!r} is now {RENAMED[key]!r} (inference settings are their own section)")
    if key in REMOVED:
        raise ConfigError(f"config key {key!r} was removed (it is always {REMOVED[key]!r})")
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
        if key in ("model", "objective", "train", "infer"):
            if not isinstance(value, dict):
                raise ConfigError(f"{source}: section {key!r} must be an object")
            for sub, v in value.items():
                name = RENAMED.get(f"{key}.{sub}", f"{key}.{sub}")
                if name in REMOVED and _coerce(v, type(REMOVED[name]), name) == REMOVED[name]:
                    continue
                try:
                    set_value(cfg, name, v)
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


def _check_choices(obj: Any, prefix: str) -> None:
    """Every ``Literal`` field holds one of its values (fields set directly, not through ``set_value``)."""
    hints = typing.get_type_hints(type(obj))
    for f in fields(obj):
        value, hint = getattr(obj, f.name), hints[f.name]
        if dataclasses.is_dataclass(value):
            _check_choices(value, f"{prefix}{f.name}.")
        elif typing.get_origin(hint) is Literal and value not in typing.get_args(hint):
            raise ConfigError(f"{prefix}{f.name} must be one of {', '.join(typing.get_args(hint))}, got {value!r}")


def validate(cfg: Config) -> None:
    m, o = cfg.model, cfg.objective
    _check_choices(cfg, "")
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
    if m.diffusion_t_bias < 1.0:
        raise ConfigError(f"model.diffusion_t_bias must be >= 1 (1 = uniform timesteps), got {m.diffusion_t_bias}")
    if m.dit_cond_skip and m.diffusion_prediction != "sample":
        raise ConfigError("model.dit_cond_skip needs model.diffusion_prediction=sample (it adds to the clean chunk)")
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
    if not 0.0 <= m.cond_dropout < 1.0:
        raise ConfigError("model.cond_dropout must lie in [0, 1)")
    if cfg.infer.ddim_steps < 1 or cfg.infer.cfg_scale < 0:
        raise ConfigError("infer.ddim_steps must be >= 1 and infer.cfg_scale >= 0")
