"""The reference progressive sampler: stages, slots, CFG, noise injection, keyframes, and
the ONNX Runtime loop against the PyTorch loop."""

from pathlib import Path

import numpy as np
import pytest
import torch

from pmg.model import ModelConfig, PMGModel
from pmg.motion import PMG_DIM, CanonicalTransform, facing_yaw, mask_given
from pmg.output import canonical_joints
from pmg.partition import stage_of_frames
from pmg.sampler import (
    SCHEDULER_CONFIG,
    GraphRunner,
    OrtRunner,
    TorchRunner,
    generate,
    make_scheduler,
    sample,
    sample_with,
)
from pmg.text import load_text_encoder

TINY = Path(__file__).resolve().parents[1] / "bundles" / "tiny"


@pytest.fixture(scope="module")
def enc():
    return load_text_encoder("tiny-random")


@pytest.fixture(scope="module")
def model(enc):
    torch.manual_seed(3)
    return PMGModel(ModelConfig(text_dim=enc.dim, d_model=32, fsd_layers=1, tgb_layers=1, heads=2, ffn=64)).eval()


class Spy(GraphRunner):
    """Records every graph call of an inner runner."""

    def __init__(self, inner):
        self.inner, self.calls = inner, []

    def tokenize(self, texts):
        return self.inner.tokenize(texts)

    def text_encoder(self, *a):
        self.calls.append(("text_encoder", [np.array(x) for x in a]))
        return self.inner.text_encoder(*a)

    def fsd(self, *a):
        self.calls.append(("fsd", [np.array(x) for x in a]))
        return self.inner.fsd(*a)

    def denoiser(self, *a):
        self.calls.append(("denoiser", [np.array(x) for x in a]))
        return self.inner.denoiser(*a)


def _given(frames, seed=0):
    v = np.random.default_rng(seed).standard_normal((len(frames), PMG_DIM)).astype(np.float32)
    return mask_given(v)


def test_scheduler_config_is_the_contract():
    s = make_scheduler(10)
    for k, v in SCHEDULER_CONFIG.items():
        assert s.config[k] == v, k
    assert s.timesteps.tolist() == [999, 899, 799, 699, 599, 500, 400, 300, 200, 100]


@pytest.mark.parametrize("given", [[], [10], [0, 20, 39]])
@pytest.mark.parametrize("K", [1, 3])
def test_stages_slots_and_given_frames(model, enc, given, K):
    vals = _given(given)
    spy = Spy(TorchRunner(model, enc))
    steps = 3
    r = sample_with(spy, "a person walks forward", 40, given, vals, stages=K, steps=steps, guidance=3.0,
                    generator=torch.Generator().manual_seed(0))
    stage = stage_of_frames(40, given, K)
    assert np.array_equal(r.stage_of_frame, stage)
    n_st = int(stage.max())
    assert r.n_stages == n_st == (1 if not given or K == 1 else 3)
    assert r.features.shape == (40, PMG_DIM) and r.features.dtype == np.float32 and np.isfinite(r.features).all()
    # given frames come back exactly (masked), and every other frame was generated once
    if given:
        assert np.array_equal(r.features[given], vals)
    for k in range(1, n_st + 1):
        tgt = np.nonzero(stage == k)[0]
        assert np.array_equal(r.stage_frames[k - 1], tgt)
        assert r.noise[k - 1].shape == r.stage_x0[k - 1].shape == (len(tgt), PMG_DIM)
        assert np.array_equal(r.features[tgt], r.stage_x0[k - 1])

    names = [c[0] for c in spy.calls]
    assert names == ["text_encoder"] + (["fsd"] + ["denoiser"] * steps) * n_st
    ids = spy.calls[0][1][0]
    assert ids.shape[0] == 2 and np.array_equal(r.input_ids, ids)
    empty_ids, _ = enc.tokenize([""])
    assert np.array_equal(ids[1, : empty_ids.shape[1]], empty_ids[0].numpy())  # uncond = ""
    fsd_calls = [c[1] for c in spy.calls if c[0] == "fsd"]
    den_calls = [c[1] for c in spy.calls if c[0] == "denoiser"]
    for k, (text, tv, cond, cpos, ckind) in enumerate(fsd_calls, start=1):
        assert cond.shape[0] == 2 and np.array_equal(cond[0], cond[1]) and np.array_equal(ckind[0], ckind[1])
        earlier = np.nonzero((stage < k))[0]
        if len(earlier) == 0:  # the kind-3 slot
            assert ckind.tolist() == [[3], [3]] and cpos.tolist() == [[0], [0]] and (cond == 0).all()
        else:
            assert np.array_equal(cpos[0], earlier)
            assert np.array_equal(ckind[0], np.where(stage[earlier] == 0, 1, 2))
            # given slots carry the masked given values, generated ones the full x0
            assert np.array_equal(cond[0], r.features[earlier])
        assert tv.dtype == bool and np.array_equal(tv, r.attention_mask != 0)
    sched = make_scheduler(steps)
    for j, (x, xpos, xvalid, t, *_rest) in enumerate(den_calls):
        assert x.shape[0] == 2 and np.array_equal(x[0], x[1]) and xvalid.all()
        assert t.tolist() == [int(sched.timesteps[j % steps])] * 2


