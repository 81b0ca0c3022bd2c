"""DDPM forward process for training (docs/contract.md section 3).

T = 1000 steps, betas = linspace(1e-4, 0.02, T) computed in float64 (as diffusers does),
alphas_cumprod = cumprod(1 - betas). The network predicts x0 ("sample").
Sampling (UniPC) lives in pmg.sampler.
"""

from __future__ import annotations

import torch

NUM_TRAIN_TIMESTEPS = 1000
BETA_START, BETA_END = 1e-4, 0.02


def betas(T: int = NUM_TRAIN_TIMESTEPS, beta_start: float = BETA_START, beta_end: float = BETA_END) -> torch.Tensor:
    return torch.linspace(beta_start, beta_end, T, dtype=torch.float64)


def alphas_cumprod(T: int = NUM_TRAIN_TIMESTEPS, beta_start: float = BETA_START, beta_end: float = BETA_END) -> torch.Tensor:
    """float64 [T]."""
    return torch.cumprod(1.0 - betas(T, beta_start, beta_end), dim=0)


_AC = alphas_cumprod()


def q_sample(x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor, ac: torch.Tensor | None = None) -> torch.Tensor:
    """x_t = sqrt(ac[t]) x0 + sqrt(1 - ac[t]) noise, with t [B] and x0, noise [B, ...]."""
    ac = (_AC if ac is None else ac).to(x0.device)[t.long()]
    shape = (-1,) + (1,) * (x0.dim() - 1)
    a = ac.sqrt().to(x0.dtype).reshape(shape)
    s = (1.0 - ac).sqrt().to(x0.dtype).reshape(shape)
    return a * x0 + s * noise


def eps_from_x0(x_t: torch.Tensor, x0: torch.Tensor, t: torch.Tensor, ac: torch.Tensor | None = None) -> torch.Tensor:
    """The noise an x0 estimate implies: (x_t - sqrt(ac) x0) / sqrt(1 - ac)."""
    ac = (_AC if ac is None else ac).to(x0.device)[t.long()]
    shape = (-1,) + (1,) * (x0.dim() - 1)
    a = ac.sqrt().to(x0.dtype).reshape(shape)
    s = (1.0 - ac).sqrt().to(x0.dtype).reshape(shape)
    return (x_t - a * x0) / s


def x0_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """MSE over the valid slots [B, G] and all dims, mean-reduced (the official cal_loss).

    Returns 0 (with a graph) when no slot is valid.
    """
    err = (pred.float() - target.float()).pow(2).mean(dim=-1)  # [B, G]
    n = valid.sum()
    return torch.where(n > 0, (err * valid).sum() / n.clamp(min=1), err.sum() * 0.0)
