"""Objectives: each equation against hand-computed values, valid masking, and the weighted total."""

from __future__ import annotations

import math

import pytest
import torch

from mindvla.config import ObjectiveConfig
from mindvla.objectives import (
    ObjectiveError,
    action_loss,
    compute_losses,
    dynamic_loss,
    frame_difference_mask,
    geo_alignment_loss,
    masked_step_mean,
    prediction_loss,
    tri_view_loss,
)


def test_tri_view_loss_is_the_mean_per_step_mse_over_valid_steps():
    pred = torch.zeros(2, 2, 3, 1, 1, 2)  # [B, K, 3, C, h, w], 6 numbers per step
    target = torch.zeros_like(pred)
    target[0, 0] = 1.0  # step MSE 1
    target[0, 1] = 2.0  # step MSE 4
    target[1, 0].view(-1)[:3] = 3.0  # step MSE 9 * 3 / 6 = 4.5
    target[1, 1] = 100.0  # masked out below
    valid = torch.tensor([[True, True], [True, False]])
    assert tri_view_loss(pred, target, valid).item() == pytest.approx((1 + 4 + 4.5) / 3)
    assert tri_view_loss(pred, target).item() == pytest.approx((1 + 4 + 4.5 + 10000) / 4)


def test_geo_alignment_loss_is_one_minus_cosine_averaged_over_layers_and_valid_steps():
    p0 = torch.tensor([[[1.0, 0.0], [1.0, 0.0]]])  # [B=1, K=2, D=2]
    f0 = torch.tensor([[[1.0, 1.0], [-3.0, 0.0]]])  # cos = 1/sqrt2, -1
    p1 = torch.tensor([[[0.0, 2.0], [5.0, 5.0]]])
    f1 = torch.tensor([[[0.0, 7.0], [1.0, 1.0]]])  # cos = 1, 1
    both = geo_alignment_loss([p0, p1], [f0, f1])
    want = ((1 - 1 / math.sqrt(2)) + 2 + 0 + 0) / 4
    assert both.item() == pytest.approx(want, abs=1e-6)
    first = geo_alignment_loss([p0, p1], [f0, f1], torch.tensor([[True, False]]))
    assert first.item() == pytest.approx((1 - 1 / math.sqrt(2)) / 2, abs=1e-6)
    assert geo_alignment_loss([p0 * 10], [f0 * 0.1]).item() == pytest.approx(
        geo_alignment_loss([p0], [f0]).item(), abs=1e-6)  # scale invariant
    with pytest.raises(ObjectiveError):
        geo_alignment_loss([p0, p1], [f0])


def test_no_valid_step_gives_zero_that_still_backpropagates():
    pred = torch.ones(2, 3, 4, requires_grad=True)
    loss = tri_view_loss(pred, torch.zeros(2, 3, 4), torch.zeros(2, 3, dtype=torch.bool))
    assert loss.item() == 0.0
    loss.backward()
    assert pred.grad is not None and pred.grad.abs().sum() == 0
    assert masked_step_mean(torch.tensor([[2.0, 4.0]]), None).item() == 3.0


def test_action_loss_masks_chunk_entries_past_the_episode_end():
    pred = torch.zeros(1, 3, 2)
    target = torch.tensor([[[1.0, 1.0], [2.0, 0.0], [9.0, 9.0]]])
    mask = torch.tensor([[True, True, False]])
    assert action_loss(pred, target, mask).item() == pytest.approx((1.0 + 2.0) / 2)


def test_prediction_and_dynamic_losses():
    B, K, C, H = 1, 2, 2, 2
    pred = torch.zeros(B, K, C, 3, H, H)
    target = torch.zeros_like(pred)
    target[0, 0, 0, :, 0, 0] = 2.0  # one pixel of cam 0 at step 0, squared error 4 in 3 channels
    assert prediction_loss(pred, target).item() == pytest.approx((4 * 3 / (C * 3 * H * H) + 0) / 2)
    w = torch.zeros(B, K, 1, H, H)
    w[0, 0, 0, 0, :] = 1.0  # two dynamic pixels in each camera at step 0; none at step 1
    # step 0: sum(w * se) = 4 * 3 (one pixel, cam 0), sum(w) = 2 pixels * 2 cams * 3 channels = 12
    assert dynamic_loss(pred, target, w).item() == pytest.approx(12 / 12)
    w_per_cam = torch.zeros(B, K, C, H, H)
    w_per_cam[0, 0, 0, 0, 0] = 1.0
    assert dynamic_loss(pred, target, w_per_cam).item() == pytest.approx(4.0)
    assert dynamic_loss(pred, target, w, torch.tensor([[False, True]])).item() == 0.0


def test_frame_difference_mask():
    cur = torch.zeros(1, 1, 2, 3, 2, 2)
    fut = cur.clone()
    fut[0, 0, 1, 2, 1, 0] = 0.5  # one channel of one pixel of cam 1 changes
    m = frame_difference_mask(cur, fut, 0.05)
    assert m.shape == (1, 1, 2, 2, 2) and m.sum() == 1 and m[0, 0, 1, 1, 0] == 1


class Recorder(torch.nn.Module):
    """A stand-in model with known outputs, so compute_losses' weighting can be checked by hand."""

    def __init__(self, B: int, T: int):
        super().__init__()
        from types import SimpleNamespace

        from mindvla.model.dit import DiTActionHead

        self.action_head = DiTActionHead(2, 3, 8, 1, 16, 1, n_head=2)
        self.latent_head = torch.nn.Identity()
        self.w = torch.nn.Parameter(torch.ones(()))
        self.ns, self.B, self.T = SimpleNamespace, B, T

    def forward(self, batch, heads=True):
        B, T = self.B, self.T
        return self.ns(action_cond=torch.ones(B, T, 1, 8) * self.w, latent_pred=torch.zeros(B, T, 3, 1, 1, 1) * self.w,
                       geo_proj=[torch.ones(B, T, 2) * self.w], future_pred=torch.zeros(B, T, 1, 3, 2, 2) * self.w)


