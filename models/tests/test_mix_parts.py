"""models/scripts/mix_parts_folder.py: body-part mixes of two clips, and the training
folder it writes."""

import numpy as np
import pytest

from pmg import data as pdata
from pmg import skeleton as S
from pmg.data import write_synthetic_dataset
from script_support import load_script


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    write_synthetic_dataset(root, n_clips=12, seed=3, min_frames=40, max_frames=56)
    pdata.compute_mean_std(root, "train", min_frames=24)
    return root


def _joints(root, cid):
    return np.load(root / "new_joints" / f"{cid}.npy").astype(np.float64)


def test_a_mix_has_the_body_of_one_clip_and_the_arms_of_the_other(synth):
    X = load_script("mix_parts_folder")
    ids = pdata.read_split(synth, "train")
    a, b = _joints(synth, ids[0]), _joints(synth, ids[1])
    assert np.abs(X.mix(a, a) - a).max() < 1e-5  # a clip mixed with itself is itself
    m = X.mix(a, b)
    n = min(len(a), len(b))
    assert m.shape == (n, 22, 3)
    body = [j for j in range(22) if j not in X.ARMS]
    assert np.abs(m[:, body] - a[:n, body]).max() < 1e-5
    qm, qb = S.inverse_kinematics(m), S.inverse_kinematics(b[:n])
    dots = np.abs(np.sum(qm[:, list(X.ARMS)] * qb[:, list(X.ARMS)], axis=-1))  # q and -q are one rotation
    assert dots.min() > 1 - 1e-6
    assert np.abs(m[:, X.ARMS] - a[:n, X.ARMS]).max() > 0.05  # the arms did change
    lengths = S.bone_lengths(S.skeleton_offsets(m[0]))
    assert np.allclose(lengths, S.bone_lengths(S.skeleton_offsets(a[0])), atol=1e-6)


def test_the_folder_holds_the_train_clips_and_the_mixes(synth, tmp_path):
    X = load_script("mix_parts_folder")
    out = tmp_path / "mixed"
    assert X.main(["--src", str(synth), "--out", str(out), "--mixes", "5"]) == 0
    train = pdata.read_split(synth, "train")
    ids = pdata.read_split(out, "train")
    mixes = [i for i in ids if i.startswith("mix_")]
    assert ids[:len(train)] == train and len(mixes) == 5
    for f in ("pmg_mean.npy", "pmg_std.npy"):
        assert np.array_equal(np.load(out / f), np.load(synth / f))
    assert np.array_equal(pdata.load_features(out / "new_joint_vecs" / f"{train[0]}.npy"),
                          pdata.load_features(synth / "new_joint_vecs" / f"{train[0]}.npy"))
    for m in mixes:
        f = pdata.load_features(out / "new_joint_vecs" / f"{m}.npy")
        assert np.isfinite(f).all() and len(f) >= X.MIN_FRAMES - 1
        (cap,) = pdata.read_captions(out / "texts" / f"{m}.txt")
        assert " and " in cap.text
    mean, std = pdata.load_mean_std(out)
    ds = pdata.MotionDataset(out, "train", mean, std, train=True)
    assert len(ds) >= len(ids)
