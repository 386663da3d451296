"""Embedded defaults, SD-VAE, CLIP, SAM 3, Qwen3-VL parser, LK tracking and the registry (tiny random models)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mindvla.errors import UserError
from mindvla.teachers.defaults import AreaPoolLatents, GeometryDescriptors
from mindvla.teachers.registry import load_teachers
from mindvla.teachers.tracking import sample_points_in_mask, track_points
from mindvla.teachers.vggt import TeacherLoadError

torch.set_num_threads(1)

WORDS = "a photo of the black bowl red mug plate put on in pick up and place it . object".split()


def tiny_tokenizer(path, first: str | None = None):
    """A word-level fast tokenizer with <s> ... </s> around each text, saved to ``path``."""
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    vocab = ([first] if first else []) + ["<pad>", "<unk>", "<s>", "</s>"] + WORDS
    ids = {w: i for i, w in enumerate(vocab)}
    tk = Tokenizer(models.WordLevel(ids, unk_token="<unk>"))
    tk.pre_tokenizer = pre_tokenizers.Whitespace()
    tk.post_processor = processors.TemplateProcessing(
        single="<s> $A </s>", special_tokens=[("<s>", ids["<s>"]), ("</s>", ids["</s>"])])
    fast = PreTrainedTokenizerFast(tokenizer_object=tk, pad_token="<pad>", unk_token="<unk>", bos_token="<s>",
                                   eos_token="</s>")
    fast.save_pretrained(str(path))
    return ids


# ----------------------------------------------------------------------------- embedded defaults


def ellipsoid_views(a: float, b: float, c: float, S: int = 64, scale: float = 1.0, offset: float = 5.0):
    """Orthographic depth + silhouette of an ellipsoid along its three axes (object scaled by ``scale``
    and pushed ``offset`` away: what canonical-view construction normalises)."""
    yy, xx = np.mgrid[-1:1:S * 1j, -1:1:S * 1j]
    depth, mask = [], []
    for p, q, r in [(a, b, c), (b, c, a), (a, c, b)]:
        inside = (xx / p) ** 2 + (yy / q) ** 2 < 1
        z = r * np.sqrt(np.clip(1 - (xx / p) ** 2 - (yy / q) ** 2, 0, None))
        depth.append(np.where(inside, offset + scale * (1 - z), 0.0))
        mask.append(inside)
    return np.zeros((3, S, S, 3), np.uint8), np.array(depth, np.float32), np.array(mask)


def cosine(x, y):
    return (x * y).sum(-1) / np.linalg.norm(x, axis=-1) / np.linalg.norm(y, axis=-1)


@pytest.fixture(scope="module")
def geo() -> GeometryDescriptors:
    return GeometryDescriptors(n_levels=4, dim=2048)


def test_geometry_default_is_deterministic_invariant_and_discriminative(geo):
    rgb, depth, mask = ellipsoid_views(0.9, 0.6, 0.4)
    g = geo.canonical(rgb, depth, mask)
    assert g.shape == (4, 2048) and g.dtype == np.float32
    np.testing.assert_array_equal(g, GeometryDescriptors(4, 2048).canonical(rgb, depth, mask))
    # scale / distance of the object in depth do not change the descriptor
    _, depth2, _ = ellipsoid_views(0.9, 0.6, 0.4, scale=3.0, offset=-2.0)
    np.testing.assert_allclose(geo.canonical(rgb, depth2, mask), g, atol=1e-5)
    # nor does the colour (geometry only)
    np.testing.assert_array_equal(geo.canonical(np.full_like(rgb, 200), depth, mask), g)
    # another shape -> another descriptor, at every level
    other = geo.canonical(*ellipsoid_views(0.9, 0.9, 0.9))
    assert np.all(cosine(g, other) < 0.9)
    flat = geo.canonical(*ellipsoid_views(0.9, 0.6, 0.05))  # same silhouettes in two views, flatter relief
    assert np.all(cosine(g, flat) < 0.99) and cosine(g, flat)[-1] < 0.9


def test_geometry_default_frame_mode(geo):
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (3, 40, 56, 3), dtype=np.uint8)
    f = geo.frames(frames)
    assert f.shape == (3, 4, 2048) and f.dtype == np.float32
    # a frame's descriptor does not depend on its batch (up to float rounding: BLAS may pick another
    # kernel for another batch size; a fresh-clone CI run saw 1.2e-7)
    np.testing.assert_allclose(f[1], geo.frames(frames[1:2])[0], rtol=0, atol=1e-6)
    depth = rng.random((3, 40, 56)).astype(np.float32)
    mask = np.zeros((3, 40, 56), bool)
    mask[:, 10:30, 10:40] = True
    fd = geo.frames(frames, depth=depth, mask=mask)
    assert fd.shape == (3, 4, 2048) and not np.allclose(fd, f)
    assert geo.frames(frames[:0]).shape == (0, 4, 2048)
    crops = geo.frames([frames[0, :20, :30], frames[2]])  # crops of different sizes
    assert crops.shape == (2, 4, 2048)
    np.testing.assert_allclose(crops[1], f[2], atol=1e-6)
    assert geo.frames([frames[0, :3, :5]]).shape == (1, 4, 2048)  # a crop smaller than the finest grid


def test_area_pool_latents():
    enc = AreaPoolLatents(latent_grid=8)
    rgb = np.zeros((3, 64, 64, 3), np.uint8)
    rgb[0, :32] = 255  # top half white in view 0
    mask = np.zeros((3, 64, 64), bool)
    mask[1] = True
    z = enc.encode_views(rgb, mask)
    np.testing.assert_array_equal(enc.encode_views(rgb, mask.astype(np.uint8) * 255), z)  # any truthy mask
    assert z.shape == (3, 4, 8, 8) and z.dtype == np.float32
    assert np.allclose(z[0, :3, :4], 1.0) and np.allclose(z[0, :3, 4:], -1.0)
    assert np.allclose(z[1, 3], 1.0) and np.allclose(z[0, 3], -1.0)
    assert np.allclose(enc.encode_views(rgb)[:, 3], 1.0)


# ----------------------------------------------------------------------------- registry


def test_registry_defaults_and_bad_paths(tmp_path):
    ts = load_teachers(teacher_layers=(3, 6, 9), latent_grid=8)
    assert ts.names == {"vggt": "default:geom-descriptors-v1", "vae": "default:area-pool-v1"}
    assert ts.clip is None and ts.sam3 is None and ts.parser is None
    rgb, depth, mask = ellipsoid_views(0.9, 0.6, 0.4)
    assert ts.vggt.canonical(rgb, depth, mask).shape == (3, 2048)
    assert ts.vae.encode_views(rgb, mask).shape == (3, 4, 8, 8)
    (tmp_path / "empty").mkdir()
    for kw, pattern in [({"vggt": str(tmp_path / "none.pt")}, "none.pt: VGGT checkpoint not found"),
                        ({"vae": str(tmp_path / "empty")}, "empty: not a diffusers AutoencoderKL directory"),
                        ({"clip": str(tmp_path / "empty")}, "empty: not a CLIPModel directory"),
                        ({"sam3": str(tmp_path / "nope")}, "nope: SAM 3 directory not found"),
                        ({"parser": f"qwen:{tmp_path / 'empty'}"}, "empty: not a Qwen3VLForConditionalGeneration"),
                        ({"parser": "llama:/x"}, "expected qwen:PATH")]:
        with pytest.raises(TeacherLoadError, match=pattern) as e:
            load_teachers(**kw)
        assert "\n" not in str(e.value)


# ----------------------------------------------------------------------------- SD-VAE


def test_sd_vae_encodes_each_view(tmp_path):
    from diffusers import AutoencoderKL

    torch.manual_seed(0)
    vae = AutoencoderKL(block_out_channels=(8, 16), down_block_types=("DownEncoderBlock2D",) * 2,
                        up_block_types=("UpDecoderBlock2D",) * 2, latent_channels=4, norm_num_groups=4,
                        layers_per_block=1, sample_size=16)
    vae.save_pretrained(str(tmp_path / "vae"))
    ts = load_teachers(vae=str(tmp_path / "vae"), latent_grid=8)
    assert ts.names["vae"] == f"sd-vae:{tmp_path / 'vae'}"
    rgb = np.random.default_rng(0).integers(0, 255, (3, 16, 16, 3), dtype=np.uint8)
    z = ts.vae.encode_views(rgb)
    assert z.shape == (3, 4, 8, 8) and z.dtype == np.float32
    np.testing.assert_array_equal(z, ts.vae.encode_views(rgb))
    with torch.no_grad():  # view 2 alone, by hand: posterior mean x scaling factor of the [-1, 1] image
        x = torch.from_numpy(rgb[2:3].astype(np.float32) / 127.5 - 1).permute(0, 3, 1, 2)
        ref = vae.encode(x).latent_dist.mean[0] * vae.config.scaling_factor
    np.testing.assert_allclose(z[2], ref.numpy(), atol=1e-5)
    assert ts.vae.encode_views(np.zeros((3, 40, 40, 3), np.uint8)).shape == (3, 4, 8, 8)  # resized first


# ----------------------------------------------------------------------------- CLIP


def test_clip_similarity(tmp_path):
    from transformers import CLIPConfig, CLIPModel

    ids = tiny_tokenizer(tmp_path)
    cfg = CLIPConfig(
        text_config=dict(vocab_size=len(ids), hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                         num_attention_heads=2, max_position_embeddings=16, bos_token_id=ids["<s>"],
                         eos_token_id=ids["</s>"], pad_token_id=ids["<pad>"]),
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                           image_size=32, patch_size=8),
        projection_dim=16)
    torch.manual_seed(0)
    CLIPModel(cfg).save_pretrained(str(tmp_path))
    clip = load_teachers(clip=str(tmp_path)).clip
    rng = np.random.default_rng(0)
    crops = [rng.integers(0, 255, (40, 60, 3), dtype=np.uint8), rng.integers(0, 255, (20, 20, 3), dtype=np.uint8)]
    s = clip.similarity(crops, ["black bowl", "red mug", "plate"])
    assert s.shape == (2, 3) and s.dtype == np.float32 and np.all(np.abs(s) <= 1 + 1e-6)
    assert np.ptp(s[0]) > 1e-4 and np.ptp(s[:, 0]) > 1e-4  # phrases and crops both matter
    np.testing.assert_array_equal(s, clip.similarity(crops, ["black bowl", "red mug", "plate"]))
    np.testing.assert_allclose(clip.similarity(crops[1:], ["plate"])[0, 0], s[1, 2], atol=1e-5)
    assert clip.similarity([], ["plate"]).shape == (0, 1)
    with_empty = clip.similarity([crops[0], crops[1][:0]], ["plate", "red mug"])
    assert np.all(with_empty[1] == -1) and np.allclose(with_empty[0], s[0, [2, 1]], atol=1e-5)


# ----------------------------------------------------------------------------- SAM 3


def tiny_sam3(path, ids) -> None:
    from transformers import Sam3Config, Sam3Model

    H = 32
    cfg = Sam3Config(
        vision_config=dict(
            backbone_config=dict(model_type="sam3_vit_model", hidden_size=H, intermediate_size=2 * H,
                                 num_hidden_layers=2, num_attention_heads=2, image_size=56, patch_size=14,
                                 window_size=2, global_attn_indexes=[1], pretrain_image_size=56),
            fpn_hidden_size=H, backbone_feature_sizes=[[16, 16], [8, 8], [4, 4]]),
        text_config=dict(model_type="clip_text_model", vocab_size=len(ids), hidden_size=H, intermediate_size=2 * H,
                         projection_dim=H, num_hidden_layers=1, num_attention_heads=2, max_position_embeddings=16,
                         bos_token_id=ids["<s>"], eos_token_id=ids["</s>"], pad_token_id=ids["<pad>"]),
        geometry_encoder_config=dict(hidden_size=H, num_layers=1, num_attention_heads=2, intermediate_size=2 * H),
        detr_encoder_config=dict(hidden_size=H, num_layers=1, num_attention_heads=2, intermediate_size=2 * H),
        detr_decoder_config=dict(hidden_size=H, num_layers=1, num_queries=8, num_attention_heads=2,
                                 intermediate_size=2 * H),
        mask_decoder_config=dict(hidden_size=H, num_attention_heads=2),
    )
    torch.manual_seed(0)
    Sam3Model(cfg).save_pretrained(str(path))


def test_sam3_segment(tmp_path):
    from mindvla.teachers.sam3 import category_prompt

    tiny_sam3(tmp_path, tiny_tokenizer(tmp_path))
    sam = load_teachers(sam3=str(tmp_path)).sam3
    assert sam.image_size == 56
    frame = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    found = sam.segment(frame, ["the black bowl"], threshold=0.0)
    assert {p for _, _, p in found} == {"the black bowl", "bowl"}  # phrase + its generic category
    assert len(found) == 2 * 8  # threshold 0 keeps every query of every prompt
    scores = [s for _, s, _ in found]
    assert scores == sorted(scores, reverse=True) and all(0 <= s <= 1 for s in scores)
    assert all(m.shape == (48, 64) and m.dtype == bool for m, _, _ in found)
    again = sam.segment(frame, ["the black bowl"], threshold=0.0)
    assert [s for _, s, _ in again] == scores
    high = sam.segment(frame, ["the black bowl"], threshold=float(np.median(scores)))
    assert 0 < len(high) < len(found) and all(s > np.median(scores) for _, s, _ in high)
    assert len(sam.segment(frame, ["plate"], threshold=0.0, generic=False)) == 8
    assert category_prompt("the red mug") == "mug" and category_prompt("plate") == "plate"


# ----------------------------------------------------------------------------- Qwen3-VL parser


def tiny_qwen(path, ids, silent: bool = False) -> None:
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

    n = len(ids)
    cfg = Qwen3VLConfig(
        text_config=dict(vocab_size=n + 4, hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                         num_attention_heads=2, num_key_value_heads=1, head_dim=16, max_position_embeddings=512,
                         pad_token_id=ids["<pad>"], bos_token_id=ids["<s>"], eos_token_id=ids["</s>"],
                         rope_parameters=dict(rope_type="default", rope_theta=10000.0, mrope_section=[2, 3, 3])),
        vision_config=dict(depth=1, hidden_size=32, intermediate_size=64, num_heads=2, out_hidden_size=32,
                           num_position_embeddings=16, deepstack_visual_indexes=[0], patch_size=8),
        image_token_id=n, video_token_id=n + 1, vision_start_token_id=n + 2, vision_end_token_id=n + 3)
    torch.manual_seed(0)
    model = Qwen3VLForConditionalGeneration(cfg)
    if silent:  # zero final norm -> all logits 0 -> greedy decoding repeats token 0
        with torch.no_grad():
            model.model.language_model.norm.weight.zero_()
    model.save_pretrained(str(path))


def test_qwen_parser_answers_and_errors(tmp_path):
    from mindvla.teachers.qwen import ParserAnswerError

    ids = tiny_tokenizer(tmp_path / "ok", first='["black bowl",')  # token 0 decodes to a JSON fragment
    tiny_qwen(tmp_path / "ok", ids, silent=True)
    parser = load_teachers(parser=f"qwen:{tmp_path / 'ok'}").parser
    parser.max_new_tokens = 4
    text = parser.answer("put the black bowl on the plate")
    assert text.startswith('["black bowl",')
    with pytest.raises(ParserAnswerError, match="unparsable answer for 'put the black bowl on the plate'"):
        parser.parse("put the black bowl on the plate")  # '["black bowl", ["black bowl", ...' is no list
    ids = tiny_tokenizer(tmp_path / "good", first='["black bowl", "plate"]')
    tiny_qwen(tmp_path / "good", ids, silent=True)
    good = load_teachers(parser=str(tmp_path / "good")).parser  # a bare path is a Qwen3-VL directory
    good.max_new_tokens = 3
    assert good.parse("put the black bowl on the plate") == ["black bowl", "plate"]
    assert "put the black bowl on the plate" in good.prompt("put the black bowl on the plate")
    answer = '{"targets": ["potato", "banana"], "destinations": ["basket"]}'
    ids = tiny_tokenizer(tmp_path / "roles", first=answer)
    tiny_qwen(tmp_path / "roles", ids, silent=True)
    roles = load_teachers(parser=str(tmp_path / "roles")).parser
    roles.max_new_tokens = 1
    instruction = "put the potato and then the banana into the basket"
    assert (roles.roles(instruction).targets, roles.roles(instruction).destinations) == (["potato", "banana"],
                                                                                          ["basket"])
    assert roles.parse(instruction) == ["potato", "banana"]
    assert '"destinations"' in roles.prompt(instruction)


def test_parse_answer():
    from mindvla.teachers.qwen import ParserAnswerError, parse_answer

    assert parse_answer('Sure: ["Black  Bowl", "plate"]') == ["black bowl", "plate"]
    assert parse_answer('<think>[1]</think>\n["mug"] done') == ["mug"]
    assert parse_answer('[1, 2] then ["mug"]') == ["mug"]
    for bad in ["no list here", "[]", '["", "x"]', "[1, 2]", '["a", "b", "c", "d", "e", "f", "g", "h", "i"]']:
        with pytest.raises(ParserAnswerError, match="unparsable answer"):
            parse_answer(bad, "pick up the mug")
    assert issubclass(ParserAnswerError, UserError)


def test_parse_roles_answer_reads_targets_and_destinations():
    from mindvla.teachers.qwen import ParserAnswerError, parse_roles_answer

    r = parse_roles_answer('ok {"targets": ["Potato", "banana"], "destinations": ["basket"]}')
    assert (r.targets, r.destinations) == (["potato", "banana"], ["basket"])
    assert parse_roles_answer('{"targets": ["mug"]}').destinations == []
    assert parse_roles_answer('["mug", "plate"]').targets == ["mug", "plate"]  # a bare list: the targets
    for bad in ['{"targets": [], "destinations": ["basket"]}', '{"destinations": ["basket"]}', "none"]:
        with pytest.raises(ParserAnswerError, match="want a JSON object of targets and destinations"):
            parse_roles_answer(bad, "put the mug on the plate")


# ----------------------------------------------------------------------------- tracking


def shifted_texture(T: int, dx: float, dy: float, size: int = 96):
    import cv2

    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.integers(0, 255, (size + 64, size + 64, 3)).astype(np.uint8), (5, 5), 1.5)
    frames = [cv2.warpAffine(tex, np.float32([[1, 0, dx * t], [0, 1, dy * t]]), (size, size),
                             flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT) for t in range(T)]
    return np.array(frames)


def test_track_points_recovers_known_translation():
    T, dx, dy = 8, 1.5, -0.75
    frames = shifted_texture(T, dx, dy)
    mask = np.zeros((96, 96), bool)
    mask[30:60, 30:60] = True
    pts = sample_points_in_mask(mask, 40, seed=0)
    tracks, visible = track_points(frames, pts)
    assert tracks.shape == (T, 40, 2) and tracks.dtype == np.float32 and visible.shape == (T, 40)
    expected = pts[None] + np.arange(T)[:, None, None] * np.float32([dx, dy])
    assert visible.all()
    assert np.abs(tracks - expected).max() < 0.2


def test_track_points_loses_points_that_leave_or_break():
    frames = shifted_texture(6, 4.0, 0.0)
    pts = np.float32([[90.0, 40.0], [40.0, 40.0]])  # the first leaves the image on the right
    _, visible = track_points(frames, pts)
    assert visible[:, 1].all() and not visible[-1, 0]
    assert np.all(np.diff(visible[:, 0].astype(int)) <= 0)  # once lost, stays lost
    noise = np.random.default_rng(1).integers(0, 255, (2, 96, 96, 3), dtype=np.uint8)  # no coherent motion
    _, vis = track_points(noise, np.float32([[48, 48], [20, 70], [70, 20]]))
    assert vis[0].all() and not vis[1].all()
    with pytest.raises(UserError, match="uint8"):
        track_points(frames.astype(np.float32), pts)


def test_sample_points_in_mask():
    mask = np.zeros((20, 30), bool)
    mask[5:8, 10:12] = True
    p = sample_points_in_mask(mask, 4, seed=3)
    assert p.shape == (4, 2) and p.dtype == np.float32
    assert mask[p[:, 1].astype(int), p[:, 0].astype(int)].all()
    np.testing.assert_array_equal(p, sample_points_in_mask(mask, 4, seed=3))
    assert len(np.unique(p, axis=0)) == 4  # without replacement while the mask is big enough
    assert sample_points_in_mask(mask, 10, seed=0).shape == (10, 2)
    assert sample_points_in_mask(np.zeros((4, 4), bool), 5).shape == (0, 2)


def test_embedded_teachers_do_not_depend_on_torch_threads(geo):
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (6, 32, 32, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 1.5, (6, 32, 32)).astype(np.float32)
    mask = rng.random((6, 32, 32)) < 0.5
    before = torch.get_num_threads()
    outs = []
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            outs.append((geo.frames(frames, depth, mask), geo.canonical(None, depth[:3], mask[:3]),
                         AreaPoolLatents(latent_grid=8).encode_views(frames[:3], mask[:3])))
            assert torch.get_num_threads() == n  # restored
    finally:
        torch.set_num_threads(before)
    for a, b in zip(*outs):
        np.testing.assert_array_equal(a, b)
