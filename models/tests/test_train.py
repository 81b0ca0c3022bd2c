import json
import math

import numpy as np
import pytest
import torch

from pmg import data as D
from pmg.config import Config, configs_dir, load_config
from pmg.model import load_checkpoint
from pmg.motion import given_mask
from pmg.train import TextFeatures, Trainer, main, train
from train_support import data_dir, one_thread, read_log, tiny_cfg  # noqa: F401 (fixtures)

pdata = pytest.importorskip("pmg.data")


def test_train_loss_down_with_ema_and_pseudo_frames(data_dir, tmp_path):
    run = tmp_path / "run"
    main(["--config", str(configs_dir() / "tiny.toml"), "--data", str(data_dir), "--out", str(run),
          "--steps", "40", "--device", "cpu", "--quiet"])
    log = read_log(run)
    assert [r["step"] for r in log] == list(range(1, 41))
    assert all(math.isfinite(r["loss"]) for r in log)
    # per-batch losses are too noisy (random t, k, given frames) to compare a few of them:
    # compare the loss on fixed inputs before and after training
    init = fixed_inputs_loss(data_dir, _fresh_model())
    trained = fixed_inputs_loss(data_dir, load_checkpoint(run / "checkpoint.pt", weights="model")[1])
    ema = fixed_inputs_loss(data_dir, load_checkpoint(run / "checkpoint.pt")[1])
    assert trained < 0.8 * init and ema < init, (init, trained, ema)
    end = log[-1]
    assert end["ema_updates"] == 4 and end["ema_copies"] == 1  # steps 10 (copy), 20, 30, 40
    assert end["pseudo_rows"] > 0 and end["pseudo_steps"] > 0
    assert all(r["pseudo"] == 0 for r in log[:10])  # pseudo_start = 10
    config, model = load_checkpoint(run / "checkpoint.pt")
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ck["step"] == 40 and config["model"]["text_dim"] == 32 and len(ck["normalization"]["mean"]) == 267
    assert not model.training
    for k, v in model.state_dict().items():
        assert torch.equal(v, ck["ema"][k])
    assert any(not torch.equal(ck["ema"][k], ck["model"][k]) for k in ck["model"])
    # an existing run is never overwritten
    with pytest.raises(SystemExit):
        main(["--config", str(configs_dir() / "tiny.toml"), "--data", str(data_dir), "--out", str(run), "--quiet"])


def _fresh_model():
    from pmg.model import PMGModel

    cfg = tiny_cfg()
    cfg.model.text_dim = 32
    torch.manual_seed(5)
    return PMGModel(cfg.model)


def fixed_inputs_loss(data_dir, model, reps=3):
    """x0 loss of `model` (eval) on every train clip (uncropped), 3 fixed draws of t, k, frames."""
    from pmg.diffusion import x0_loss

    mean, std = pdata.load_mean_std(data_dir)
    ds = pdata.MotionDataset(data_dir, "train", mean, std, train=False)
    batch = pdata.collate([ds[i] for i in range(len(ds))])
    tr = _trainer(tau=0.0, text_dropout=0.0)
    model.eval()
    total = 0.0
    for _ in range(reps):
        inp = tr.prepare(batch)
        with torch.no_grad():
            p = model(*(inp[k] for k in ("x", "x_pos", "x_valid", "t", "cond", "cond_pos", "cond_kind", "text", "text_valid")))
        total += float(x0_loss(p, inp["target"], inp["x_valid"]))
    return total / reps


