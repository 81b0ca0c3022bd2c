"""pmg.data: loading, cropping, sub-segments, collate, mean/std, bad data, synthetic data."""

import filecmp
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from pmg import data as D
from pmg import motion as M


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    D.write_synthetic_dataset(root, n_clips=12, seed=3, min_frames=48, max_frames=120)
    return root


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _mini(tmp_path, feats_by_id, captions_by_id, split=("train",)):
    """A hand-made dataset: the given features and caption lines, ids in every split."""
    root = tmp_path / "mini"
    (root / "new_joint_vecs").mkdir(parents=True)
    (root / "texts").mkdir()
    for cid, f in feats_by_id.items():
        np.save(root / "new_joint_vecs" / f"{cid}.npy", f)
    for cid, lines in captions_by_id.items():
        (root / "texts" / f"{cid}.txt").write_text("".join(ln + "\n" for ln in lines))
    for s in split:
        (root / f"{s}.txt").write_text("".join(f"{c}\n" for c in feats_by_id))
    return root


def _feats(n, seed=0):
    j, _ = D.synth_clip("walk", n, np.random.default_rng(seed))
    return M.joints_to_hml(j)


MEAN0, STD1 = np.zeros(267, np.float32), np.ones(267, np.float32)


# --------------------------------------------------------------------------- loading


def test_layout_and_items(synth):
    for sub in ("new_joint_vecs", "new_joints", "texts"):
        assert len(list((synth / sub).iterdir())) == 12
    splits = {s: D.read_split(synth, s) for s in ("train", "val", "test")}
    assert sum(len(v) for v in splits.values()) == 12 and all(splits.values())
    assert not set(splits["train"]) & set(splits["val"]) and not set(splits["train"]) & set(splits["test"])
    mean, std = D.load_mean_std(synth)
    ds = D.MotionDataset(synth, "train", mean, std, train=True, seed=0)
    assert len(ds) == len(splits["train"])
    item = ds[0]
    assert set(item) == {"motion", "given", "length", "text", "name"}
    assert item["motion"].dtype == torch.float32 and item["motion"].shape == (item["length"], 267)
    # "given": each frame as the keyframe encoder makes it; only the 71 given dims set,
    # and they decode to the same joints as the full features do.
    g = item["given"].numpy()
    assert g.shape == (item["length"], 267)
    assert np.all(g[:, ~M.given_mask()] == 0)
    raw = item["motion"].numpy() * std + mean
    graw = g * std + mean
    np.testing.assert_allclose(M.pmg_to_joints(graw), M.pmg_to_joints(raw), atol=1e-4)
    assert item["length"] % 4 == 0 and 40 <= item["length"] <= 196
    caps = [c.text for c in D.read_captions(synth / "texts" / f"{item['name']}.txt")]
    assert item["text"] in caps


def test_val_items_are_deterministic_prefix_crops(synth):
    mean, std = D.load_mean_std(synth)
    ds = D.MotionDataset(synth, "val", mean, std, train=False, seed=1)
    for i in range(len(ds)):
        a, b = ds[i], ds[i]
        assert a["length"] == b["length"] and a["text"] == b["text"]
        torch.testing.assert_close(a["motion"], b["motion"])
        raw = ds.raw267(i)
        np.testing.assert_allclose(a["motion"].numpy() * std + mean, raw[: a["length"]], atol=1e-4)  # start 0
        assert a["length"] in (D.crop_length(len(raw), "single"), D.crop_length(len(raw), "double"))


def test_train_crops_vary_and_follow_coin(synth):
    mean, std = D.load_mean_std(synth)
    ds = D.MotionDataset(synth, "train", mean, std, train=True, seed=0)
    raw = ds.raw267(0)
    n = len(raw)
    lengths, starts = set(), set()
    for _ in range(60):
        it = ds[0]
        m = it["length"]
        lengths.add(m)
        x = it["motion"].numpy() * std + mean
        # locate the crop in the whole sample (the 267 conversion happened before it)
        offs = [s for s in range(n - m + 1) if np.allclose(raw[s:s + m], x, atol=1e-4)]
        assert offs, "crop is not a window of the whole sample's 267 features"
        starts.add(offs[0])
    assert lengths == {D.crop_length(n, "single"), D.crop_length(n, "double")}
    assert len(starts) > 3


def test_global_rng_mode_follows_numpy_seed(synth):
    mean, std = D.load_mean_std(synth)
    ds = D.MotionDataset(synth, "train", mean, std, train=True)  # seed None: numpy's global RNG
    np.random.seed(123)
    a = ds[1]
    np.random.seed(123)
    b = ds[1]
    torch.testing.assert_close(a["motion"], b["motion"])
    assert a["text"] == b["text"]


