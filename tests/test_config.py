"""Config presets, variants, --set overrides, JSON round trip, diff and validation."""

import json

import pytest

from mindvla import config as C


def test_presets_share_structure():
    tiny, paper = C.make_config("tiny"), C.make_config("paper")
    assert tiny.model.n_layer == 12 and set(tiny.model.align_layers) == {3, 6, 9, 11}
    assert paper.model.n_layer == 24 and paper.model.n_embd == 1024 and paper.model.n_head == 16
    assert paper.model.history == 7 and paper.model.chunk == 3 and paper.model.n_object_queries == 9
    assert paper.objective.lambda_tri == 0.01 and paper.objective.lambda_geo == 0.1
    assert tiny.model.image_size < paper.model.image_size


def test_overrides_are_typed():
    cfg = C.make_config("tiny", overrides=["train.steps=7", "train.lr=1e-3", "model.object_queries=false",
                                           "objective.use_tri=0", "model.align_layers=1,2,3,4",
                                           "model.latent_shape=[3,4,2,2]", "model.gpt2_path=none"])
    assert cfg.train.steps == 7 and isinstance(cfg.train.steps, int)
    assert cfg.train.lr == 1e-3 and cfg.model.object_queries is False and cfg.objective.use_tri is False
    assert cfg.model.align_layers == (1, 2, 3, 4) and cfg.model.latent_shape == (3, 4, 2, 2)
    assert cfg.model.gpt2_path is None


@pytest.mark.parametrize("item, words", [
    ("model.nope=1", "unknown config key 'model.nope'"),
    ("nope.x=1", "unknown config key 'nope.x'"),
    ("train.steps=1.5", "needs int"),
    ("train.augment=maybe", "needs bool"),
    ("train.steps", "not key=value"),
    ("model=3", "is a section"),
])
def test_bad_overrides(item, words):
    with pytest.raises(C.ConfigError, match=words.replace("(", r"\(")) as e:
        C.make_config("tiny", overrides=[item])
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("item, words", [
    ("model.n_head=5", "divisible"),
    ("model.align_layers=3,6,9,12", "align_layers"),
    ("model.teacher_layers=4,11", "same length"),
    ("objective.geo_target=world", "geo_target"),
    ("model.history=0", "history"),
    ("model.cond_dropout=1.0", "cond_dropout"),
])
def test_validation(item, words):
    with pytest.raises(C.ConfigError, match=words):
        C.make_config("tiny", overrides=[item])


def test_unknown_preset_and_variant():
    with pytest.raises(C.ConfigError, match="unknown preset"):
        C.make_config("huge")
    with pytest.raises(C.ConfigError, match="unknown variant"):
        C.make_config("tiny", "A9")


def test_variants_apply_and_differ_only_in_model_objective():
    base = C.make_config("tiny", "A6")
    a0 = C.make_config("tiny", "A0")
    assert a0.variant == "A0" and not a0.objective.use_tri and not a0.objective.use_geo
    assert C.make_config("tiny", "A5").objective.temporal_assignment is False
    assert C.make_config("tiny", "A2").objective.geo_target == "scene"
    assert C.make_config("tiny", "TC").objective.geo_target == "crop"
    for name in C.VARIANTS:
        d = C.diff(base, C.make_config("tiny", name))
        assert all(k == "variant" or k.startswith(("objective.", "model.object_queries")) for k in d), d


def test_json_round_trip_and_diff(tmp_path):
    cfg = C.make_config("paper", "A3", ["train.steps=11"])
    C.save_config(cfg, tmp_path / "c.json")
    back = C.load_config(tmp_path / "c.json")
    assert C.diff(cfg, back) == {} and back.model.align_layers == cfg.model.align_layers
    other = C.make_config("paper", "A3", ["train.steps=12", "model.chunk=4"])
    assert set(C.diff(cfg, other)) == {"train.steps", "model.chunk"}
    assert not list(tmp_path.glob(".*tmp"))


def test_bad_config_files(tmp_path):
    with pytest.raises(C.ConfigError, match="no such config file"):
        C.load_config(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{nope")
    with pytest.raises(C.ConfigError, match="not valid JSON"):
        C.load_config(tmp_path / "bad.json")
    (tmp_path / "key.json").write_text(json.dumps({"model": {"n_layers": 3}}))
    with pytest.raises(C.ConfigError, match=r"key.json: unknown config key 'model.n_layers'"):
        C.load_config(tmp_path / "key.json")


def test_missing_keys_take_the_files_preset(tmp_path):
    data = C.to_dict(C.make_config("paper"))
    del data["model"]["n_embd"], data["train"]["lr"]
    (tmp_path / "c.json").write_text(json.dumps(data))
    back = C.load_config(tmp_path / "c.json")
    assert back.model.n_embd == 1024 and back.train.lr == C.make_config("paper").train.lr


def test_norm_options_are_validated():
    from mindvla.config import ConfigError, make_config

    cfg = make_config("tiny", overrides=["model.vision_norm=batch", "model.dit_cond_norm=batch"])
    assert (cfg.model.vision_norm, cfg.model.dit_cond_norm) == ("batch", "batch")
    for bad in ("model.vision_norm=group", "model.dit_cond_norm=layer"):
        with pytest.raises(ConfigError, match=bad.split("=")[0]):
            make_config("tiny", overrides=[bad])


def test_choice_fields_name_their_values_and_are_checked_when_set_directly():
    with pytest.raises(C.ConfigError, match=r"'model.vision_readout' must be one of mean, keypoints, got 'max'"):
        C.make_config("tiny", overrides=["model.vision_readout=max"])
    cfg = C.make_config("tiny")
    cfg.train.action_norm = "task"  # type: ignore[assignment]
    with pytest.raises(C.ConfigError, match="train.action_norm must be one of global, instruction"):
        C.validate(cfg)


def test_every_preset_is_one_form_and_quick_holds_the_quick_scale_settings():
    assert set(C.PRESETS) == {"paper", "tiny", "quick", "test"}
    for name in C.PRESETS:
        cfg = C.make_config(name, "A6")
        assert cfg.preset == name and C.from_dict(C.to_dict(cfg)) == cfg
    quick, tiny = C.make_config("quick"), C.make_config("tiny")
    assert quick.model.n_layer == 4 and quick.model.align_layers == (0, 1, 2, 3)
    assert (quick.infer.ddim_steps, quick.infer.cfg_scale) == (5, 1.0) and tiny.infer.ddim_steps == 10
    assert quick.train.ema_decay == 0.999 and quick.train.action_norm == "instruction"


def test_old_config_json_reads_with_inference_keys_moved_and_removed_flags_at_their_value(tmp_path):
    data = C.to_dict(C.make_config("tiny"))
    del data["infer"]
    data["model"].update(diffusion_infer_steps=5, cfg_scale=1.0, temporal_ensemble=False, use_state=True)
    data["train"]["balance_tasks"] = False
    (tmp_path / "old.json").write_text(json.dumps(data))
    cfg = C.load_config(tmp_path / "old.json")
    assert (cfg.infer.ddim_steps, cfg.infer.cfg_scale) == (5, 1.0)
    data["model"]["use_state"] = False  # a setting that no longer exists cannot be honoured
    (tmp_path / "gone.json").write_text(json.dumps(data))
    with pytest.raises(C.ConfigError, match="model.use_state' was removed"):
        C.load_config(tmp_path / "gone.json")
    with pytest.raises(C.ConfigError, match="is now 'infer.cfg_scale'"):
        C.make_config("tiny", overrides=["model.cfg_scale=2"])
