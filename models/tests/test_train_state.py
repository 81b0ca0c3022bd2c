"""The compact resume state (pmg-train --state): one small file that continues a run on a
fresh machine (same data order and step count; fp16 moments, so close, not bit-exact)."""

import json
import math

import numpy as np
import pytest
import torch

from pmg import data as D
from pmg import motion as M
from pmg.config import configs_dir, load_config
from pmg.train import (
    STATE_FORMAT, STATE_MAX_BYTES, Trainer, checkpoint_from_state, compact_optimizer_state,
    expand_optimizer_state, main, train,
)
from train_support import data_dir, one_thread, read_log, tiny_cfg  # noqa: F401 (fixtures)


KW = dict(pseudo_start=2, ema_start=4, ema_every=2, ckpt_every=5, log_every=1)


def test_state_resumes_on_a_fresh_machine(data_dir, tmp_path):
    full, part, fresh = tmp_path / "full", tmp_path / "part", tmp_path / "fresh"
    state = tmp_path / "repo" / "state" / "state.pt"
    train(tiny_cfg(**KW), data_dir, full, steps=20, device="cpu", quiet=True)
    train(tiny_cfg(**KW), data_dir, part, steps=10, device="cpu", quiet=True, state=state)
    st = torch.load(state, weights_only=False)
    assert st["format"] == STATE_FORMAT and st["step"] == 10
    assert [json.loads(l)["step"] for l in st["log"]] == list(range(1, 11))
    assert state.stat().st_size < STATE_MAX_BYTES
    assert not list(state.parent.glob("*.tmp"))
    # a fresh run never overwrites an existing state
    with pytest.raises(SystemExit):
        train(tiny_cfg(**KW), data_dir, tmp_path / "other", steps=2, device="cpu", quiet=True, state=state)

    # the fresh machine: only the state file, RUN_DIR does not exist
    main(["--data", str(data_dir), "--out", str(fresh), "--resume", "--state", str(state), "--steps", "20",
          "--device", "cpu", "--quiet"])
    cf = torch.load(full / "checkpoint.pt", weights_only=False)
    cr = torch.load(fresh / "checkpoint.pt", weights_only=False)
    assert cr["step"] == 20 and cr["epoch"] == cf["epoch"] and cr["batch_in_epoch"] == cf["batch_in_epoch"]
    assert cr["counters"] == cf["counters"]  # same data order and draws (pseudo rows, EMA updates)
    assert (fresh / "config.json").is_file()
    lf, lr = read_log(full), read_log(fresh)
    assert [r["step"] for r in lr] == list(range(1, 21))
    la, lb = [r["loss"] for r in lf], [r["loss"] for r in lr]
    assert la[:10] == lb[:10]  # the history came with the state
    # after the resume: fp16 moments, so close to the uninterrupted run, not equal
    for a, b in zip(la[10:], lb[10:]):
        assert math.isfinite(b) and abs(a - b) <= 0.02 * abs(a), (a, b)
    # the weights too
    num = sum(float((cf["model"][k] - cr["model"][k]).norm() ** 2) for k in cf["model"]) ** 0.5
    den = sum(float(cf["model"][k].norm() ** 2) for k in cf["model"]) ** 0.5
    assert num / den < 1e-3, num / den
    # the state was rewritten in place (one file) at the end
    st2 = torch.load(state, weights_only=False)
    assert st2["step"] == 20 and len(st2["log"]) == 20
    assert sorted(p.name for p in state.parent.iterdir()) == ["state.pt"]


def test_resume_prefers_the_checkpoint_when_it_is_as_far(data_dir, tmp_path):
    run, state = tmp_path / "run", tmp_path / "state.pt"
    train(tiny_cfg(**KW), data_dir, run, steps=6, device="cpu", quiet=True, state=state)
    ref = tmp_path / "ref"
    train(tiny_cfg(**KW), data_dir, ref, steps=8, device="cpu", quiet=True)
    train(None, data_dir, run, steps=8, device="cpu", quiet=True, resume=True, state=state)  # exact path
    a = torch.load(ref / "checkpoint.pt", weights_only=False)
    b = torch.load(run / "checkpoint.pt", weights_only=False)
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    assert [r["loss"] for r in read_log(ref)] == [r["loss"] for r in read_log(run)]


