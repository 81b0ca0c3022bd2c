"""pmg.selfcheck: the keyframes' check on the model, its weight on constructed poses, the
move toward the keyframes' interpolation, and the check end to end on the tiny bundle."""

from pathlib import Path

import numpy as np
import pytest
import torch

from pmg import evaluate as E
from pmg import selfcheck as S
from pmg.output import output
from pmg.sampler import OrtRunner, generate_bundle

TINY = Path(__file__).resolve().parents[1] / "bundles" / "tiny"


def _poses(n, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 22, 3))


def test_hidden_requests_leave_out_each_keyframe_from_three_on():
    kfs = [(f, p) for f, p in zip((3, 10, 20), _poses(3))]
    assert S.hidden_requests(kfs[:2]) == []
    hidden = S.hidden_requests(kfs[::-1])  # in frame order whatever the caller's
    assert [f for f, _ in hidden] == [3, 10, 20]
    for f, rest in hidden:
        assert [g for g, _ in rest] == [g for g, _ in kfs if g != f]


def test_hidden_indices_are_all_up_to_the_cap_then_spread():
    assert S.hidden_indices(2) == []
    assert S.hidden_indices(3) == [0, 1, 2]
    assert S.hidden_indices(8) == list(range(8))
    assert S.hidden_indices(9) == [0, 1, 2, 3, 5, 6, 7, 8]
    for n in range(9, 200):
        h = S.hidden_indices(n)
        assert len(h) == S.MAX_HIDDEN and (h[0], h[-1]) == (0, n - 1) and h == sorted(set(h))


def test_interpolate_is_linear_between_and_held_beyond():
    p = _poses(2)
    lerp = S.interpolate(12, [8, 2], p[[1, 0]])  # unsorted frames are sorted with their poses
    np.testing.assert_allclose(lerp[2], p[0])
    np.testing.assert_allclose(lerp[8], p[1])
    np.testing.assert_allclose(lerp[5], 0.5 * (p[0] + p[1]))
    np.testing.assert_allclose(lerp[:2], np.repeat(p[:1], 2, axis=0))
    np.testing.assert_allclose(lerp[9:], np.repeat(p[1:], 3, axis=0))
    np.testing.assert_allclose(S.interpolate(12, [2, 8], p), E.lerp_baseline(12, [2, 8], p), atol=1e-6)


def test_fit_trust_is_the_least_squares_weight_clipped():
    lerp, model = _poses(2, 1)[:, None]
    assert S.fit_trust(model, lerp, lerp + 0.3 * (model - lerp)) == pytest.approx(0.3)
    assert S.fit_trust(model, lerp, lerp - (model - lerp)) == 0.0
    assert S.fit_trust(model, lerp, model + (model - lerp)) == 1.0
    assert S.fit_trust(lerp, lerp, model) == 1.0  # the model is the interpolation: nothing to weigh


def test_fit_trust_shrinks_toward_the_prior_as_far_as_the_hidden_frames_disagree():
    """Two hidden frames of the same size whose own weights are u and v: the fit is their
    mean, the left-out fits are v and u, the jackknife variance (u - v)^2 / 4."""
    lerp, model = _poses(2, 1)
    two = np.stack([model, model]), np.stack([lerp, lerp])

    def fit(u, v):
        return S.fit_trust(*two, np.stack([lerp + u * (model - lerp), lerp + v * (model - lerp)]))

    def expected(u, v):
        w, s2 = (u + v) / 2, (u - v) ** 2 / 4
        return float(np.clip(w + (S.PRIOR - w) * s2 / (S.PRIOR_SD ** 2 + s2), 0, 1))

    assert fit(0.3, 0.3) == pytest.approx(0.3)  # they agree: the fit as it is
    assert fit(0.6, 1.0) == pytest.approx(0.74)  # 0.8 + (0.5 - 0.8) 0.04 / (0.16 + 0.04)
    for u, v in ((0.6, 1.0), (-0.6, 2.2), (0.0, 1.0), (1.4, 2.2), (-1.0, 0.2)):
        assert fit(u, v) == pytest.approx(expected(u, v))
    assert fit(-0.6, 2.2) < fit(0.6, 1.0) < 0.8  # the more they disagree, the nearer the prior


def test_trust_of_weighs_the_model_at_the_hidden_frames():
    """Keyframes on a curve: a model that predicts each hidden pose exactly earns 1; one
    that points away from the truth earns 0; one halfway toward it earns 1 (the weight is
    clipped); one that goes twice as far earns 0.5."""
    t = np.arange(5) * 6.0
    real = np.zeros((5, 22, 3))
    real[..., 0] = np.sin(t / 8.0)[:, None]
    real[..., 1] = np.linspace(0, 1, 22)[None]
    kfs = [(int(f), real[i]) for i, f in enumerate(t)]
    lerps = {f: S.interpolate(25, [g for g, _ in rest], [p for _, p in rest])[f] for f, rest in S.hidden_requests(kfs)}
    pose = dict(kfs)
    assert S.trust_of(25, kfs, {f: pose[f] for f in lerps}) == pytest.approx(1.0)
    assert S.trust_of(25, kfs, {f: 2 * lerps[f] - pose[f] for f in lerps}) == 0.0
    assert S.trust_of(25, kfs, {f: 0.5 * (lerps[f] + pose[f]) for f in lerps}) == pytest.approx(1.0)
    assert S.trust_of(25, kfs, {f: lerps[f] + 2 * (pose[f] - lerps[f]) for f in lerps}) == pytest.approx(0.5)
    assert S.trust_of(25, kfs, {}) == 1.0


