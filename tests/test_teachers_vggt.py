"""VGGT aggregator: tiny-config forward, layer selection, pooling order, strict checkpoint loading, official keys."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mindvla.errors import UserError
from mindvla.teachers.vggt import (
    Aggregator,
    TeacherLoadError,
    VGGTConfig,
    VGGTTeacher,
    load_aggregator,
    load_vggt,
    preprocess,
)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny() -> Aggregator:
    torch.manual_seed(0)
    return Aggregator(VGGTConfig.tiny()).eval()


def test_forward_shapes_and_layer_selection(tiny):
    cfg = tiny.cfg
    x = torch.rand(2, 3, 3, cfg.img_size, cfg.img_size, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        every = tiny(x)
        some = tiny(x, [3, 1])
    P = cfg.patch_start_idx + (cfg.img_size // cfg.patch_size) ** 2
    assert len(every) == cfg.depth
    assert all(o.shape == (2, 3, P, 2 * cfg.embed_dim) for o in every)
    assert torch.equal(some[0], every[3]) and torch.equal(some[1], every[1])
    assert not torch.allclose(every[1], every[3])
    # frame half of layer i feeds global half of layer i: the two halves differ
    assert not torch.allclose(every[0][..., : cfg.embed_dim], every[0][..., cfg.embed_dim:])


def test_sequences_are_independent_and_first_frame_is_special():
    torch.manual_seed(1)
    model = Aggregator(VGGTConfig.tiny()).eval()
    with torch.no_grad():  # trained tokens are far from their 1e-6 init
        model.camera_token.normal_()
        model.register_token.normal_()
    x = torch.rand(2, 3, 3, 56, 56, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        both = model(x, [3])[0]
        one = model(x[1:], [3])[0]
        rolled = model(x[:, [1, 0, 2]], [3])[0]
    assert torch.allclose(both[1], one[0], atol=1e-5)  # global attention stays within a sequence
    # the first frame gets its own camera/register tokens, so reordering views changes the features
    assert not torch.allclose(rolled[:, 0], both[:, 1], atol=1e-4)


class _FixedAggregator(Aggregator):
    """Returns a hand-made token tensor per layer (to test pooling)."""

    def __init__(self, tokens: list[torch.Tensor]):
        super().__init__(VGGTConfig.tiny())
        self._tokens = tokens

    def forward(self, images, layers=None):
        return [self._tokens[j] for j in layers]


def test_pooling_takes_patch_mean_per_view_then_view_mean():
    cfg = VGGTConfig.tiny()
    S, P, D = 3, cfg.patch_start_idx + 4, 2 * cfg.embed_dim
    layer0 = torch.zeros(1, S, P, D)
    layer0[:, :, : cfg.patch_start_idx] = 1000.0  # camera + register tokens must be ignored
    # view v's patches hold v+1, v+2, v+3, v+4 in channel 0 -> patch means 2.5, 3.5, 4.5 -> view mean 3.5
    for v in range(S):
        layer0[0, v, cfg.patch_start_idx:, 0] = torch.arange(1, 5) + v
    layer1 = torch.zeros(1, S, P, D)
    layer1[0, 2, cfg.patch_start_idx:, 1] = 6.0  # only the third view: mean over views = 2
    teacher = VGGTTeacher(_FixedAggregator([layer0, layer1]), layers=(1, 0))
    g = teacher.canonical(np.zeros((3, 56, 56, 3), np.uint8))
    assert g.shape == (2, D) and g.dtype == np.float32
    assert g[1, 0] == pytest.approx(3.5) and np.abs(g[1, 1:]).max() == 0
    assert g[0, 1] == pytest.approx(2.0) and g[0, 0] == 0


def test_teacher_canonical_and_frames(tiny):
    t = VGGTTeacher(tiny, layers=(1, 3))
    rng = np.random.default_rng(0)
    views = rng.integers(0, 255, (3, 64, 64, 3), dtype=np.uint8)
    mask = np.zeros((3, 64, 64), bool)
    mask[:, 16:48, 16:48] = True
    g = t.canonical(views, None, mask)
    assert g.shape == (2, 128) and g.dtype == np.float32
    np.testing.assert_array_equal(g, t.canonical(views, None, mask))
    assert not np.allclose(g, t.canonical(views))  # the mask whitens the background
    frames = rng.integers(0, 255, (5, 48, 80, 3), dtype=np.uint8)
    f = t.frames(frames)
    assert f.shape == (5, 2, 128) and f.dtype == np.float32
    # scene mode: each frame alone, so a frame's feature does not depend on its neighbours
    np.testing.assert_allclose(f[3], t.frames(frames[3:4])[0], atol=1e-5)
    crops = [frames[0, :20, :30], frames[1]]  # target-crop mode: crops of different sizes
    fc = t.frames(crops)
    assert fc.shape == (2, 2, 128)
    np.testing.assert_allclose(fc[1], f[1], atol=1e-5)
    with pytest.raises(UserError, match="layers"):
        VGGTTeacher(tiny, layers=(4,))


def test_preprocess_mirrors_vggt_loader():
    img = np.full((48, 80, 3), 128, np.uint8)
    x = preprocess(img[None], 518, 14)
    assert x.shape == (1, 3, 308, 518)  # width 518, height round(48 * 518 / 80 / 14) * 14
    assert torch.allclose(x, torch.full_like(x, 128 / 255), atol=1e-6)
    tall = preprocess(np.zeros((1, 100, 50, 3), np.uint8), 518, 14)
    assert tall.shape == (1, 3, 518, 518)  # centre-cropped height
    mask = np.zeros((1, 48, 80), bool)
    white = preprocess(np.zeros((1, 48, 80, 3), np.uint8), 56, 14, mask)
    assert torch.all(white == 1.0)


def test_strict_loading_roundtrip(tiny, tmp_path):
    from safetensors.torch import save_file

    sd = {k: v.contiguous() for k, v in tiny.state_dict().items()}
    save_file(sd, str(tmp_path / "agg.safetensors"))
    full = {f"aggregator.{k}": v for k, v in sd.items()}
    full["camera_head.trunk.0.weight"] = torch.zeros(3)  # other VGGT heads are ignored
    torch.save(full, tmp_path / "model.pt")
    save_file(full, str(tmp_path / "full.safetensors"))
    x = torch.rand(1, 3, 3, 56, 56, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        ref = tiny(x, [2])[0]
        for path in (tmp_path / "agg.safetensors", tmp_path / "full.safetensors", tmp_path / "model.pt", tmp_path):
            loaded = load_aggregator(path)
            assert loaded.cfg == tiny.cfg
            assert torch.equal(loaded(x, [2])[0], ref)
    assert load_vggt(tmp_path / "model.pt", layers=(0, 3)).layers == (0, 3)


def test_strict_loading_rejects_mismatches(tiny, tmp_path):
    from safetensors.torch import save_file

    sd = {k: v.contiguous() for k, v in tiny.state_dict().items()}
    missing = dict(sd)
    del missing["frame_blocks.1.attn.q_norm.weight"]
    save_file(missing, str(tmp_path / "missing.safetensors"))
    with pytest.raises(TeacherLoadError, match=r"missing.safetensors: VGGT keys do not match \(1 missing"):
        load_aggregator(tmp_path / "missing.safetensors")
    extra = dict(sd, **{"frame_blocks.0.attn.extra": torch.zeros(2)})
    save_file(extra, str(tmp_path / "extra.safetensors"))
    with pytest.raises(TeacherLoadError, match="1 unexpected"):
        load_aggregator(tmp_path / "extra.safetensors")
    bad = dict(sd, **{"global_blocks.0.mlp.fc2.bias": torch.zeros(5)})
    save_file(bad, str(tmp_path / "bad.safetensors"))
    with pytest.raises(TeacherLoadError, match="shape mismatch at global_blocks.0.mlp.fc2.bias"):
        load_aggregator(tmp_path / "bad.safetensors")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(TeacherLoadError, match="junk.pt: cannot read VGGT checkpoint"):
        load_aggregator(tmp_path / "junk.pt")
    with pytest.raises(TeacherLoadError, match="not found"):
        load_aggregator(tmp_path / "nope.safetensors")


def official_aggregator_keys() -> dict[str, tuple[int, ...]]:
    """The ``aggregator.*`` keys of facebook/VGGT-1B (prefix removed), derived from the official source:
    ``Aggregator.__init__`` (camera_token, register_token, frame_blocks, global_blocks, patch_embed =
    ``vit_large(img_size=518, patch_size=14, num_register_tokens=4, block_chunks=0, init_values=1.0)``),
    ``Block`` (norm1, attn, ls1, norm2, mlp, ls2), ``Attention`` (qkv, q_norm/k_norm when qk_norm, proj),
    ``DinoVisionTransformer`` (cls_token, pos_embed, register_tokens, mask_token, patch_embed.proj, blocks,
    norm; head = Identity) and ``Mlp`` (fc1, fc2)."""
    C, hid, hd = 1024, 4096, 64
    keys: dict[str, tuple[int, ...]] = {
        "camera_token": (1, 2, 1, C), "register_token": (1, 2, 4, C),
        "patch_embed.cls_token": (1, 1, C), "patch_embed.pos_embed": (1, 1 + 37 * 37, C),
        "patch_embed.register_tokens": (1, 4, C), "patch_embed.mask_token": (1, C),
        "patch_embed.patch_embed.proj.weight": (C, 3, 14, 14), "patch_embed.patch_embed.proj.bias": (C,),
        "patch_embed.norm.weight": (C,), "patch_embed.norm.bias": (C,),
    }

    def block(prefix: str, qk_norm: bool) -> None:
        for name, shape in [("norm1.weight", (C,)), ("norm1.bias", (C,)), ("attn.qkv.weight", (3 * C, C)),
                            ("attn.qkv.bias", (3 * C,)), ("attn.proj.weight", (C, C)), ("attn.proj.bias", (C,)),
                            ("ls1.gamma", (C,)), ("norm2.weight", (C,)), ("norm2.bias", (C,)),
                            ("mlp.fc1.weight", (hid, C)), ("mlp.fc1.bias", (hid,)), ("mlp.fc2.weight", (C, hid)),
                            ("mlp.fc2.bias", (C,)), ("ls2.gamma", (C,))]:
            keys[f"{prefix}.{name}"] = shape
        if qk_norm:
            for n in ("q_norm", "k_norm"):
                keys[f"{prefix}.attn.{n}.weight"] = keys[f"{prefix}.attn.{n}.bias"] = (hd,)

    for i in range(24):
        block(f"patch_embed.blocks.{i}", qk_norm=False)
        block(f"frame_blocks.{i}", qk_norm=True)
        block(f"global_blocks.{i}", qk_norm=True)
    return keys


def test_official_config_has_the_official_keys_and_shapes():
    with torch.device("meta"):
        model = Aggregator(VGGTConfig.official())
    ours = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    expected = official_aggregator_keys()
    assert sorted(set(expected) - set(ours)) == []
    assert sorted(set(ours) - set(expected)) == []
    assert {k: v for k, v in ours.items() if expected[k] != v} == {}
    assert len(ours) == 1210
    # and the shapes alone give back the official configuration
    from mindvla.teachers.vggt import config_from_state_dict

    meta_sd = {k: torch.empty(v, device="meta") for k, v in expected.items()}
    assert config_from_state_dict(meta_sd) == VGGTConfig.official()