def test_moments_round_trip():
    torch.manual_seed(0)
    # Adam-like magnitudes over many decades
    g = torch.randn(5000) * torch.logspace(-8, 0, 5000)
    sd = {"state": {0: {"step": torch.tensor(7.0), "exp_avg": g.clone(), "exp_avg_sq": g.square() * 3}},
          "param_groups": [{"lr": 1e-4, "params": [0]}]}
    c = compact_optimizer_state(sd)
    assert c["state"][0]["exp_avg"]["q"].dtype == torch.float16
    back = expand_optimizer_state(c)["state"][0]
    big = g.abs() > 1e-7  # within 2^-29 of the largest: fp16's full mantissa
    rel_m = ((back["exp_avg"] - g).abs() / g.abs())[big].max()
    v = g.square() * 3
    rel_v = ((back["exp_avg_sq"] - v).abs() / v)[big].max()
    assert rel_m < 2 ** -10 and rel_v < 2 ** -9, (rel_m, rel_v)
    assert torch.equal(back["step"], torch.tensor(7.0))


def test_state_checkpoint_round_trip_keeps_everything_but_moments(data_dir, tmp_path):
    state = tmp_path / "s.pt"
    train(tiny_cfg(**KW), data_dir, tmp_path / "r", steps=5, device="cpu", quiet=True, state=state)
    ck = torch.load(tmp_path / "r" / "checkpoint.pt", weights_only=False)
    back = checkpoint_from_state(torch.load(state, weights_only=False))
    assert set(back) == set(ck)
    for key in ("model", "ema"):
        for k in ck[key]:
            assert back[key][k].dtype == torch.float32 and torch.equal(back[key][k], ck[key][k])
    for key in ("step", "epoch", "batch_in_epoch", "counters", "config", "normalization"):
        assert back[key] == ck[key], key
    assert torch.equal(back["rng"]["train"], ck["rng"]["train"])


@pytest.mark.parametrize("d,layers,heads,ffn", [(128, 2, 4, 512), (256, 4, 8, 1024)])
def test_state_size(d, layers, heads, ffn, tmp_path):
    """Size of the state of the bandai.toml model and of a d 256, 4+4 one (MiniLM's 384-d
    text): model + EMA fp32 and two fp16 moments = 12 bytes a parameter, plus the rest."""
    from pmg.model import PMGModel

    cfg = load_config(configs_dir() / "bandai.toml")
    cfg.model.d_model, cfg.model.fsd_layers, cfg.model.tgb_layers = d, layers, layers
    cfg.model.heads, cfg.model.ffn, cfg.model.text_dim = heads, ffn, 384
    torch.manual_seed(0)
    model = PMGModel(cfg.model)

    class NoText:
        truncated = 0

    tr = Trainer(cfg, model, NoText(), "cpu")
    for p in model.parameters():  # one step's worth of optimizer state
        p.grad = torch.randn_like(p) * 1e-3
    tr.opt.step()
    from pmg.train import compact_state

    ck = {"format": "pmg-checkpoint/1", "config": cfg.to_dict(), **tr.state(), "epoch": 0, "batch_in_epoch": 0,
          "rng": tr.rng_state(), "normalization": {"mean": [0.0] * 267, "std": [1.0] * 267}, "provenance": {}}
    log = [json.dumps({"step": i, "loss": 1.0, "epoch": 0, "lr": 2e-4, "time": 1.0, "steps_per_s": 1.0})
           for i in range(0, 20000, 20)]
    path = tmp_path / "state.pt"
    torch.save(compact_state(ck, log), path)
    n = sum(p.numel() for p in model.parameters())
    size = path.stat().st_size
    print(f"d {d} {layers}+{layers}: {n} parameters, state {size / 1e6:.2f} MB")
    assert size < 12 * n + 2_000_000
    if d == 128:
        assert size < STATE_MAX_BYTES / 2


def test_given_cache_matches_the_crop_encoding(data_dir):
    """MotionDataset caches each sample's keyframe encoding: a crop's rows must equal the
    encoding of the crop itself, bit for bit (every step of it is per frame)."""
    mean, std = D.load_mean_std(data_dir)
    ds = D.MotionDataset(data_dir, "train", mean, std, train=True)
    np.random.seed(0)
    for i in range(len(ds)):
        item = ds[i]
        raw = ds.raw267(i)
        m = item["length"]
        # find the crop start from the motion itself
        x = (raw - ds.mean) / ds.std
        starts = [s for s in range(len(raw) - m + 1) if np.array_equal(x[s:s + m].astype(np.float32), item["motion"].numpy())]
        assert starts
        crop = raw[starts[0]:starts[0] + m]
        want = M.mask_given((M.keyframe_raw267(M.pmg_to_joints(crop), ds.contact_height) - ds.mean) / ds.std)
        assert np.array_equal(item["given"].numpy(), want.astype(np.float32))
