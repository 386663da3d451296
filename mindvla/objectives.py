"""Training objectives: L_act, L_pred, L_dyn (DreamVLA) and L_tri, L_geo (Mind-VLA).

    loss = L_act + lambda_pred L_pred + lambda_dyn L_dyn + lambda_tri L_tri + lambda_geo L_geo

Every term is applied to every valid step of the window (not only the last one): each step's
action-query output conditions the DiT on the action chunk that starts at that step, each step's
dream queries predict its frame t + future_offset, each step's object queries its active target's
three-view latent. "Mean over valid (b, t)" means: per-step values are averaged over the steps whose
mask is True; with no such step the term is 0 (and still part of the graph).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mindvla.config import ObjectiveConfig
from mindvla.errors import UserError


class ObjectiveError(UserError):
    """A loss asked for without the batch keys (supervision) it needs."""


def masked_step_mean(per_step: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
    """Mean of per-step values [B, K] over the steps where ``valid`` [B, K] is True (0 if none)."""
    if valid is None:
        return per_step.mean()
    w = valid.to(per_step.dtype)
    return (per_step * w).sum() / w.sum().clamp(min=1.0)


def tri_view_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Seed eq. 2: mean over valid (b, t) of ||Z_hat - Z||^2 / numel, pred/target [B, K, ...]."""
    per_step = (pred.float() - target.float()).pow(2).flatten(2).mean(-1)  # [B, K]
    return masked_step_mean(per_step, valid)


def geo_alignment_loss(projected: list[torch.Tensor], targets: list[torch.Tensor],
                       valid: torch.Tensor | None = None) -> torch.Tensor:
    """Seed eq. 3: mean over valid (b, t) and j of 1 - cos(phi_j(h_j), f_j); J tensors [B, K, D] each."""
    if len(projected) != len(targets):
        raise ObjectiveError(f"L_geo: {len(projected)} projected layers but {len(targets)} teacher layers")
    per_step = torch.stack([1.0 - F.cosine_similarity(p.float(), f.float(), dim=-1)
                            for p, f in zip(projected, targets)]).mean(0)  # [B, K]
    return masked_step_mean(per_step, valid)


def action_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Diffusion epsilon MSE over the chunk entries where ``mask`` [N, chunk] is True; pred [N, chunk, A]."""
    per_entry = (pred.float() - target.float()).pow(2).mean(-1)  # [N, chunk]
    return masked_step_mean(per_entry, mask)


def prediction_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """L_pred: future-frame MSE, pred/target [B, K, n_cams, 3, H, W]; mean over valid (b, t)."""
    return tri_view_loss(pred, target, valid)


def frame_difference_mask(current: torch.Tensor, future: torch.Tensor, threshold: float) -> torch.Tensor:
    """Dynamic regions when the data gives none: pixels whose colour changes by > threshold, [B, K, C, H, W]."""
    return ((future.float() - current.float()).abs().amax(dim=3) > threshold).float()


def dynamic_loss(pred: torch.Tensor, target: torch.Tensor, weight: torch.Tensor,
                 valid: torch.Tensor | None = None) -> torch.Tensor:
    """L_dyn: per step sum(w * se) / sum(w) of the future frame; weight [B, K, 1|n_cams, H, W].

    Steps without any dynamic pixel carry no signal and are left out of the mean.
    """
    w = weight.float().unsqueeze(3).expand_as(pred)  # [B, K, C, 3, H, W]
    se = (pred.float() - target.float()).pow(2)
    total = w.flatten(2).sum(-1)  # [B, K]
    per_step = (se * w).flatten(2).sum(-1) / total.clamp(min=1e-6)
    has = total > 0
    return masked_step_mean(per_step, has if valid is None else has & valid.bool())


def _need(batch: dict[str, torch.Tensor], keys: tuple[str, ...], term: str) -> None:
    missing = [k for k in keys if k not in batch]
    if missing:
        raise ObjectiveError(f"{term} is switched on but the batch has no {', '.join(missing)} "
                             "(train with --supervision, or switch the term off)")


def compute_losses(model: torch.nn.Module, batch: dict[str, torch.Tensor],
                   obj: ObjectiveConfig) -> dict[str, torch.Tensor]:
    """Forward ``model`` on ``batch`` and combine the switched-on terms.

    Returns ``{"loss": total}`` plus ``loss_act``, ``loss_pred``, ``loss_dyn``, ``loss_tri``,
    ``loss_geo`` for the terms that are on (detached). L_dyn uses ``batch["dyn_mask"]`` when present,
    otherwise the frame-difference mask of ``images`` vs ``future_images`` (``obj.dyn_threshold``).
    ``future_valid`` [B, T] (optional) drops steps whose future frame lies past the episode end.
    """
    if obj.use_tri and getattr(model, "latent_head", None) is None:
        raise ObjectiveError("objective.use_tri needs a model with object queries (model.object_queries=true)")
    heads = [h for h, on in (("future", obj.use_pred or obj.use_dyn), ("latent", obj.use_tri),
                             ("geo", obj.use_geo)) if on]
    out = model(batch, heads=heads)  # only the heads of the terms that are on
    valid = batch["valid"].bool()
    terms: dict[str, tuple[float, torch.Tensor]] = {}
    if obj.use_act:
        _need(batch, ("actions", "action_mask"), "L_act")
        amask = batch["action_mask"].bool()
        sel = valid & amask.any(-1)  # [B, T]
        eps_pred, eps = model.action_head.noise_pred(batch["actions"][sel].float(), out.action_cond[sel])
        terms["act"] = (1.0, action_loss(eps_pred, eps, amask[sel]))
    if obj.use_pred or obj.use_dyn:
        _need(batch, ("future_images",), "L_pred/L_dyn")
        fvalid = valid & batch["future_valid"].bool() if "future_valid" in batch else valid
        if obj.use_pred:
            terms["pred"] = (obj.lambda_pred, prediction_loss(out.future_pred, batch["future_images"], fvalid))
        if obj.use_dyn:
            w = batch.get("dyn_mask")
            if w is None:
                w = frame_difference_mask(batch["images"], batch["future_images"], obj.dyn_threshold)
            terms["dyn"] = (obj.lambda_dyn, dynamic_loss(out.future_pred, batch["future_images"], w, fvalid))
    if obj.use_tri:
        _need(batch, ("tri_target", "tri_valid"), "L_tri")
        terms["tri"] = (obj.lambda_tri, tri_view_loss(out.latent_pred, batch["tri_target"],
                                                      valid & batch["tri_valid"].bool()))
    if obj.use_geo:
        _need(batch, ("geo_target", "geo_valid"), "L_geo")
        target = batch["geo_target"]  # [B, T, J, D]
        if target.shape[2] != len(out.geo_proj):
            raise ObjectiveError(f"L_geo: geo_target has {target.shape[2]} layers, model.align_layers has "
                                 f"{len(out.geo_proj)}")
        terms["geo"] = (obj.lambda_geo, geo_alignment_loss(out.geo_proj, list(target.unbind(2)),
                                                           valid & batch["geo_valid"].bool()))
    if not terms:
        raise ObjectiveError("every objective term is switched off")
    total = sum(lam * value for lam, value in terms.values())
    losses = {"loss": total}
    losses.update({f"loss_{k}": v.detach() for k, (_, v) in terms.items()})
    return losses