def test_noise_injection_reproduces(model, enc):
    given = [5, 30]
    vals = _given(given, 1)
    a = sample(model, enc, "someone jumps", 36, given, vals, 3, 4, 2.5, generator=torch.Generator().manual_seed(9))
    b = sample(model, enc, "someone jumps", 36, given, vals, 3, 4, 2.5, noise=a.noise)
    c = sample(model, enc, "someone jumps", 36, given, vals, 3, 4, 2.5, generator=torch.Generator().manual_seed(9))
    d = sample(model, enc, "someone jumps", 36, given, vals, 3, 4, 2.5, generator=torch.Generator().manual_seed(10))
    assert np.array_equal(a.features, b.features) and np.array_equal(a.features, c.features)
    assert not np.allclose(a.features, d.features)
    with pytest.raises(ValueError, match="stages"):
        sample(model, enc, "x", 36, given, vals, 3, 4, 2.5, noise=a.noise[:1])
    with pytest.raises(ValueError, match="noise for stage 2"):
        sample(model, enc, "x", 36, given, vals, 3, 4, 2.5, noise=[a.noise[0], a.noise[1][:-1], a.noise[2]])


class Constant(GraphRunner):
    """Denoiser says 1 for the cond row and 0 for the uncond row."""

    def __init__(self, enc):
        self.enc = enc

    def tokenize(self, texts):
        ids, mask = self.enc.tokenize(list(texts))
        return ids.numpy(), mask.numpy()

    def text_encoder(self, ids, mask):
        return np.zeros(ids.shape + (4,), np.float32)

    def fsd(self, text, *a):
        return text

    def denoiser(self, x, *a):
        out = np.zeros_like(x)
        out[0] = 1.0
        return out


@pytest.mark.parametrize("steps", [1, 2, 10])
def test_cfg_on_x0_and_final_step_is_the_guided_x0(enc, steps):
    r = sample_with(Constant(enc), "a person walks", 12, [0], _given([0]), stages=1, steps=steps, guidance=2.5,
                    generator=torch.Generator().manual_seed(0))
    np.testing.assert_allclose(r.features[1:], 2.5, atol=1e-5)  # u + s (c - u) = 0 + 2.5 (1 - 0)


def test_all_frames_given_and_errors(model, enc):
    spy = Spy(TorchRunner(model, enc))
    vals = _given(list(range(4)))
    r = sample_with(spy, "stand", 4, [0, 1, 2, 3], vals, 3, 10, 3.0)
    assert r.n_stages == 0 and np.array_equal(r.features, vals)
    assert [c[0] for c in spy.calls] == ["text_encoder"]
    with pytest.raises(ValueError, match="out of range"):
        sample(model, enc, "x", 10, [10], _given([0]))
    with pytest.raises(ValueError, match="duplicate"):
        sample(model, enc, "x", 10, [2, 2], _given([0, 1]))
    with pytest.raises(ValueError, match="given_values"):
        sample(model, enc, "x", 10, [2], _given([0, 1]))
    with pytest.raises(ValueError, match="max_tokens"):
        sample(model, enc, "walk " * 40, 10)


