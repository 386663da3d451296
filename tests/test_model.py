"""MindVLA: attention-mask semantics by perturbation, base model, sampling, weights, HF inits, overfitting."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from mindvla.config import InferConfig, ModelConfig, ObjectiveConfig, make_config
from mindvla.errors import UserError
from mindvla.model.gpt import GPT2LoadError
from mindvla.model.text import WordTokenizer
from mindvla.model.vla import ACTION, DREAM, OBJECT, OBS, MindVLA, attention_mask, step_layout
from mindvla.objectives import compute_losses

A, S_DIM, VOCAB = 4, 5, 20


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # the CI box is shared; more threads only oversubscribe it
    yield
    torch.set_num_threads(n)


def tiny_cfg(**kw) -> ModelConfig:
    base = dict(n_layer=4, n_head=2, n_embd=32, image_size=32, vision_width=16, n_resampler_latents=2,
                max_text_tokens=8, history=3, n_dream_queries=2, n_object_queries=3, align_layers=(1, 3),
                teacher_layers=(4, 11), teacher_dim=16, latent_shape=(3, 2, 4, 4), dit_layers=1, dit_width=32,
                dit_heads=2, dream_dec_width=32, resampler_depth=1)
    base.update(kw)
    return ModelConfig(**base)


def make_batch(cfg: ModelConfig, B: int = 2, seed: int = 0, targets: bool = True) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    T, C, H = cfg.history, len(cfg.cameras), cfg.image_size
    b = dict(images=torch.rand(B, T, C, 3, H, H, generator=g), state=torch.randn(B, T, S_DIM, generator=g),
             text=torch.randint(2, VOCAB, (B, cfg.max_text_tokens), generator=g),
             text_mask=torch.ones(B, cfg.max_text_tokens, dtype=torch.bool), valid=torch.ones(B, T, dtype=torch.bool))
    b["text_mask"][:, 5:] = False
    if targets:
        b.update(actions=torch.randn(B, T, cfg.chunk, A, generator=g).clamp(-1, 1),
                 action_mask=torch.ones(B, T, cfg.chunk, dtype=torch.bool),
                 future_images=torch.rand(B, T, C, 3, H, H, generator=g),
                 tri_target=torch.randn(B, T, *cfg.latent_shape, generator=g),
                 tri_valid=torch.ones(B, T, dtype=torch.bool),
                 geo_target=torch.randn(B, T, len(cfg.align_layers), cfg.teacher_dim, generator=g),
                 geo_valid=torch.ones(B, T, dtype=torch.bool))
    return b


def build(cfg: ModelConfig | None = None, seed: int = 0) -> MindVLA:
    torch.manual_seed(seed)
    return MindVLA(cfg or tiny_cfg(), A, S_DIM, VOCAB, infer=InferConfig(ddim_steps=3)).eval()


@pytest.fixture(scope="module")
def model() -> MindVLA:
    return build()


def run(model: MindVLA, batch: dict) -> torch.Tensor:
    with torch.no_grad():
        return model(batch).tokens  # [B, T, S, E]


def perturbed(model: MindVLA, name: str) -> MindVLA:
    clone = build()
    clone.load_state_dict(model.state_dict())
    getattr(clone, name).data += torch.randn_like(getattr(clone, name)) * 2.0
    return clone.eval()


def close(a: torch.Tensor, b: torch.Tensor) -> bool:
    return torch.allclose(a, b, atol=1e-5, rtol=1e-5)


def test_dream_queries_do_not_reach_object_or_observation_tokens(model):
    batch, sl = make_batch(model.cfg), model.slices
    ref, new = run(model, batch), run(perturbed(model, "dream_queries"), batch)
    assert close(ref[:, :, sl["object"]], new[:, :, sl["object"]])
    assert close(ref[:, :, sl["obs"]], new[:, :, sl["obs"]])
    assert not close(ref[:, :, sl["dream"]], new[:, :, sl["dream"]])
    assert not close(ref[:, :, sl["action"]], new[:, :, sl["action"]])  # action queries read dream queries


def test_object_queries_do_not_reach_dream_or_observation_tokens(model):
    batch, sl = make_batch(model.cfg), model.slices
    ref, new = run(model, batch), run(perturbed(model, "object_queries"), batch)
    assert close(ref[:, :, sl["dream"]], new[:, :, sl["dream"]])
    assert close(ref[:, :, sl["obs"]], new[:, :, sl["obs"]])
    assert not close(ref[:, :, sl["action"]], new[:, :, sl["action"]])  # ... and object queries


def test_action_queries_change_nothing_else_in_any_layer(model):
    batch, sl = make_batch(model.cfg), model.slices
    with torch.no_grad():
        ref = model(batch).hidden_states
        new = perturbed(model, "action_queries")(batch).hidden_states
    S = model.tokens_per_step
    for h0, h1 in zip(ref[1:], new[1:]):
        h0, h1 = h0.unflatten(1, (-1, S)), h1.unflatten(1, (-1, S))
        assert close(h0[:, :, : sl["action"].start], h1[:, :, : sl["action"].start])


def test_future_observation_does_not_change_the_past(model):
    batch = make_batch(model.cfg)
    later = {k: v.clone() for k, v in batch.items()}
    later["images"][:, -1] = torch.rand_like(later["images"][:, -1])
    later["state"][:, -1] += 1.0
    ref, new = run(model, batch), run(model, later)
    assert close(ref[:, :-1], new[:, :-1])
    assert not close(ref[:, -1], new[:, -1])


def test_padded_steps_do_not_change_valid_steps(model):
    batch = make_batch(model.cfg)
    batch["valid"][:, 0] = False  # the episode starts at step 1
    other = {k: v.clone() for k, v in batch.items()}
    other["images"][:, 0] = torch.rand_like(other["images"][:, 0])
    other["state"][:, 0] = 100.0
    ref, new = run(model, batch), run(model, other)
    assert close(ref[:, 1:], new[:, 1:])


def test_mask_matrix_queries_read_no_past_queries():
    cfg = tiny_cfg()
    groups, _ = step_layout(cfg)
    S, T = len(groups), 2
    m = attention_mask(cfg, T)[0, 0]
    g = torch.tensor(groups)
    query = g != OBS
    past_q, cur = m[S:, :S][:, query], m[S:, S:]  # step 1 reading step 0 queries; step 1 reading step 1
    assert not past_q.any()
    assert m[S:, :S][:, ~query].all()  # every token of step 1 reads step 0's observations
    assert not m[:S, S:].any()  # step 0 reads nothing of step 1
    act, dream, obj = g == ACTION, g == DREAM, g == OBJECT
    assert cur[act][:, dream | obj | act].all()
    assert not cur[dream][:, obj].any() and not cur[obj][:, dream].any()
    assert not cur[~query][:, query].any()


def test_output_shapes(model):
    cfg, batch = model.cfg, make_batch(model.cfg)
    with torch.no_grad():
        out = model(batch)
    B, T = 2, cfg.history
    assert out.action_cond.shape == (B, T, cfg.n_action_queries, cfg.n_embd)
    assert out.latent_pred.shape == (B, T, *cfg.latent_shape)
    assert [tuple(p.shape) for p in out.geo_proj] == [(B, T, cfg.teacher_dim)] * 2
    assert out.future_pred.shape == (B, T, 2, 3, cfg.image_size, cfg.image_size)
    assert len(out.hidden_states) == cfg.n_layer + 1
    with torch.no_grad():
        inf = model(batch, heads=False)  # inference: the training-only heads are not run, the tokens are the same
    assert inf.latent_pred is None and inf.geo_proj == [] and inf.future_pred is None
    assert torch.equal(inf.action_cond, out.action_cond)


def test_base_model_has_no_object_queries():
    base = build(tiny_cfg(object_queries=False))
    assert base.object_queries is None and base.latent_head is None
    assert not any("object" in k or "latent_head" in k for k in base.state_dict())
    with torch.no_grad():
        out = base(make_batch(base.cfg))
    assert out.latent_pred is None
    assert base.tokens_per_step == build().tokens_per_step - 3
    with pytest.raises(Exception, match="object_queries"):
        compute_losses(base, make_batch(base.cfg), ObjectiveConfig())


def test_sampling_is_deterministic_given_a_generator(model):
    batch = make_batch(model.cfg, targets=False)
    a = model.sample_actions(batch, generator=torch.Generator().manual_seed(3))
    b = model.sample_actions(batch, generator=torch.Generator().manual_seed(3))
    c = model.sample_actions(batch, generator=torch.Generator().manual_seed(4))
    assert a.shape == (2, model.cfg.chunk, A)
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert torch.isfinite(a).all()


def test_sampling_reads_the_last_valid_step(model):
    batch = make_batch(model.cfg, targets=False)
    with torch.no_grad():
        cond = model(batch, heads=False).action_cond[:, -1]
    want = model.action_head.sample(cond, generator=torch.Generator().manual_seed(0))
    got = model.sample_actions(batch, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(want, got, atol=1e-6)


def test_trainable_state_dict_round_trip(model):
    other = build(seed=1)
    batch = make_batch(model.cfg)
    assert not close(run(model, batch), run(other, batch))
    other.load_trainable_state_dict(model.trainable_state_dict())
    assert close(run(model, batch), run(other, batch))
    with pytest.raises(Exception, match="missing"):
        other.load_trainable_state_dict({k: v for k, v in model.trainable_state_dict().items() if "dit" not in k
                                         and "action_head" not in k})


def test_word_tokenizer_json_round_trip(tmp_path):
    tok = WordTokenizer.build(["Put the bowl on the plate", "open the drawer"])
    ids, mask = tok.encode(["put the cup on the plate"], 8)
    assert ids.shape == (1, 8) and mask.sum() == 6
    assert ids[0, 2] == WordTokenizer.UNK  # "cup" is unknown
    tok.save(tmp_path / "tok.json")
    again = WordTokenizer.load(tmp_path / "tok.json")
    assert again.words == tok.words and torch.equal(again.encode(["open the drawer"], 8)[0],
                                                     tok.encode(["open the drawer"], 8)[0])
    (tmp_path / "bad.json").write_text("[1, 2]")
    with pytest.raises(Exception, match="bad.json"):
        WordTokenizer.load(tmp_path / "bad.json")


def test_gpt2_local_weights_init(tmp_path):
    from transformers import GPT2Config, GPT2Model

    torch.manual_seed(0)
    hf = GPT2Model(GPT2Config(n_layer=4, n_embd=32, n_head=2, n_positions=64, vocab_size=11)).eval()
    hf.save_pretrained(tmp_path / "gpt2")
    model = build(tiny_cfg(gpt2_path=str(tmp_path / "gpt2")))
    x = torch.randn(2, 10, 32)
    pos = hf.wpe(torch.arange(10))
    causal = torch.tril(torch.ones(10, 10, dtype=torch.bool))[None, None]
    with torch.no_grad():
        want = hf(inputs_embeds=x).last_hidden_state
        got, _ = model.backbone(x + pos, causal)
    assert torch.allclose(want, got, atol=1e-5)
    with pytest.raises(GPT2LoadError, match="layers"):
        build(tiny_cfg(gpt2_path=str(tmp_path / "gpt2"), n_layer=5, align_layers=(1, 3)))
    with pytest.raises(GPT2LoadError, match="not a directory"):
        build(tiny_cfg(gpt2_path=str(tmp_path / "nowhere")))
    MindVLA(tiny_cfg(gpt2_path=str(tmp_path / "nowhere")), A, S_DIM, VOCAB, pretrained=False)  # from a checkpoint


def _tiny_clip_and_mae(root):
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer, ViTMAEConfig, ViTMAEModel

    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for ch in "abcdefghijklmnopqrstuvwxyz":
        vocab[ch] = len(vocab)
        vocab[ch + "</w>"] = len(vocab)
    CLIPTokenizer(vocab=vocab, merges=[]).save_pretrained(root / "clip")
    torch.manual_seed(0)
    CLIPTextModel(CLIPTextConfig(vocab_size=len(vocab), hidden_size=24, intermediate_size=48, num_hidden_layers=1,
                                 num_attention_heads=2, max_position_embeddings=16, bos_token_id=0,
                                 eos_token_id=1, pad_token_id=1)).save_pretrained(root / "clip")
    ViTMAEModel(ViTMAEConfig(hidden_size=24, num_hidden_layers=1, num_attention_heads=2, intermediate_size=48,
                             image_size=32, patch_size=8, mask_ratio=0.75)).save_pretrained(root / "mae")


def test_frozen_clip_text_and_mae_vision(tmp_path):
    from mindvla.config import Config
    from mindvla.data.dataset import make_tokenizer  # the data side's entry point into model/text.py

    _tiny_clip_and_mae(tmp_path)
    cfg = tiny_cfg(text="clip", text_path=str(tmp_path / "clip"), vision="mae", vision_path=str(tmp_path / "mae"),
                   max_text_tokens=16)
    tok = make_tokenizer(Config(model=cfg), ["pick up the cup"])
    torch.manual_seed(0)
    model = MindVLA(cfg, A, S_DIM, None)
    batch = make_batch(cfg)
    batch["text"], batch["text_mask"] = tok.encode(["pick up the cup", "open it"], cfg.max_text_tokens)
    frozen = [n for n, p in model.named_parameters() if not p.requires_grad]
    assert frozen and all(n.startswith(("text_encoder.clip.", "vision.encoder.mae.")) for n in frozen)
    assert not any(k.startswith(model.frozen_prefixes()) for k in model.trainable_state_dict())
    model.train()
    assert not model.text_encoder.clip.training and not model.vision.encoder.mae.training
    losses = compute_losses(model, batch, ObjectiveConfig())
    losses["loss"].backward()
    assert all(p.grad is None for p in model.parameters() if not p.requires_grad)
    assert model.vision.proj.weight.grad is not None and model.text_encoder.proj.weight.grad is not None
    model.eval()
    with torch.no_grad():  # MAE runs unmasked with a fixed patch order: repeatable
        assert torch.equal(model(batch).tokens, model(batch).tokens)
        patches, _ = model.vision.encoder(batch["images"][0, 0])
    assert patches.shape == (2, 16, 24)  # all (32/8)^2 patches kept


def test_tiny_model_overfits_a_small_batch():
    cfg = tiny_cfg(history=2, cond_dropout=0.0)
    model = build(cfg).train()
    batch = make_batch(cfg, B=4, seed=1)
    obj = ObjectiveConfig()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)

    def fixed_loss() -> dict:
        torch.manual_seed(123)  # same noise and timesteps each time
        return compute_losses(model, batch, obj)

    with torch.no_grad():
        start = fixed_loss()
    for step in range(80):
        torch.manual_seed(step)
        loss = compute_losses(model, batch, obj)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        end = fixed_loss()
    ratio = {k: float(end[k]) / float(start[k]) for k in start}
    assert ratio["loss"] < 0.6, ratio
    assert ratio["loss_act"] < 0.75 and ratio["loss_tri"] < 0.9, ratio
    assert ratio["loss_pred"] < 0.5 and ratio["loss_dyn"] < 0.5 and ratio["loss_geo"] < 0.5, ratio


def test_sample_prediction_targets_the_clean_chunk_and_samples_it_back():
    """``diffusion_prediction="sample"``: the DiT's training target is the chunk itself, and a head whose
    prediction is exactly that chunk samples it back through DDIM (guidance included)."""
    from mindvla.model.dit import DiTActionHead

    torch.manual_seed(0)
    head = DiTActionHead(A, 3, 16, 2, 32, 1, n_head=2, infer_steps=5, prediction="sample", cfg_scale=1.5)
    acts = torch.rand(4, 3, A) * 2 - 1
    _, target = head.noise_pred(acts, torch.randn(4, 2, 16))
    assert torch.equal(target, acts)
    fixed = torch.tensor([[0.5, -0.25, 0.0, 1.0]]).expand(3, A)
    head.forward = lambda x, t, c: fixed.expand(x.shape[0], 3, A)  # a perfect x0-predictor of one chunk
    out = head.sample(torch.randn(2, 2, 16), generator=torch.Generator().manual_seed(0))
    assert torch.allclose(out, fixed.expand(2, 3, A), atol=1e-5)
    eps_head = DiTActionHead(A, 3, 16, 2, 32, 1, n_head=2)
    _, eps = eps_head.noise_pred(acts, torch.randn(4, 2, 16))
    assert not torch.equal(eps, acts)
    with pytest.raises(ValueError, match="epsilon"):
        DiTActionHead(A, 3, 16, 2, 32, 1, prediction="v")


def test_t_bias_draws_noisier_training_timesteps():
    """``t_bias`` a: training timesteps t/T ~ Beta(a, 1) (mean a / (a + 1)); a = 1 is DDPM's uniform draw."""
    from mindvla.model.dit import DiTActionHead

    torch.manual_seed(0)
    means = {}
    for a in (1.0, 3.0):
        head = DiTActionHead(A, 3, 16, 2, 32, 1, n_head=2, t_bias=a)
        t = head.train_timesteps(20000, torch.device("cpu"))
        assert t.dtype == torch.long and t.min() >= 0 and t.max() <= 99
        means[a] = float((t.float() + 0.5).mean() / 100)
    assert abs(means[1.0] - 0.5) < 0.01 and abs(means[3.0] - 0.75) < 0.01, means
    with pytest.raises(ValueError, match="t_bias"):
        DiTActionHead(A, 3, 16, 2, 32, 1, t_bias=0.5)
    with pytest.raises(UserError, match="diffusion_t_bias"):
        make_config("tiny", "A0", ["model.diffusion_t_bias=0.5"])


