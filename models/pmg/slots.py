"""Packing frames into padded slot tensors (docs/contract.md section 2).

A batch of sequences [B, T, D] and a per-frame selection [B, T] bool become compact
slots: per row, the selected frames in increasing frame order, then padding. Width S =
the largest count in the batch (at least `min_slots`). Padding slots: values 0, pos 0,
valid false. The sampler (one request = one row) and training (a batch) use the same code.

Slot kinds of the condition (`cond_kind`): 0 padding, 1 original given frame, 2 frame of
an earlier stage, 3 the "no frames" slot (values 0, pos 0) a row gets when it has no
obtained frame; the model substitutes its learned token there. Every row thus has at
least one non-padding cond slot.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

KIND_PAD, KIND_GIVEN, KIND_EARLIER, KIND_NONE = 0, 1, 2, 3


class Slots(NamedTuple):
    values: torch.Tensor  # [B, S, D]
    pos: torch.Tensor  # [B, S] int64 frame index (0-based)
    valid: torch.Tensor  # [B, S] bool


class Cond(NamedTuple):
    cond: torch.Tensor  # [B, C, D]
    cond_pos: torch.Tensor  # [B, C] int64
    cond_kind: torch.Tensor  # [B, C] int64


def gather_slots(values: torch.Tensor, mask: torch.Tensor, min_slots: int = 0) -> Slots:
    """Compact the frames selected by `mask` [B, T] out of `values` [B, T, D]."""
    B, T = mask.shape
    mask = mask.bool()
    counts = mask.sum(dim=1)
    S = max(int(counts.max()) if B else 0, int(min_slots))
    idx = torch.arange(T, device=mask.device, dtype=torch.int64)
    # selected frames first (in frame order), unselected after them
    key = torch.where(mask, idx[None, :], idx[None, :] + T)
    order = torch.argsort(key, dim=1)
    if S > T:
        order = torch.cat([order, order.new_zeros(B, S - T)], dim=1)
    order = order[:, :S]
    valid = torch.arange(S, device=mask.device)[None, :] < counts[:, None]
    pos = torch.where(valid, order, torch.zeros_like(order))
    out = torch.gather(values, 1, pos[:, :, None].expand(B, S, values.shape[-1]))
    out = torch.where(valid[:, :, None], out, torch.zeros_like(out))
    return Slots(out, pos, valid)


def scatter_slots(dest: torch.Tensor, slots_values: torch.Tensor, pos: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Write valid slots back into a copy of `dest` [B, T, D] at their frame positions."""
    out = dest.clone()
    b, s = valid.nonzero(as_tuple=True)
    out[b, pos[b, s]] = slots_values[b, s].to(out.dtype)
    return out


def cond_slots(frames: torch.Tensor, given: torch.Tensor, earlier: torch.Tensor) -> Cond:
    """Condition slots from two disjoint frame selections [B, T] bool.

    `given` frames get kind 1, `earlier` frames kind 2, in one increasing frame order.
    `frames` must already hold what the slot should carry: given frames masked
    (pmg.motion.mask_given), earlier-stage frames the full x0 obtained for them.
    A row with neither gets the single kind-3 slot; width C >= 1.
    """
    given = given.bool()
    sel = given | earlier.bool()
    s = gather_slots(frames, sel, min_slots=1)
    is_given = torch.gather(given, 1, s.pos) & s.valid
    kind = torch.where(is_given, KIND_GIVEN, KIND_EARLIER)
    kind = torch.where(s.valid, kind, KIND_PAD)
    none = ~sel.any(dim=1)  # rows with no obtained frame: slot 0 is the kind-3 slot
    first = torch.arange(kind.shape[1], device=kind.device)[None, :] == 0
    kind = torch.where(none[:, None] & first, KIND_NONE, kind).to(torch.int64)
    return Cond(s.values, s.pos, kind)


def build_cond(frames: torch.Tensor, stage: torch.Tensor, k: int | torch.Tensor) -> Cond:
    """Cond slots for stage k: every frame with 0 <= stage < k (stage 0 = given, kind 1).

    stage: [B, T] int64 (-1 at padding), k: int or [B].
    """
    k = torch.as_tensor(k, device=stage.device, dtype=torch.int64).reshape(-1, 1)
    return cond_slots(frames, stage == 0, (stage > 0) & (stage < k))


def build_targets(frames: torch.Tensor, stage: torch.Tensor, k: int | torch.Tensor) -> Slots:
    """Target slots for stage k: the frames with stage == k (x_valid true)."""
    k = torch.as_tensor(k, device=stage.device, dtype=torch.int64).reshape(-1, 1)
    return gather_slots(frames, stage == k)
