"""The foot-contact loss: a planted foot does not move, in the channels the service
decodes the motion from.

The service places a frame's joints with the root's velocity channels and the
root-relative pose (ric), not with the absolute root channels (``pmg.decode``). The x0
loss trains each channel on its own, and nothing makes them agree: on the default model's
text-only walks (16 runs, its own contact channels, the ric and root channels smoothed as
``pmg.decode`` smooths them) a foot in contact moved at 0.66 m/s, against 0.035 m/s in the
Bandai training clips. That is the root outrunning the steps the foot lock then fights
(docs/motion.md). This loss is MDM's foot-contact loss (Tevet et al. 2023) written in
those channels: for two consecutive target frames t, t + 1 and a foot joint j in contact
at t (the target's contact channel), the foot's XZ displacement in the facing frame of
t + 1,

    u = v[t] + ric_j[t + 1] - ric_j[t] R_y(-2 w[t])

(v the root XZ velocity, w the root angular velocity, HumanML3D's conventions: the frame
turns by 2 w[t] from t to t + 1, ``pmg.decode``), is driven to zero. It is the mean of
``|u|^2`` in (m/s)^2 over the contact entries, so that its weight (``train.foot_loss``)
reads against the x0 loss in the same units whatever the frame rate.
"""

from __future__ import annotations

import torch

from .decode import ROOT_LIN_VEL, ROOT_ROT_VEL
from .motion import FOOT_CONTACT_JOINTS, FPS, PMG_CONTACT, PMG_RIC


def foot_displacement(x: torch.Tensor) -> torch.Tensor:
    """u [B, S - 1, 4, 2] (metres per frame) of raw features x [B, S, 267] whose slots s,
    s + 1 are consecutive frames: for each foot joint of ``FOOT_CONTACT_JOINTS``, its XZ
    step from s to s + 1 in the facing frame of s + 1."""
    w = x[:, :-1, ROOT_ROT_VEL]
    v = x[:, :-1, ROOT_LIN_VEL]
    ric = x[..., PMG_RIC].reshape(x.shape[0], x.shape[1], -1, 3)
    feet = [j - 1 for j in FOOT_CONTACT_JOINTS]  # ric holds joints 1..21
    r0, r1 = ric[:, :-1, feet], ric[:, 1:, feet]
    a = (-2.0 * w)[..., None]
    c, s = torch.cos(a), torch.sin(a)
    # the row vector (x, y, z) @ R_y(a) = (x c - z s, y, x s + z c)
    rx = r0[..., 0] * c - r0[..., 2] * s
    rz = r0[..., 0] * s + r0[..., 2] * c
    return torch.stack([v[..., None, 0] + r1[..., 0] - rx, v[..., None, 1] + r1[..., 2] - rz], dim=-1)


def foot_contact_loss(pred: torch.Tensor, target: torch.Tensor, pos: torch.Tensor, valid: torch.Tensor,
                      mean: torch.Tensor, std: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
    """Mean squared planted-foot speed ((m/s)^2) of the normalized x0 prediction
    ``pred`` [B, S, 267] over consecutive valid target slots (``pos`` [B, S] their frames,
    in order) and the feet the normalized ``target`` has in contact at the first of the
    two; ``rows`` (bool [B]) keeps only those rows. Returns 0 (with a graph) when there is
    no such entry.

    The root channels get no gradient from it: the pose has to follow the root's travel,
    not the root to stop where the predicted feet stand. With them in the gradient, a
    fine-tune (weight 1, 1,000 steps) cut the text-only walk from 7.2 to 4.5 m and doubled
    the joint error at 2 given frames: a noisy sample's x0 prediction blurs the steps, and
    the cheapest way to agree with blurred steps is a slower root."""
    raw = pred.float() * std + mean
    raw = torch.cat([raw[..., :ROOT_LIN_VEL.stop].detach(), raw[..., ROOT_LIN_VEL.stop:]], dim=-1)
    contact = (target.float() * std + mean)[:, :-1, PMG_CONTACT] > 0.5  # [B, S - 1, 4]
    pair = valid[:, :-1] & valid[:, 1:] & (pos[:, 1:] == pos[:, :-1] + 1)
    if rows is not None:
        pair = pair & rows[:, None]
    m = (contact & pair[..., None]).float()
    speed2 = foot_displacement(raw).pow(2).sum(dim=-1) * float(FPS * FPS)
    n = m.sum()
    return torch.where(n > 0, (speed2 * m).sum() / n.clamp(min=1), speed2.sum() * 0.0)