def test_bad_batch_is_a_clear_error(model):
    batch = make_batch(model.cfg)
    batch["images"] = batch["images"][..., :16, :16]
    with pytest.raises(Exception, match="images have shape"):
        model(batch)


def test_config_presets_build_the_documented_layout():
    cfg = dataclasses.replace(ModelConfig())
    groups, sl = step_layout(cfg)
    assert len(groups) == 2 + 2 * (4 + 1) + 4 + 9 + 3
    assert sl["visual"] == slice(2, 12)


def test_spatial_softmax_finds_a_peak_and_keypoint_readout_follows_it():
    from mindvla.model.vision import spatial_softmax

    f = torch.zeros(1, 2, 8, 8)
    f[0, 0, 1, 6] = 50.0  # row 1, column 6
    f[0, 1, 7, 0] = 50.0  # row 7, column 0
    kp = spatial_softmax(f)[0]  # [x0, x1, y0, y1]
    grid = torch.linspace(-1, 1, 8)
    assert torch.allclose(kp, torch.stack([grid[6], grid[0], grid[1], grid[7]]), atol=1e-4)
    m = build(tiny_cfg(vision_readout="keypoints"))
    batch = make_batch(m.cfg)
    shifted = dict(batch, images=torch.roll(batch["images"], shifts=4, dims=-1))
    assert not close(run(m, batch), run(m, shifted))
    with pytest.raises(Exception, match="vision_readout"):
        build(tiny_cfg(vision_readout="max"))