def test_generate_puts_keyframes_back_in_world_space(model, enc):
    from pmg.data import synth_clip

    joints, _ = synth_clip("walk", 40, np.random.default_rng(4))
    R = np.array([[np.cos(1.1), 0, np.sin(1.1)], [0, 1, 0], [-np.sin(1.1), 0, np.cos(1.1)]])
    world = (joints.astype(np.float64) @ R + np.array([3.0, 0.0, -1.0])).astype(np.float32)
    kfs = [(30, world[30]), (5, world[5])]
    mean = np.random.default_rng(0).normal(0, 0.1, PMG_DIM).astype(np.float32)
    std = np.full(PMG_DIM, 0.5, np.float32)
    out = generate(model, enc, "a person walks forward", 40, kfs, mean, std, stages=3, steps=3,
                   generator=torch.Generator().manual_seed(1))
    assert out.joints.shape == (40, 22, 3) and out.joints.dtype == np.float32
    for f, j in kfs:
        assert np.abs(out.joints[f] - j).max() < 1e-4
    assert abs(out.transform.shift_x - world[5, 0, 0]) < 1e-6  # the earliest keyframe defines it
    # no keyframes: one stage, and the motion is placed with frame 0's root at the XZ
    # origin facing +Z (DESIGN section 2), by a rigid move of the output stages' joints
    out0 = generate(model, enc, "a person walks forward", 20, [], mean, std, steps=2,
                    generator=torch.Generator().manual_seed(1))
    assert out0.sample.n_stages == 1
    first = out0.joints[0].astype(np.float64)
    assert abs(first[0, 0]) < 1e-5 and abs(first[0, 2]) < 1e-5
    assert abs(facing_yaw(first)) < 1e-5
    canon = canonical_joints(out0.raw, np.zeros(20, bool))
    np.testing.assert_allclose(out0.joints[..., 1], canon[..., 1], atol=1e-5)  # heights kept
    np.testing.assert_allclose(np.linalg.norm(out0.joints - out0.joints[:, :1], axis=-1),
                               np.linalg.norm(canon - canon[:, :1], axis=-1), atol=1e-5)  # rigid
    np.testing.assert_allclose(out0.transform.invert(canon), out0.joints, atol=1e-6)
    # the last stage's event carries the final joints of its frames
    last = out.sample.stage_of_frame == out.sample.n_stages
    np.testing.assert_allclose(out.stage_joints[-1], out.joints[last], atol=1e-6)


def test_canonical_transform_inverse_swaps_directions():
    t = CanonicalTransform(yaw=0.7, shift_x=-1.5, shift_z=2.25)
    p = np.random.default_rng(3).normal(size=(5, 22, 3))
    np.testing.assert_allclose(t.inverse().invert(p), t.apply(p), atol=1e-6)
    np.testing.assert_allclose(t.inverse().apply(p), t.invert(p), atol=1e-6)


@pytest.fixture(scope="module")
def tiny_torch(tmp_path_factory):
    """The PyTorch modules the committed tiny bundle was exported from (rebuilt, seeded)."""
    from pmg.model import load_checkpoint
    from pmg.tiny_bundle import build_checkpoint

    ck = build_checkpoint(tmp_path_factory.mktemp("tiny") / "checkpoint.pt")
    config, model = load_checkpoint(ck)
    return model, load_text_encoder(config["text"]["kind"], seed=config["text"]["seed"])


@pytest.mark.parametrize("given, K", [([], 3), ([20], 3), ([0, 21, 47], 1), ([3, 40], 3)])
def test_onnx_loop_equals_torch_loop(tiny_torch, given, K):
    model, enc = tiny_torch
    ort_runner = OrtRunner(TINY)
    b = ort_runner.bundle
    vals = _given(given, 5) * 0.5
    ref = sample(model, enc, "a man turns around and waves", 48, given, vals, K, 10, 3.0,
                 generator=torch.Generator().manual_seed(2))
    got = sample_with(ort_runner, "a man turns around and waves", 48, given, vals, K, 10, 3.0, noise=ref.noise)
    assert np.array_equal(got.input_ids, ref.input_ids)
    assert np.abs(got.token_features - ref.token_features).max() < 1e-4
    assert np.abs(got.features - ref.features).max() < 1e-4
    assert b.manifest["text_encoder"]["max_tokens"] == enc.max_tokens


def test_onnx_int8_loop_runs():
    r = sample_with(OrtRunner(TINY, int8=True), "a person walks forward", 24, [10],
                    _given([10]), 3, 4, 3.0, generator=torch.Generator().manual_seed(0))
    assert np.isfinite(r.features).all() and r.n_stages == 3