def test_crop_length():
    assert D.crop_length(150, "single") == 148 and D.crop_length(150, "double") == 144
    assert D.crop_length(199, "single") == 196 and D.crop_length(199, "double") == 192
    assert D.crop_length(40, "double") == 36
    assert D.crop_length(250, "single", max_frames=196) == 196
    with pytest.raises(ValueError):
        D.crop_length(100, "triple")


def test_sub_segments_and_length_filter(tmp_path):
    f = _feats(150)
    short = _feats(30, seed=1)
    root = _mini(
        tmp_path,
        {"000001": f, "000002": short},
        {
            "000001": [
                "a person walks#a/DET person/NOUN walk/VERB#0.0#0.0",
                "the person takes steps#the/DET person/NOUN take/VERB step/NOUN#1.0#4.0",  # frames 20:80
                "too short#too/ADV short/ADJ#0.5#1.5",  # 20 frames: dropped
                "someone walks#someone/PRON walk/VERB#nan#nan",  # nan = whole clip
            ],
            "000002": ["short clip#short/ADJ clip/NOUN#0.0#0.0"],
        },
    )
    samples, clips, counts = D.build_samples(root, "train")
    by_name = {s.name: s for s in samples}
    assert set(by_name) == {"000001", "000001_1"}
    assert by_name["000001"].captions == ["a person walks", "someone walks"]
    seg = by_name["000001_1"]
    assert (seg.start, seg.end) == (20, 80) and seg.captions == ["the person takes steps"]
    assert counts["clips_skipped_length"] == 1 and counts["segments_skipped_length"] == 1
    raw = D.sample_raw267(seg, clips)
    np.testing.assert_array_equal(raw, M.hml_to_pmg(f[20:80]))  # converted on the segment itself
    assert raw[0, 0] == 0 and raw[0, 1] == 0 and raw[0, 3] == 0
    ds = D.MotionDataset(root, "train", MEAN0, STD1, train=False)
    assert len(ds) == 2
    names = {ds[i]["name"] for i in range(2)}
    assert names == {"000001", "000001_1"}


def test_collate(synth):
    mean, std = D.load_mean_std(synth)
    ds = D.MotionDataset(synth, "train", mean, std, train=True, seed=0)
    items = [ds[i] for i in range(4)]
    b = D.collate(items)
    L = [it["length"] for it in items]
    assert b["motion"].shape == (4, max(L), 267) and b["valid"].shape == (4, max(L))
    assert b["length"].dtype == torch.long and b["length"].tolist() == L
    assert b["text"] == [it["text"] for it in items] and b["name"] == [it["name"] for it in items]
    for i, n in enumerate(L):
        assert b["valid"][i, :n].all() and not b["valid"][i, n:].any()
        torch.testing.assert_close(b["motion"][i, :n], items[i]["motion"])
        assert torch.all(b["motion"][i, n:] == 0)
    loader = torch.utils.data.DataLoader(ds, batch_size=3, collate_fn=D.collate)
    assert next(iter(loader))["motion"].shape[0] == 3


# --------------------------------------------------------------------------- mean / std


def test_mean_std(synth, tmp_path):
    root = _copy(synth, tmp_path / "ms")
    (root / D.MEAN_FILE).unlink()
    (root / D.STD_FILE).unlink()
    mean, std = D.compute_mean_std(root, "train")
    lm, ls = D.load_mean_std(root)
    np.testing.assert_array_equal(mean, lm)
    np.testing.assert_array_equal(std, ls)
    assert mean.dtype == np.float32 and mean.shape == (267,)
    samples, clips, _ = D.build_samples(root, "train")
    frames = np.concatenate([D.sample_raw267(s, clips) for s in samples]).astype(np.float64)
    np.testing.assert_allclose(mean, frames.mean(0), rtol=1e-5, atol=1e-6)
    sd = frames.std(0)
    for g in [(0,), (1, 3), (2,), range(8, 71), range(71, 197), range(197, 263), range(263, 267)]:
        g = list(g)
        np.testing.assert_allclose(std[g], sd[g].mean(), rtol=1e-5)
    assert std[1] == std[3] and std[8] == std[70] and std[8] != std[71]
    # normalized training data is roughly standardized
    z = (frames - mean) / std
    assert abs(z.mean()) < 0.05 and 0.3 < z.std() < 3


def test_std_guard():
    x = np.random.default_rng(0).normal(size=(50, 267))
    x[:, 263:267] = 1.0  # constant group
    x[:, 0] = 2.0  # constant single dim
    mean, std = D.mean_std_of(x)
    assert np.all(std[263:267] == 1.0) and std[0] == 1.0 and np.all(std > 0)
    assert mean[0] == 2.0


# --------------------------------------------------------------------------- bad data


def _bad(tmp_path, synth, name):
    return _copy(synth, tmp_path / name)


def _first_train(root):
    return D.read_split(root, "train")[0]