def _shared_scene_batch(cfg: ModelConfig, n: int = 16) -> torch.Tensor:
    """n single-camera images of one static scene that differ only in a 2x2 dot's position."""
    g = torch.Generator().manual_seed(0)
    scene = torch.rand(3, cfg.image_size, cfg.image_size, generator=g)
    images = scene.expand(n, -1, -1, -1).clone()
    for i in range(n):
        r, c = 4 + (i % 4) * 6, 4 + (i // 4) * 6
        images[i, :, r:r + 2, c:c + 2] = torch.tensor([1.0, 0.0, 0.0])[:, None, None]
    return images


def _episode_share(x: torch.Tensor) -> float:
    """Across-sample variance of tokens [N, E] as a fraction of their second moment."""
    return float(x.var(0).sum() / (x ** 2).mean(0).sum())


def test_batch_vision_norm_makes_what_differs_between_images_the_token_not_a_ripple_on_it():
    cfg = tiny_cfg(vision_readout="keypoints")
    images = _shared_scene_batch(cfg)
    shares = {}
    for norm in ("layer", "batch"):
        torch.manual_seed(0)
        m = MindVLA(dataclasses.replace(cfg, vision_norm=norm), A, S_DIM, VOCAB).train()
        with torch.no_grad():
            lat, cls = m.vision(images)
        shares[norm] = (_episode_share(cls), _episode_share(lat.flatten(1)))
    assert shares["layer"][0] < 0.05 and shares["layer"][1] < 0.05  # the shared scene dominates each token
    assert shares["batch"][0] > 10 * shares["layer"][0] and shares["batch"][1] > 10 * shares["layer"][1]


def test_batch_vision_norm_uses_running_statistics_at_inference_and_saves_them():
    cfg = tiny_cfg(vision_norm="batch")
    m = build(cfg).train()
    for seed in range(3):  # a few training forwards move the running statistics
        with torch.no_grad():
            m(make_batch(cfg, B=4, seed=seed))
    m.eval()
    batch = make_batch(cfg, B=3, seed=9)
    one = {k: v[:1] for k, v in batch.items()}
    assert close(run(m, batch)[:1], run(m, one))  # a sample's output does not depend on its batch
    state = m.trainable_state_dict()
    assert "vision.cls_norm.running_mean" in state and float(state["vision.cls_norm.num_batches_tracked"]) == 3
    fresh = build(cfg, seed=1)
    fresh.load_trainable_state_dict(state)
    assert close(run(fresh, batch), run(m, batch))
    with pytest.raises(Exception, match="vision_norm"):
        build(tiny_cfg(vision_norm="group"))


def test_dit_cond_norm_hands_the_head_what_differs_between_conditions():
    """``cond_norm="batch"``: conditions that share a large constant and differ by a ripple reach the head's
    input projection as unit-variance differences (training), running statistics decide at inference."""
    from mindvla.model.dit import DiTActionHead

    g = torch.Generator().manual_seed(0)
    cond = 5.0 + 0.01 * torch.randn(32, 2, 16, generator=g)  # [N, Q, E]
    seen = {}
    for norm in ("none", "batch"):
        torch.manual_seed(0)
        head = DiTActionHead(A, 3, 16, 2, 32, 1, n_head=2, cond_norm=norm).train()
        head.c_in.register_forward_hook(lambda mod, inp, out, n=norm: seen.__setitem__(n, inp[0].detach()))
        head(torch.randn(32, 3, A, generator=g), torch.randint(0, 100, (32,), generator=g), cond)
    assert _episode_share(seen["none"].flatten(1)) < 1e-4
    assert _episode_share(seen["batch"].flatten(1)) > 0.99
    head.eval()  # the last one: "batch", its running statistics moved by one training forward
    x, t = torch.randn(3, 3, A, generator=g), torch.randint(0, 100, (3,), generator=g)
    assert torch.allclose(head(x, t, cond[:3])[:1], head(x[:1], t[:1], cond[:1]), atol=1e-6)
    assert "cond_norm.running_mean" in head.state_dict()
    with pytest.raises(ValueError, match="cond_norm"):
        DiTActionHead(A, 3, 16, 2, 32, 1, cond_norm="layer")
    with pytest.raises(Exception, match="cond_norm"):
        build(tiny_cfg(dit_cond_norm="layer"))


def test_dit_cond_skip_adds_a_linear_map_of_the_condition():
    """``cond_skip``: the clean chunk is the DiT's output plus a linear map of the condition, zero at init (the
    head starts as the one without it) and able to carry any linear function of the condition exactly."""
    from mindvla.model.dit import DiTActionHead

    g = torch.Generator().manual_seed(0)
    N, Q, E = 4, 2, 16
    heads = {}
    for skip in (False, True):
        torch.manual_seed(0)
        heads[skip] = DiTActionHead(A, 3, E, Q, 32, 1, n_head=2, prediction="sample", cond_skip=skip).eval()
        assert (heads[skip].skip is not None) == skip
    cond = torch.randn(N, Q, E, generator=g)
    x, t = torch.randn(N, 3, A, generator=g), torch.randint(0, 100, (N,), generator=g)
    assert torch.equal(heads[True](x, t, cond), heads[False](x, t, cond))  # zero at init
    # with the DiT's own output layer zeroed only the linear map remains, and it is the chunk exactly
    head = heads[True]
    torch.nn.init.zeros_(head.out.weight)
    torch.nn.init.zeros_(head.out.bias)
    Wmap = torch.randn(3 * A, Q * E, generator=g)
    with torch.no_grad():
        head.skip.weight.copy_(Wmap)
    truth = (cond.flatten(1) @ Wmap.T).view(N, 3, A)
    assert torch.allclose(head(x, t, cond), truth, atol=1e-5)
    with pytest.raises(ValueError, match="cond_skip"):
        DiTActionHead(A, 3, E, Q, 32, 1, cond_skip=True)  # epsilon prediction
    with pytest.raises(UserError, match="dit_cond_skip"):
        make_config("tiny", "A0", ["model.dit_cond_skip=true"])
    assert "action_head.skip.weight" in build(tiny_cfg(diffusion_prediction="sample", dit_cond_skip=True)).state_dict()


@pytest.mark.parametrize("object_queries", [True, False])
def test_inference_without_past_queries_gives_the_same_condition(object_queries):
    """At inference no query of a past step is computed; the last step's action condition is the same,
    also with a padded first step."""
    m = build(tiny_cfg(object_queries=object_queries)).eval()
    batch = make_batch(m.cfg, targets=False)
    batch["valid"][0, 0] = False  # window 0 starts after the episode start (front padding)
    with torch.no_grad():
        full = m(batch, heads=False).action_cond[:, -1]
        pruned = m.last_action_cond(batch)
    assert m.cfg.history > 1 and pruned.shape == full.shape
    assert torch.allclose(full, pruned, atol=1e-5)