def test_resume_is_exact(data_dir, tmp_path):
    kw = dict(pseudo_start=2, ema_start=4, ema_every=2, ckpt_every=100, log_every=1)
    a, b = tmp_path / "a", tmp_path / "b"
    train(tiny_cfg(**kw), data_dir, a, steps=14, device="cpu", quiet=True)
    train(tiny_cfg(**kw), data_dir, b, steps=7, device="cpu", quiet=True)
    train(None, data_dir, b, steps=14, device="cpu", resume=True, quiet=True)
    ca = torch.load(a / "checkpoint.pt", weights_only=False)
    cb = torch.load(b / "checkpoint.pt", weights_only=False)
    assert ca["step"] == cb["step"] == 14
    for key in ("model", "ema"):
        for k in ca[key]:
            assert torch.equal(ca[key][k], cb[key][k]), (key, k)
    oa, ob = ca["optimizer"]["state"], cb["optimizer"]["state"]
    for i in oa:
        for k in oa[i]:
            assert torch.equal(torch.as_tensor(oa[i][k]), torch.as_tensor(ob[i][k]))
    assert ca["counters"] == cb["counters"] and ca["counters"]["pseudo_rows"] > 0
    la, lb = read_log(a), read_log(b)
    assert [r["loss"] for r in la] == [r["loss"] for r in lb]


def _trainer(**train_kw):
    from pmg.text import load_text_encoder

    cfg = tiny_cfg(**train_kw)
    enc = load_text_encoder("tiny-random")
    cfg.model.text_dim = enc.dim
    torch.manual_seed(0)
    from pmg.model import PMGModel

    return Trainer(cfg, PMGModel(cfg.model), TextFeatures(enc, "cpu"), "cpu")


def _batch(B=6, T=30):
    g = torch.Generator().manual_seed(3)
    lengths = torch.randint(12, T + 1, (B,), generator=g)
    motion = torch.randn(B, T, 267, generator=g) * (torch.arange(T)[None, :, None] < lengths[:, None, None])
    return {"motion": motion, "length": lengths, "text": ["a person walks forward"] * B}


def test_prepare_no_given_rows_use_the_kind3_slot():
    tr = _trainer(zeta=1.0, tau=0.0)
    b = _batch()
    inp = tr.prepare(b)
    assert (inp["cond_kind"][:, 0] == 3).all() and (inp["cond_kind"][:, 1:] == 0).all()
    # every real frame is a target, in order
    assert inp["x_valid"].sum(1).tolist() == b["length"].tolist()
    for i, n in enumerate(b["length"].tolist()):
        assert inp["x_pos"][i, :n].tolist() == list(range(n))
        assert torch.equal(inp["target"][i, :n], b["motion"][i, :n])
    assert inp["n_no_given"] == 6


def test_prepare_given_frames_masked_and_pseudo_frames_replace_earlier_stages():
    tr = _trainer(zeta=0.0, tau=1.0, pseudo_start=0)
    b = _batch(B=16)
    inp = tr.prepare(b)
    kind, pos = inp["cond_kind"], inp["cond_pos"]
    assert ((kind == 1).sum(1) >= 1).all() and ((kind == 1).sum(1) <= 2).all()
    gm = torch.as_tensor(given_mask())
    for i in range(16):
        for j in range(kind.shape[1]):
            f = b["motion"][i, pos[i, j]]
            if kind[i, j] == 1:  # masked given frame
                assert torch.equal(inp["cond"][i, j], f * gm)
            elif kind[i, j] == 2:  # EMA prediction, not the ground truth
                assert not torch.allclose(inp["cond"][i, j], f)
        # targets and conditions never overlap
        tp = set(inp["x_pos"][i][inp["x_valid"][i]].tolist())
        cp = set(pos[i][kind[i] > 0].tolist())
        assert tp and not tp & cp
    assert inp["n_pseudo"] == int(((kind == 2).sum(1) > 0).sum()) > 0