@pytest.mark.parametrize(
    "case",
    ["missing_features", "nan", "wrong_dims", "empty_captions", "malformed_line", "bad_time",
     "missing_captions", "missing_split", "empty_caption_text"],
)
def test_bad_data_names_the_file(tmp_path, synth, case):
    root = _bad(tmp_path, synth, case)
    cid = _first_train(root)
    fpath = root / "new_joint_vecs" / f"{cid}.npy"
    tpath = root / "texts" / f"{cid}.txt"
    if case == "missing_features":
        fpath.unlink()
        expect = fpath
    elif case == "nan":
        f = np.load(fpath)
        f[3, 10] = np.nan
        np.save(fpath, f)
        expect = fpath
    elif case == "wrong_dims":
        np.save(fpath, np.load(fpath)[:, :251])
        expect = fpath
    elif case == "empty_captions":
        tpath.write_text("\n\n")
        expect = tpath
    elif case == "malformed_line":
        tpath.write_text("a person walks#a/DET person/NOUN walk/VERB#0.0\n")
        expect = tpath
    elif case == "bad_time":
        tpath.write_text("a person walks#a/DET#zero#0.0\n")
        expect = tpath
    elif case == "missing_captions":
        tpath.unlink()
        expect = tpath
    elif case == "missing_split":
        (root / "train.txt").unlink()
        expect = root / "train.txt"
    else:
        tpath.write_text("  #tokens#0.0#0.0\n")
        expect = tpath
    with pytest.raises(D.DatasetError) as ei:
        D.MotionDataset(root, "train", MEAN0, STD1)
    assert str(expect) in str(ei.value)
    assert isinstance(ei.value, ValueError)
    with pytest.raises(D.DatasetError, match=re.escape(str(expect))):
        D.compute_mean_std(root, "train", write=False)


def test_bad_mean_std_file(tmp_path, synth):
    root = _bad(tmp_path, synth, "ms_bad")
    np.save(root / D.STD_FILE, np.ones(263, np.float32))
    with pytest.raises(D.DatasetError, match="pmg_std.npy"):
        D.load_mean_std(root)
    np.save(root / D.STD_FILE, np.zeros(267, np.float32))
    with pytest.raises(D.DatasetError, match="std"):
        D.load_mean_std(root)
    (root / D.MEAN_FILE).unlink()
    with pytest.raises(D.DatasetError, match="pmg_mean.npy"):
        D.load_mean_std(root)


# --------------------------------------------------------------------------- synthetic data


def test_synthetic_deterministic(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    D.write_synthetic_dataset(a, n_clips=5, seed=7, max_frames=80)
    D.write_synthetic_dataset(b, n_clips=5, seed=7, max_frames=80)
    D.write_synthetic_dataset(c, n_clips=5, seed=8, max_frames=80)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) >= 5 * 3 + 6
    for rel in files:
        assert filecmp.cmp(a / rel, b / rel, shallow=False), rel
    assert not filecmp.cmp(a / "new_joint_vecs" / "S00000.npy", c / "new_joint_vecs" / "S00000.npy", shallow=False)


def test_synthetic_content(synth):
    for p in sorted((synth / "new_joint_vecs").iterdir()):
        f = np.load(p)
        j = np.load(synth / "new_joints" / p.name)
        assert f.dtype == np.float32 and f.shape[1] == 263 and 48 <= len(f) <= 120
        np.testing.assert_allclose(j, M.hml_to_joints(f), atol=1e-6)
        assert abs(float(j[..., 1].min())) < 1e-4  # on the floor
        np.testing.assert_allclose(M.bone_lengths(j[0]), M.REFERENCE_BONE_LENGTHS, atol=1e-5)
        lines = (synth / "texts" / f"{p.stem}.txt").read_text().splitlines()
        assert len(lines) == 3 and all(ln.endswith("#0.0#0.0") for ln in lines)
    # motions match their captions: walkers travel, standers do not
    for p in sorted((synth / "texts").iterdir()):
        cap = p.read_text().split("#")[0]
        f = np.load(synth / "new_joint_vecs" / f"{p.stem}.npy")
        dist = float(np.linalg.norm(M.hml_to_pmg(f)[-1, [1, 3]]))
        if cap.startswith(("a person walks forward", "a person runs")):
            assert dist > 0.8, (cap, dist)
        if cap.startswith(("a person stands", "a person raises", "a person waves", "a person squats", "a person jumps")):
            assert dist < 0.1, (cap, dist)


def test_synth_main(tmp_path, capsys):
    root = tmp_path / "cli"
    assert D.synth_main([str(root), "--clips", "3", "--seed", "1", "--max-frames", "60"]) == 0
    assert (root / "pmg_mean.npy").is_file() and len(D.read_split(root, "train")) == 1
    assert '"clips": 3' in capsys.readouterr().out
    with pytest.raises(SystemExit):
        D.synth_main([str(tmp_path / "x"), "--clips", "2"])
