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
