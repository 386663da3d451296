"""DiT action head: denoises an action chunk conditioned on the action-query outputs.

Training: diffusers ``DDPMScheduler`` (100 steps, ``squaredcos_cap_v2``, epsilon prediction, or with
``prediction="sample"`` the clean chunk, which learns the conditional mean sooner on a small budget);
the condition is replaced by a learned null condition with probability ``cond_dropout``
(classifier-free guidance). Training timesteps are uniform (DDPM) or, with ``t_bias`` a > 1, drawn as
t/T ~ Beta(a, 1): more often at high noise, where only the condition tells the chunk (pi0 draws its
flow-matching times from a Beta that favours noisy ones). Inference: ``DDIMScheduler`` with
``diffusion_infer_steps`` steps (eta 0) and guidance ``eps_u + s (eps_c - eps_u)``; deterministic given a
``torch.Generator``. Sequence per sample: [timestep token, condition tokens, action tokens], bidirectional
attention, adaLN-zero modulation from timestep + mean condition (DiT).

Why ``t_bias``: at low noise the noisy chunk nearly is the answer, so uniform timesteps spend much of a small
budget teaching the head to copy its input. Measured (scratch, the five quick metaworld tasks, 4500 steps,
reach-v3 successes out of 20 on the plan): conv keypoints + state + instruction into an MLP, trained by MSE on
the chunk, 15; the same MLP giving this head its 3 condition tokens, uniform timesteps, 3 (4 with a single
trailing DDIM step, so not the sampler); timesteps only in [50, 100), 11; only t = 99, 11.

``cond_skip`` (clean-chunk prediction only) adds a linear map of the normed condition to the DiT's output, zero at
init, so the conditional mean a regression would fit is one linear layer away. Measured (scratch, the tiny VLA on the
five quick metaworld tasks, 4500 steps, the quick settings, first 6 frames of pick-place's 40 training demos, the
chunk's first x action vs the demo's): without the skip the sampled x had slope 0.15 and correlation 0.68 although
a ridge probe of the same condition tokens read it with held-out R^2 0.77; with the skip, slope 0.94 and
correlation 0.97 (guidance 1.0). Closed loop, 20 episodes each: reach-v3 16 vs 13, pick-place-v3 7 vs 3.

``cond_norm="batch"`` BatchNorms the condition tokens (no affine; running statistics at inference)
before the head reads them. The action-query outputs are LayerNorm'd tokens whose episode-dependent part
is a small fraction of each; the head's own per-token LayerNorms keep it small, and the denoiser can lower
its loss from the noisy chunk alone. Measured (scratch probe, tiny VLA with ``vision_norm="batch"``, every
step of 30 reach-v3 demos, 1600 steps): R^2 of the x / z first action on the demos' first 3 steps, for the
clean chunk predicted from pure noise, 0.53 / 0.47 with "batch", -0.11 / 0.07 with "none".
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
from diffusers import DDIMScheduler, DDPMScheduler


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of integer timesteps [N] -> [N, dim]."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float()[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class DiTBlock(nn.Module):
    def __init__(self, dim: int, n_head: int):
        super().__init__()
        self.ln_1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.attn = nn.MultiheadAttention(dim, n_head, batch_first=True)
        self.ln_2 = nn.LayerNorm(dim, elementwise_affine=False)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(approximate="tanh"), nn.Linear(4 * dim, dim))
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        nn.init.zeros_(self.ada[1].weight)
        nn.init.zeros_(self.ada[1].bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        s1, b1, g1, s2, b2, g2 = self.ada(c).unsqueeze(1).chunk(6, dim=-1)  # each [N, 1, dim]
        h = self.ln_1(x) * (1 + s1) + b1
        x = x + g1 * self.attn(h, h, h, need_weights=False)[0]
        h = self.ln_2(x) * (1 + s2) + b2
        return x + g2 * self.mlp(h)


class DiTActionHead(nn.Module):
    """eps_theta(noisy chunk [N, chunk, A], t [N], cond [N, Q, E]) -> [N, chunk, A]."""

    def __init__(self, action_dim: int, chunk: int, cond_dim: int, n_cond: int, width: int, depth: int,
                 n_head: int = 4, train_steps: int = 100, infer_steps: int = 10, cond_dropout: float = 0.1,
                 cfg_scale: float = 1.5, prediction: str = "epsilon", cond_norm: str = "none", t_bias: float = 1.0,
                 cond_skip: bool = False):
        super().__init__()
        if t_bias < 1.0:
            raise ValueError(f"DiT t_bias must be >= 1 (1 = uniform timesteps), got {t_bias}")
        self.t_bias = t_bias
        if prediction not in ("epsilon", "sample"):
            raise ValueError(f"DiT prediction must be 'epsilon' or 'sample', got {prediction!r}")
        if cond_norm not in ("none", "batch"):
            raise ValueError(f"DiT cond_norm must be 'none' or 'batch', got {cond_norm!r}")
        if cond_skip and prediction != "sample":
            raise ValueError("DiT cond_skip needs prediction='sample' (it adds to the clean chunk)")
        self.cond_norm = nn.BatchNorm1d(cond_dim, affine=False) if cond_norm == "batch" else None
        self.prediction = prediction
        self.action_dim, self.chunk, self.width = action_dim, chunk, width
        self.cond_dropout, self.cfg_scale, self.infer_steps = cond_dropout, cfg_scale, infer_steps
        self.x_in = nn.Linear(action_dim, width)
        self.c_in = nn.Linear(cond_dim, width)
        self.null_cond = nn.Parameter(torch.randn(n_cond, cond_dim) * 0.02)
        self.t_mlp = nn.Sequential(nn.Linear(width, width), nn.SiLU(), nn.Linear(width, width))
        self.pos = nn.Parameter(torch.randn(1 + n_cond + chunk, width) * 0.02)
        self.blocks = nn.ModuleList(DiTBlock(width, n_head) for _ in range(depth))
        self.ln_f = nn.LayerNorm(width, elementwise_affine=False)
        self.ada_f = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))
        self.out = nn.Linear(width, action_dim)
        # cond_skip: clean chunk = DiT output + a linear map of the (normed) condition, zero at init
        self.skip = nn.Linear(n_cond * cond_dim, chunk * action_dim) if cond_skip else None
        for m in (self.ada_f[1], self.out) + ((self.skip,) if cond_skip else ()):
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)
        sched = dict(num_train_timesteps=train_steps, beta_schedule="squaredcos_cap_v2", prediction_type=prediction,
                     clip_sample=False)
        self.train_scheduler = DDPMScheduler(**sched)
        self.infer_scheduler = DDIMScheduler(**sched)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        temb = self.t_mlp(timestep_embedding(t, self.width))  # [N, W]
        if self.cond_norm is not None:
            cond = self.cond_norm(cond.flatten(0, 1)).view_as(cond)
        c = self.c_in(cond)  # [N, Q, W]
        h = torch.cat([temb.unsqueeze(1), c, self.x_in(x)], dim=1) + self.pos
        mod = temb + c.mean(1)
        for block in self.blocks:
            h = block(h, mod)
        shift, scale = self.ada_f(mod).unsqueeze(1).chunk(2, dim=-1)
        h = self.ln_f(h[:, -self.chunk:]) * (1 + scale) + shift
        out = self.out(h)  # [N, chunk, A]
        if self.skip is not None:
            out = out + self.skip(cond.flatten(1)).view_as(out)
        return out

    def drop_condition(self, cond: torch.Tensor) -> torch.Tensor:
        """Training-time classifier-free dropout: each sample's condition -> null with p=cond_dropout."""
        if not self.training or self.cond_dropout <= 0:
            return cond
        drop = torch.rand(cond.shape[0], 1, 1, device=cond.device) < self.cond_dropout
        return torch.where(drop, self.null_cond.to(cond.dtype).expand_as(cond), cond)

    def noise_pred(self, actions: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Training: (prediction, target) for clean chunks [N, chunk, A]: eps or the chunk itself; global RNG."""
        noise = torch.randn_like(actions)
        t = self.train_timesteps(actions.shape[0], actions.device)
        noisy = self.train_scheduler.add_noise(actions, noise, t)
        return self(noisy, t, self.drop_condition(cond)), noise if self.prediction == "epsilon" else actions

    def train_timesteps(self, n: int, device: torch.device) -> torch.Tensor:
        """[n] training timesteps: uniform, or t/T ~ Beta(t_bias, 1) (inverse CDF u^(1/a)); global RNG."""
        steps = self.train_scheduler.config.num_train_timesteps
        if self.t_bias == 1.0:
            return torch.randint(0, steps, (n,), device=device)
        u = torch.rand(n, device=device) ** (1.0 / self.t_bias)
        return (u * steps).long().clamp_(max=steps - 1)

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, generator: torch.Generator | None = None,
               cfg_scale: float | None = None, noise: torch.Tensor | None = None) -> torch.Tensor:
        """DDIM sampling with classifier-free guidance: cond [N, Q, E] -> actions [N, chunk, A].

        ``noise`` [N, chunk, A] is the starting sample (else drawn from ``generator``)."""
        s = self.cfg_scale if cfg_scale is None else cfg_scale
        N = cond.shape[0]
        sched = DDIMScheduler.from_config(self.infer_scheduler.config)
        sched.set_timesteps(self.infer_steps, device=cond.device)
        if noise is None:
            gen_device = generator.device if generator is not None else cond.device
            noise = torch.randn(N, self.chunk, self.action_dim, generator=generator, device=gen_device)
        x = noise.to(cond.device, torch.float32)
        both = torch.cat([cond, self.null_cond.to(cond.dtype).expand_as(cond)], dim=0) if s != 1.0 else cond
        for t in sched.timesteps:
            tt = t.expand(both.shape[0]).to(cond.device)
            out = self(torch.cat([x, x], 0) if s != 1.0 else x, tt, both).float()  # the chain stays fp32
            if s != 1.0:  # guidance on the prediction (eps or clean chunk alike: both are affine in the score)
                out_c, out_u = out.chunk(2)
                out = out_u + s * (out_c - out_u)
            x = sched.step(out, t, x).prev_sample
        return x
