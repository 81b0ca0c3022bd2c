"""Stage partition (paper Eq. 5-6, as docs/contract.md section 1 fixes it).

Frames are 0-based. With given frames P0 (stage 0):

    d(i)  = min_{g in P0} |i - g|                 (Eq. 5)
    step  = ceil(max_i d(i) / K)
    stage = ceil(d(i) / step)                     (given frames: d = 0 -> stage 0)

This is the official code's form of Eq. 6. The paper writes ceil(d(i) / max d * K); the
two agree whenever K divides max d, and otherwise the code's form is the one the whole
project (Python sampler, Rust engine) uses. Its stages 1..ceil(max d / step) are all
non-empty, so K > max d (or an unlucky max d) simply gives fewer stages.

Edge cases (contract section 1): no given frame -> every frame is stage 1 (plain text
to motion, one stage); every frame given -> every frame is stage 0 (nothing to
generate).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch


def _check_k(K: int) -> None:
    if int(K) < 1:
        raise ValueError(f"K (number of stages) must be >= 1, got {K}")


def distance_to_given(n_frames: int, given: Sequence[int]) -> np.ndarray:
    """Eq. 5: distance of each frame to its nearest given frame, int64 [N].

    With no given frame the distance is undefined; returns all -1.
    """
    if n_frames < 0:
        raise ValueError(f"n_frames must be >= 0, got {n_frames}")
    g = np.unique(np.asarray(list(given), dtype=np.int64))
    if g.size and (g[0] < 0 or g[-1] >= n_frames):
        raise ValueError(f"given frames must lie in [0, {n_frames}), got {sorted(set(given))}")
    if g.size == 0:
        return np.full(n_frames, -1, dtype=np.int64)
    i = np.arange(n_frames, dtype=np.int64)
    return np.abs(i[:, None] - g[None, :]).min(axis=1)


def stage_of_frames(n_frames: int, given: Sequence[int], K: int) -> np.ndarray:
    """Stage of every frame, int64 [N]: 0 = given, 1..n_stages = generated in that stage."""
    _check_k(K)
    d = distance_to_given(n_frames, given)
    if n_frames == 0:
        return d
    if d[0] < 0:  # no given frame: one stage
        return np.ones(n_frames, dtype=np.int64)
    max_d = int(d.max())
    if max_d == 0:  # every frame given
        return np.zeros(n_frames, dtype=np.int64)
    step = -(-max_d // int(K))
    return -(-d // step)


def num_stages(stage: np.ndarray) -> int:
    """Number of non-empty generation stages of a partition (0 when all frames are given)."""
    return int(stage.max()) if stage.size else 0


def stages_torch(given: torch.Tensor, lengths: torch.Tensor, K: int | torch.Tensor) -> torch.Tensor:
    """Vectorized partition for a training batch.

    given:   [B, T] bool, true at given frames (entries at or past a row's length are ignored)
    lengths: [B] int, number of real frames per row
    K:       int, or [B] int per row
    returns  [B, T] int64: the stage of each real frame, -1 at padding.
    """
    B, T = given.shape
    device = given.device
    idx = torch.arange(T, device=device, dtype=torch.int64)
    lengths = lengths.to(device=device, dtype=torch.int64)
    valid = idx[None, :] < lengths[:, None]
    g = given.bool() & valid
    big = 4 * T + 4
    # nearest given frame at or before i, and at or after i (two scans)
    last = torch.where(g, idx[None, :], torch.full_like(idx, -big)[None, :].expand(B, T))
    last = torch.cummax(last, dim=1).values
    nxt = torch.where(g, idx[None, :], torch.full_like(idx, 2 * big)[None, :].expand(B, T))
    nxt = torch.cummin(nxt.flip(1), dim=1).values.flip(1)
    d = torch.minimum(idx[None, :] - last, nxt - idx[None, :])
    d = torch.where(valid, d, torch.zeros_like(d))
    max_d = d.max(dim=1).values  # [B]
    Kt = torch.as_tensor(K, device=device, dtype=torch.int64).expand(B)
    if bool((Kt < 1).any()):
        raise ValueError("K (number of stages) must be >= 1")
    step = torch.clamp((max_d + Kt - 1) // Kt, min=1)
    stage = (d + step[:, None] - 1) // step[:, None]
    has_given = g.any(dim=1)
    stage = torch.where(has_given[:, None], stage, torch.ones_like(stage))
    return torch.where(valid, stage, torch.full_like(stage, -1))
