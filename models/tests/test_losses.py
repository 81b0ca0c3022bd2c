"""pmg.losses: the foot-contact loss, checked against the golden HumanML3D clip's own
joint positions (an independent reference: HumanML3D computed its features from them)."""

import numpy as np
import pytest
import torch

from pmg import losses as L
from pmg import motion as M
from test_motion import GOLDEN_FEATS, GOLDEN_JOINTS, needs_golden


@needs_golden
def test_foot_displacement_is_the_feet_steps_of_the_golden_clip():
    # |u| is the foot's XZ step length whatever the frame it is written in, so it must
    # equal the step of the clip's own joints
    f, j = np.load(GOLDEN_FEATS), np.load(GOLDEN_JOINTS)
    x = torch.as_tensor(M.hml_to_pmg(f), dtype=torch.float64)[None]
    u = L.foot_displacement(x)[0].numpy()  # [169, 4, 2]
    feet = list(M.FOOT_CONTACT_JOINTS)
    step = j[1:, feet][..., [0, 2]] - j[:-1, feet][..., [0, 2]]
    np.testing.assert_allclose(np.linalg.norm(u, axis=-1), np.linalg.norm(step, axis=-1), atol=2e-4)
    # and the clip's planted feet (its contact channels) hardly move: under 5 cm/frame,
    # the HumanML3D contact rule
    c = f[:-1, 259:263] > 0.5
    assert c.sum() > 100 and float(np.linalg.norm(u, axis=-1)[c].max()) < 0.05


def _clip_batch():
    """Two rows of synthetic normalized features [2, 6, 267] with mean 0 / std 1 (raw =
    normalized), a right foot in contact on frames 0-3 of row 0, nothing in row 1."""
    x = torch.zeros(2, 6, M.PMG_DIM, dtype=torch.float64)
    x[0, :4, M.PMG_CONTACT.start + 2] = 1.0  # joint 8 (r_ankle)
    return x


def test_loss_is_the_planted_foot_speed_squared():
    target = _clip_batch()
    pred = target.clone()
    pred[0, :, 5] = 0.01  # the root walks 1 cm/frame sideways, the pose stands: the foot slides
    pos = torch.arange(6).repeat(2, 1)
    valid = torch.ones(2, 6, dtype=torch.bool)
    mean, std = torch.zeros(M.PMG_DIM, dtype=torch.float64), torch.ones(M.PMG_DIM, dtype=torch.float64)
    loss = L.foot_contact_loss(pred, target, pos, valid, mean, std)
    # contact at frames 0..3 of row 0: 4 pairs, each 0.01 m/frame = 0.2 m/s
    assert float(loss) == pytest.approx(0.2 ** 2, rel=1e-6)
    # a pose whose foot steps back as the root goes on keeps the foot planted
    ric = pred[0, :, M.PMG_RIC].reshape(6, 21, 3)
    ric[:, 7, 0] = -0.01 * torch.arange(6, dtype=torch.float64)
    pred[0, :, M.PMG_RIC] = ric.reshape(6, 63)
    assert float(L.foot_contact_loss(pred, target, pos, valid, mean, std)) == pytest.approx(0.0, abs=1e-12)


def test_loss_skips_non_consecutive_and_invalid_slots_and_has_a_graph_when_empty():
    target = _clip_batch()
    pred = target.clone()
    pred[0, :3, 5] = torch.tensor([0.01, 0.02, 0.03], dtype=torch.float64)  # the root's steps
    mean, std = torch.zeros(M.PMG_DIM, dtype=torch.float64), torch.ones(M.PMG_DIM, dtype=torch.float64)
    # slots of frames 0, 1, 5, 6, 7, 8: of the pairs that start at a contact slot (0..3),
    # (0, 1), (2, 3) and (3, 4) are consecutive frames, (1, 2) is not: (0.2^2 + 0.6^2 +
    # 0^2) / 3 in (m/s)^2
    pos = torch.tensor([[0, 1, 5, 6, 7, 8]] * 2)
    valid = torch.ones(2, 6, dtype=torch.bool)
    loss = L.foot_contact_loss(pred, target, pos, valid, mean, std)
    assert float(loss) == pytest.approx((0.04 + 0.36) / 3, rel=1e-6)
    # no valid pair at all: 0, and backward still works
    p = pred.clone().requires_grad_(True)
    none = L.foot_contact_loss(p, target, pos, torch.zeros(2, 6, dtype=torch.bool), mean, std)
    none.backward()
    assert float(none) == 0.0 and p.grad is not None


def test_the_root_channels_get_no_gradient():
    # the pose follows the root's travel; the root is not slowed to where the feet stand
    target = _clip_batch()
    pred = target.clone()
    pred[0, :, 5] = 0.01
    pred.requires_grad_(True)
    pos = torch.arange(6).repeat(2, 1)
    valid = torch.ones(2, 6, dtype=torch.bool)
    mean, std = torch.zeros(M.PMG_DIM, dtype=torch.float64), torch.ones(M.PMG_DIM, dtype=torch.float64)
    L.foot_contact_loss(pred, target, pos, valid, mean, std).backward()
    assert float(pred.grad[..., :8].abs().max()) == 0.0
    assert float(pred.grad[..., M.PMG_RIC].abs().max()) > 0.0
    # and rows=False drops a row
    assert float(L.foot_contact_loss(pred, target, pos, valid, mean, std, rows=torch.tensor([False, True]))) == 0.0