def test_canonicalize_puts_the_first_given_frame_at_the_origin_facing_z():
    """The training transform is the service's keyframe transform: after it, the
    earliest given frame has yaw 0 and root XZ 0, the joints of every frame are moved
    rigidly (distances between frames kept), and a row without a given frame is
    anchored on its frame 0 the same way."""
    from pmg import motion as M
    from pmg.train import canonicalize_to_first_given

    rng = np.random.default_rng(0)
    T = 30
    clip, _ = D.synth_clip(sorted(D.SYNTH_MOTIONS)[0], T, rng)
    raw = M.hml_to_pmg(M.joints_to_hml(clip))[:T]
    mean = raw.mean(0)
    std = raw.std(0) + 0.1
    keyraw = M.keyframe_raw267(M.pmg_to_joints(raw))
    norm = torch.tensor((raw - mean) / std, dtype=torch.float32)[None].repeat(2, 1, 1)
    gnorm = torch.tensor(M.mask_given((keyraw - mean) / std), dtype=torch.float32)[None].repeat(2, 1, 1)
    given = torch.zeros(2, T, dtype=torch.bool)
    given[0, [7, 20]] = True  # row 1: no given frame
    m2, g2 = canonicalize_to_first_given(norm, gnorm, given, torch.tensor(mean), torch.tensor(std))
    out = m2[0].numpy() * std + mean
    gout = g2[0].numpy() * std + mean
    assert abs(gout[7, 0]) < 1e-5 and abs(gout[7, 1]) < 1e-5 and abs(gout[7, 3]) < 1e-5
    j_before, j_after = M.pmg_to_joints(raw), M.pmg_to_joints(out)
    # a rigid motion of the whole clip: pairwise distances between frames' roots kept
    d0 = np.linalg.norm(j_before[:, 0] - j_before[7, 0], axis=-1)
    d1 = np.linalg.norm(j_after[:, 0] - j_after[7, 0], axis=-1)
    np.testing.assert_allclose(d0, d1, atol=1e-4)
    np.testing.assert_allclose(M.pmg_to_joints(gout[[7, 20]]), j_after[[7, 20]], atol=1e-4)
    assert np.abs(j_after[7, 0, [0, 2]]).max() < 1e-4
    out1 = m2[1].numpy() * std + mean
    j1 = M.pmg_to_joints(out1)
    assert np.abs(j1[0, 0, [0, 2]]).max() < 1e-4
    assert abs(float(g2[1, 0, 0]) * std[0] + mean[0]) < 1e-5  # frame 0 faces +Z
    np.testing.assert_allclose(np.linalg.norm(j1[:, 0] - j1[0, 0], axis=-1),
                               np.linalg.norm(j_before[:, 0] - j_before[0, 0], axis=-1), atol=1e-4)


def test_foot_loss_is_trained_logged_and_set_on_a_resumed_run(data_dir, tmp_path):
    run = tmp_path / "run"
    base = ["--config", str(configs_dir() / "tiny.toml"), "--data", str(data_dir), "--out", str(run),
            "--device", "cpu", "--quiet"]
    main(base + ["--steps", "4"])
    assert all("foot_loss" not in r for r in read_log(run))
    # resumed with the loss on (the way the default model was fine-tuned)
    main(["--data", str(data_dir), "--out", str(run), "--resume", "--steps", "8", "--foot-loss", "0.5",
          "--foot-loss-max-t", "500", "--device", "cpu", "--quiet"])
    log = read_log(run)
    assert [r["step"] for r in log] == list(range(1, 9))
    assert all(math.isfinite(r["foot_loss"]) and r["foot_loss"] >= 0 for r in log[4:])
    assert any(r["foot_loss"] > 0 for r in log[4:])
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ck["config"]["train"]["foot_loss"] == 0.5 and ck["config"]["train"]["foot_loss_max_t"] == 500
    with pytest.raises(SystemExit, match=r"train.foot_loss must be >= 0, got -1.0"):
        main(["--data", str(data_dir), "--out", str(run), "--resume", "--foot-loss", "-1", "--device", "cpu", "--quiet"])
    with pytest.raises(SystemExit, match=r"train.foot_loss_max_t must lie in \[1, 1000\], got 0"):
        main(["--data", str(data_dir), "--out", str(run), "--resume", "--foot-loss-max-t", "0", "--device", "cpu",
              "--quiet"])
    # the same rules hold for a config file
    cfg = tiny_cfg().to_dict()
    cfg["train"]["foot_loss"] = -0.5
    with pytest.raises(ValueError, match="train.foot_loss must be >= 0"):
        Config.from_dict(cfg)