def _batch(B: int = 2, T: int = 2) -> dict:
    return dict(
        valid=torch.tensor([[False, True], [True, True]]), images=torch.zeros(B, T, 1, 3, 2, 2),
        actions=torch.zeros(B, T, 3, 2), action_mask=torch.ones(B, T, 3, dtype=torch.bool),
        future_images=torch.ones(B, T, 1, 3, 2, 2), dyn_mask=torch.ones(B, T, 1, 2, 2),
        tri_target=torch.full((B, T, 3, 1, 1, 1), 2.0), tri_valid=torch.ones(B, T, dtype=torch.bool),
        geo_target=torch.tensor([1.0, 0.0]).expand(B, T, 1, 2).clone(), geo_valid=torch.ones(B, T, dtype=torch.bool),
    )


def test_compute_losses_weights_and_reports_every_term():
    model, batch = Recorder(2, 2), _batch()
    obj = ObjectiveConfig(lambda_pred=0.5, lambda_dyn=0.25, lambda_tri=0.01, lambda_geo=0.1)
    torch.manual_seed(0)
    out = compute_losses(model, batch, obj)
    assert set(out) == {"loss", "loss_act", "loss_pred", "loss_dyn", "loss_tri", "loss_geo"}
    assert out["loss_pred"].item() == pytest.approx(1.0) and out["loss_dyn"].item() == pytest.approx(1.0)
    assert out["loss_tri"].item() == pytest.approx(4.0)
    assert out["loss_geo"].item() == pytest.approx(1 - 1 / math.sqrt(2), abs=1e-6)
    want = out["loss_act"] + 0.5 * 1.0 + 0.25 * 1.0 + 0.01 * 4.0 + 0.1 * (1 - 1 / math.sqrt(2))
    assert out["loss"].item() == pytest.approx(want.item(), rel=1e-5)
    assert out["loss"].requires_grad and not out["loss_act"].requires_grad
    out["loss"].backward()
    assert model.w.grad is not None


def test_terms_switch_off_and_missing_supervision_is_an_error():
    model, batch = Recorder(2, 2), _batch()
    obj = ObjectiveConfig(use_pred=False, use_dyn=False, use_tri=False, use_geo=False)
    out = compute_losses(model, batch, obj)
    assert set(out) == {"loss", "loss_act"} and out["loss"].item() == pytest.approx(out["loss_act"].item())
    del batch["tri_target"], batch["geo_target"]
    with pytest.raises(ObjectiveError, match="L_tri.*--supervision"):
        compute_losses(model, batch, ObjectiveConfig())
    with pytest.raises(ObjectiveError, match="L_geo"):
        compute_losses(model, batch, ObjectiveConfig(use_tri=False))
    with pytest.raises(ObjectiveError, match="switched off"):
        compute_losses(model, batch, ObjectiveConfig(use_act=False, use_pred=False, use_dyn=False, use_tri=False,
                                                     use_geo=False))


def test_padded_and_finished_steps_do_not_enter_the_action_loss():
    model, batch = Recorder(2, 2), _batch()
    batch["actions"][0, 0] = 1e6  # a padded step: must not be used
    batch["action_mask"][1, 0] = False  # a step whose whole chunk lies past the episode end
    batch["actions"][1, 0] = 1e6
    torch.manual_seed(0)
    out = compute_losses(model, batch, ObjectiveConfig(use_pred=False, use_dyn=False, use_tri=False, use_geo=False))
    assert out["loss_act"].item() < 100


def test_only_the_heads_of_the_terms_that_are_on_run():
    """The base model (no L_tri / L_geo) runs no L_geo projector; L_tri without the dream terms still gets
    the object queries' latent head."""
    from mindvla.config import make_config
    from mindvla.model.vla import MindVLA

    cfg = make_config("test", "A6")
    torch.manual_seed(0)
    model = MindVLA(cfg.model, action_dim=2, state_dim=3, vocab_size=16)
    called: list[str] = []
    for name in ("geo_heads", "latent_head", "dream_decoder"):
        getattr(model, name).register_forward_hook(lambda *a, n=name: called.append(n))
        if name == "geo_heads":
            for h in model.geo_heads:
                h.register_forward_hook(lambda *a: called.append("geo"))
    m, T, S = cfg.model, cfg.model.history, cfg.model.image_size
    B, C = 2, len(m.cameras)
    batch = dict(images=torch.rand(B, T, C, 3, S, S), future_images=torch.rand(B, T, C, 3, S, S),
                 state=torch.randn(B, T, 3), text=torch.randint(1, 16, (B, m.max_text_tokens)),
                 text_mask=torch.ones(B, m.max_text_tokens, dtype=torch.bool), valid=torch.ones(B, T, dtype=torch.bool),
                 actions=torch.zeros(B, T, m.chunk, 2), action_mask=torch.ones(B, T, m.chunk, dtype=torch.bool),
                 tri_target=torch.zeros(B, T, *m.latent_shape), tri_valid=torch.ones(B, T, dtype=torch.bool))
    compute_losses(model, batch, ObjectiveConfig(use_tri=False, use_geo=False))
    assert "geo" not in called and "latent_head" not in called and "dream_decoder" in called
    called.clear()
    out = compute_losses(model, batch, ObjectiveConfig(use_pred=False, use_dyn=False, use_geo=False))
    assert called == ["latent_head"] and "loss_tri" in out