def test_blend_moves_generated_known_frames_toward_the_interpolation():
    j = _poses(10, 2)
    given = np.zeros(10, bool)
    given[[2, 7]] = True
    known = np.ones(10, bool)
    known[9] = False
    assert S.blend(j, given, known, 1.0) is j
    b = S.blend(j, given, known, 0.25)
    lerp = S.interpolate(10, [2, 7], j[[2, 7]])
    move = known & ~given
    np.testing.assert_allclose(b[move], lerp[move] + 0.25 * (j[move] - lerp[move]))
    np.testing.assert_array_equal(b[~move], j[~move])  # given frames and the unknown one untouched


def _keyframes(n, frames):
    """One pose of a tiny-bundle run, carried along +X at 1 cm per frame: the inner
    keyframes are the interpolation of the others, so a model that does not glide earns
    little trust."""
    base = generate_bundle(OrtRunner(TINY), "a person walks forward", n, generator=torch.Generator().manual_seed(0))
    return [(f, base.joints[0] + np.array([0.01 * f, 0.0, 0.0], np.float32)) for f in frames]


def test_self_check_on_the_tiny_bundle():
    """Below three keyframes it does nothing; from three its own sampling is the same as
    without it, the joints are the output stages' at its trust (low here: the keyframes
    glide, and interpolation predicts the inner ones exactly), the keyframes are met and
    the bones stay rigid."""
    runner = OrtRunner(TINY)
    kfs = _keyframes(40, [4, 18, 33])

    def gen(k, check):
        return generate_bundle(runner, "a person waves", 40, k, generator=torch.Generator().manual_seed(5),
                               self_check=check)

    two, two_checked = gen(kfs[:2], False), gen(kfs[:2], True)
    np.testing.assert_array_equal(two.joints, two_checked.joints)
    assert two_checked.trust == 1.0
    plain, checked = gen(kfs, False), gen(kfs, True)
    np.testing.assert_array_equal(plain.sample.features, checked.sample.features)
    assert checked.trust < 0.5 and plain.trust == 1.0
    b = runner.bundle
    given = checked.sample.stage_of_frame == 0
    again = output(checked.raw, given, checked.transform, contact_height=b.contact_height,
                   placement=checked.transform, trust_weight=checked.trust)
    np.testing.assert_allclose(checked.joints, again.joints, atol=1e-6)
    assert np.abs(checked.joints - plain.joints).max() > 1e-2
    lerp = S.interpolate(40, [f for f, _ in kfs], [p for _, p in kfs])
    assert np.abs(checked.joints - lerp).mean() < np.abs(plain.joints - lerp).mean()
    for f, p in kfs:
        assert np.abs(checked.joints[f] - p).max() < 1e-4
    assert E.bone_variation([checked.joints]) < 0.005
    # the stage events carry the moved motion: the last one is the final joints
    last = checked.sample.stage_of_frame == checked.sample.n_stages
    np.testing.assert_array_equal(checked.stage_joints[-1], checked.joints[last])
    first = checked.sample.stage_of_frame == 1
    moved = output(checked.raw, given, checked.transform, known=checked.sample.stage_of_frame <= 1,
                   contact_height=b.contact_height, placement=checked.transform, trust_weight=checked.trust)
    np.testing.assert_allclose(checked.stage_joints[0], moved.joints[first], atol=1e-6)


def test_hidden_runs_make_no_stage_events(monkeypatch):
    """The hidden runs pass the output stages once each (their result), not once per
    stage: nobody reads their stage events. A run without stage events has the same
    joints as one with them."""
    import pmg.sampler as sampler_module

    runner = OrtRunner(TINY)
    kfs = _keyframes(40, [4, 18, 33])

    def gen(**kw):
        return generate_bundle(runner, "a person waves", 40, kfs, generator=torch.Generator().manual_seed(5),
                               stages=3, **kw)

    quiet, full = gen(stage_events=False), gen()
    assert quiet.stage_joints == [] and len(full.stage_joints) == full.sample.n_stages == 3
    np.testing.assert_array_equal(quiet.joints, full.joints)
    calls = []
    real = sampler_module.output
    monkeypatch.setattr(sampler_module, "output", lambda *a, **kw: calls.append(kw.get("known")) or real(*a, **kw))
    checked = gen(self_check=True)
    # 3 hidden runs (their results), the request's result, its 2 earlier stage events
    assert len(calls) == 3 + 1 + 2, len(calls)
    assert sum(k is not None for k in calls) == 2
    assert len(checked.stage_joints) == 3
