"""pmg.motion: HumanML3D features, the 267 layout, keyframe encoding.

The golden tests use clip 012314 of HumanML3D (features and joints), read from the
project's shared folder (shared_folder.py says where); they skip when it is absent.
"""


import numpy as np
import pytest

from pmg import motion as M
from shared_folder import SHARED

GOLDEN = SHARED / "data" / "humanml3d" / "HumanML3D"
GOLDEN_FEATS = GOLDEN / "new_joint_vecs" / "012314.npy"
GOLDEN_JOINTS = GOLDEN / "new_joints" / "012314.npy"

needs_golden = pytest.mark.skipif(
    not (GOLDEN_FEATS.is_file() and GOLDEN_JOINTS.is_file()),
    reason=f"golden clip 012314 not found under {GOLDEN} (the shared data folder is absent)",
)


@pytest.fixture(scope="module")
def golden():
    return np.load(GOLDEN_FEATS), np.load(GOLDEN_JOINTS)


def golden_joints_171(f, j):
    """The 171 joint frames HumanML3D processed: new_joints holds 170; the 171st follows
    from the last feature row's local velocities (p[170] - p[169] rotated by the facing
    of frame 169, whose yaw is the integrated phi)."""
    phi = M.hml_to_pmg(f)[:, 0].astype(np.float64)
    d = f[169, 193:259].astype(np.float64).reshape(22, 3) @ M.rot_y(phi[169])
    return np.concatenate([j, (j[169] + d)[None].astype(np.float32)], axis=0)


def group_errors(a, b):
    return {k: float(np.abs(a[:, s] - b[:, s]).max()) for k, s in M.HML_GROUPS.items()}


def random_pose(rng, j_src):
    """A world pose: a golden-like pose turned about Y and moved on the floor plane."""
    pose = j_src.astype(np.float64)
    pose = pose @ M.rot_y(rng.uniform(-np.pi, np.pi)) + np.array([rng.uniform(-5, 5), 0.0, rng.uniform(-5, 5)])
    return pose


# --------------------------------------------------------------------------- constants


def test_constants():
    assert len(M.JOINT_NAMES) == 22
    assert M.HML_DIM == 263 and M.PMG_DIM == 267
    assert M.GIVEN_DIMS.tolist() == list(range(0, 4)) + list(range(8, 71)) + list(range(263, 267))
    m = M.given_mask()
    assert m.dtype == bool and m.shape == (267,) and m.sum() == 71
    assert M.FACE_JOINTS == (2, 1, 17, 16) and M.FOOT_CONTACT_JOINTS == (7, 10, 8, 11)
    assert M.REFERENCE_OFFSETS.shape == (22, 3)
    # every joint but the root has exactly one parent, reachable through the chains
    assert M.PARENTS[0] == -1 and all(0 <= M.PARENTS[j] < j for j in range(1, 22))
    assert sorted(M.MIRROR_PERMUTATION) == list(range(22))
    for a, b in M.MIRROR_PAIRS:
        assert M.JOINT_NAMES[a].replace("left", "right") == M.JOINT_NAMES[b]


@needs_golden
def test_reference_offsets_match_golden(golden):
    _, j = golden
    lens = M.bone_lengths(j)  # [170, 22]
    err = np.abs(lens - M.REFERENCE_BONE_LENGTHS).max()
    print(f"bone lengths of 012314 vs REFERENCE_BONE_LENGTHS: max abs {err:.2e} m")
    assert err < 3e-6
    np.testing.assert_allclose(np.linalg.norm(M.REFERENCE_OFFSETS, axis=-1), M.REFERENCE_BONE_LENGTHS, atol=1e-7)


# --------------------------------------------------------------------------- golden clip


@needs_golden
def test_golden_features_to_joints(golden):
    f, j = golden
    rec = M.hml_to_joints(f)
    assert rec.shape == (170, 22, 3) and rec.dtype == np.float32
    err = float(np.abs(rec - j).max())
    print(f"hml_to_joints(new_joint_vecs/012314) vs new_joints/012314: max abs {err:.2e}")
    assert err < 1e-5


@needs_golden
def test_golden_joints_to_features_full(golden):
    """With the 171 frames HumanML3D saw, every one of the 170 feature rows comes back."""
    f, j = golden
    out = M.joints_to_hml(golden_joints_171(f, j))
    assert out.shape == (170, 263) and out.dtype == np.float32
    errs = group_errors(out, f)
    print("joints_to_hml(171 frames) vs new_joint_vecs/012314, max abs per group:",
          {k: f"{v:.2e}" for k, v in errs.items()})
    assert max(errs.values()) < 1e-4
    assert errs["foot_contact"] == 0.0


@needs_golden
def test_golden_joints_to_features_170(golden):
    """From new_joints alone (170 frames -> 169 rows). The facing is smoothed with a
    gaussian of sigma 20 frames and the 171st frame is unknown here, so only the rows far
    enough from the end reproduce to float precision; the last ~60 drift (see docs)."""
    f, j = golden
    out = M.joints_to_hml(j)
    assert out.shape == (169, 263)
    ref = f[:169]
    per_row = np.abs(out - ref).max(axis=1)
    errs = group_errors(out, ref)
    print("joints_to_hml(170 frames) vs new_joint_vecs[:169], max abs per group:", {k: f"{v:.2e}" for k, v in errs.items()})
    print(f"rows 0..99: {per_row[:100].max():.2e}; rows 0..129: {per_row[:130].max():.2e}; all: {per_row.max():.2e}")
    assert per_row[:100].max() < 2e-5
    assert per_row[:130].max() < 1e-3
    assert per_row.max() < 2e-2
    assert errs["foot_contact"] == 0.0 and errs["root_y"] < 1e-5


@needs_golden
def test_golden_foot_contact_threshold(golden):
    f, j = golden
    jj = golden_joints_171(f, j)
    mismatches = {t: int((M.joints_to_hml(jj, feet_threshold=t)[:, 259:] != f[:, 259:]).sum()) for t in (0.001, 0.002, 0.003)}
    print("foot-contact mismatches by threshold:", mismatches)
    assert mismatches[0.002] == 0
    assert mismatches[0.001] > 0 and mismatches[0.003] > 0


@needs_golden
def test_features_invariant_to_world_placement_and_scale(golden):
    """joints_to_hml canonicalizes: turning, moving, lifting or scaling the input clip
    (the retarget undoes a uniform scale) gives the same features."""
    _, j = golden
    base = M.joints_to_hml(j[:60])
    moved = j[:60].astype(np.float64) @ M.rot_y(1.1) + np.array([3.0, 0.4, -2.0])
    np.testing.assert_allclose(M.joints_to_hml(moved), base, atol=2e-5)
    scaled = j[:60].astype(np.float64) * 1.2
    np.testing.assert_allclose(M.joints_to_hml(scaled), base, atol=2e-5)


@needs_golden
def test_contact_heights_from_golden(golden):
    f, j = golden
    fit = M.fit_contact_height(j[:, list(M.FOOT_CONTACT_JOINTS), 1], f[:, 259:])
    print("contact heights fitted on 012314:", fit, "default:", M.DEFAULT_CONTACT_HEIGHT)
    assert np.abs(fit - np.array(M.DEFAULT_CONTACT_HEIGHT)).max() <= 0.01


# --------------------------------------------------------------------------- 263 <-> 267


def _random_feats(rng, t=50):
    f = rng.normal(size=(t, 263)).astype(np.float32)
    f[:, 0] *= 0.05
    f[:, 1:3] *= 0.05
    f[:, 3] = 0.9 + 0.05 * f[:, 3]
    return f


def test_hml_pmg_round_trip():
    rng = np.random.default_rng(0)
    f = _random_feats(rng)
    p = M.hml_to_pmg(f)
    assert p.shape == (50, 267) and p.dtype == np.float32
    np.testing.assert_array_equal(M.pmg_to_hml(p), f)
    assert p[0, 0] == 0 and p[0, 1] == 0 and p[0, 3] == 0  # starts at the origin, phi 0
    np.testing.assert_allclose(p[:, 2], f[:, 3])  # root y
    np.testing.assert_allclose(np.diff(p[:, 0]), 2 * f[:-1, 0], atol=1e-6)  # phi = 2 * cumulative half-yaw
    np.testing.assert_allclose(M.pmg_to_joints(p), M.hml_to_joints(f), atol=1e-5)


@needs_golden
def test_pmg_joints_equal_hml_joints_golden(golden):
    f, j = golden
    p = M.hml_to_pmg(f)
    err = float(np.abs(M.pmg_to_joints(p) - M.hml_to_joints(f)).max())
    assert err < 1e-5
    assert float(np.abs(M.pmg_to_joints(p) - j).max()) < 1e-5


def test_pmg_to_joints_uses_absolute_root():
    """Changing the velocity dims must not move pmg_to_joints output (no integration),
    while changing phi or root must."""
    rng = np.random.default_rng(1)
    p = M.hml_to_pmg(_random_feats(rng, 20))
    base = M.pmg_to_joints(p)
    q = p.copy()
    q[:, 4:7] += 1.0
    np.testing.assert_array_equal(M.pmg_to_joints(q), base)
    q = p.copy()
    q[:, 0] += 0.5
    assert np.abs(M.pmg_to_joints(q) - base).max() > 0.05
    q = p.copy()
    q[:, 1] += 0.3
    np.testing.assert_allclose(M.pmg_to_joints(q)[..., 0], base[..., 0] + 0.3, atol=1e-6)


def test_mask_given():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(3, 5, 267)).astype(np.float32)
    y = M.mask_given(x)
    assert y.shape == x.shape and y is not x
    keep = M.given_mask()
    np.testing.assert_array_equal(y[..., keep], x[..., keep])
    assert np.all(y[..., ~keep] == 0)
    assert np.all(x[..., ~keep] != 0)  # input untouched
    with pytest.raises(ValueError):
        M.mask_given(np.zeros((2, 263)))


# --------------------------------------------------------------------------- mirroring


def test_mirror_joints():
    rng = np.random.default_rng(3)
    j = rng.normal(size=(4, 22, 3)).astype(np.float32)
    m = M.mirror_joints(j)
    np.testing.assert_array_equal(M.mirror_joints(m), j)
    np.testing.assert_array_equal(m[:, 7], j[:, 8] * np.array([-1, 1, 1], np.float32))
    np.testing.assert_array_equal(m[:, 0], j[:, 0] * np.array([-1, 1, 1], np.float32))


def test_mirror_keeps_facing_mirrored():
    """A pose facing +Z still faces +Z when mirrored; one turned by a faces -a."""
    from pmg.data import synth_clip

    j, _ = synth_clip("stand", 2, np.random.default_rng(0))
    yaw = float(M.facing_yaw(j[0]))
    assert abs(float(M.facing_yaw(M.mirror_joints(j[0]))) + yaw) < 1e-5


# --------------------------------------------------------------------------- keyframes


def test_canonical_transform_identity_when_empty():
    t = M.canonical_transform([])
    assert t == M.CanonicalTransform()
    p = np.random.default_rng(4).normal(size=(22, 3)).astype(np.float32)
    np.testing.assert_array_equal(t.apply(p), p)
    np.testing.assert_array_equal(t.invert(p), p)
    tr, frames, vals = M.encode_keyframes([], np.zeros(267), np.ones(267))
    assert tr == M.CanonicalTransform() and frames == [] and vals.shape == (0, 267) and vals.dtype == np.float32


@needs_golden
def test_canonical_transform_from_earliest_keyframe(golden):
    _, j = golden
    rng = np.random.default_rng(5)
    a, b = random_pose(rng, j[40]), random_pose(rng, j[90])
    t = M.canonical_transform([a, b])
    ca = t.apply(a)
    assert abs(ca[0, 0]) < 1e-5 and abs(ca[0, 2]) < 1e-5  # root XZ at the origin
    np.testing.assert_allclose(ca[:, 1], a[:, 1], atol=1e-6)  # Y never shifted
    f = M.facing_direction(ca)
    np.testing.assert_allclose(f, [0, 0, 1], atol=1e-6)  # faces +Z
    np.testing.assert_allclose(t.invert(ca), a, atol=1e-5)
    assert M.canonical_transform([b, a]) != t  # the first entry decides


@needs_golden
def test_encode_keyframes_round_trip(golden):
    """encode -> de-normalize -> pmg_to_joints -> invert gives the world poses back."""
    f, j = golden
    rng = np.random.default_rng(6)
    mean = rng.normal(size=267).astype(np.float32)
    std = rng.uniform(0.2, 2.0, size=267).astype(np.float32)
    poses = {int(fr): random_pose(rng, j[fr]) for fr in (120, 7, 55)}
    tr, frames, vals = M.encode_keyframes(list(poses.items()), mean, std)
    assert frames == [7, 55, 120] and vals.shape == (3, 267) and vals.dtype == np.float32
    assert np.all(vals[:, ~M.given_mask()] == 0)
    assert tr == M.canonical_transform([poses[7]])
    raw = vals.astype(np.float64) * std + mean
    back = tr.invert(M.pmg_to_joints(raw))
    err = max(float(np.abs(back[i] - poses[fr]).max()) for i, fr in enumerate(frames))
    print(f"keyframe encode round trip: max abs {err:.2e} m")
    assert err < 1e-5
    # the earliest keyframe is at the canonical origin facing +Z: phi 0, root x = z = 0
    raw0 = M.keyframe_raw267(tr.apply(poses[7]))
    assert abs(raw0[0]) < 1e-6 and abs(raw0[1]) < 1e-5 and abs(raw0[3]) < 1e-5


@needs_golden
def test_keyframe_encoding_matches_training_features(golden):
    """A keyframe built from a frame's joints and hml_to_pmg of the features agree on the
    root exactly and on the reconstructed joints; phi and ric agree at frame 0, where the
    dataset's facing is the instantaneous one. Elsewhere the dataset's facing is HumanML3D's
    smoothed one, so phi differs by a yaw offset that ric compensates (docs/motion.md)."""
    f, j = golden
    p = M.hml_to_pmg(f)
    joints = M.pmg_to_joints(p)
    dphi = []
    for t in range(0, 170, 13):
        kf = M.keyframe_raw267(joints[t])
        np.testing.assert_allclose(kf[1:4], p[t, 1:4], atol=1e-6)
        np.testing.assert_allclose(M.pmg_to_joints(kf[None])[0], joints[t], atol=1e-5)
        d = (kf[0] - p[t, 0] + np.pi) % (2 * np.pi) - np.pi
        dphi.append(abs(d))
        ric_train_turned = p[t, 8:71].reshape(21, 3).astype(np.float64) @ M.rot_y(p[t, 0] - kf[0])
        np.testing.assert_allclose(kf[8:71].reshape(21, 3), ric_train_turned, atol=1e-5)
        if t == 0:
            assert abs(d) < 1e-5
            np.testing.assert_allclose(kf[8:71], p[0, 8:71], atol=1e-5)
            np.testing.assert_array_equal(kf[263:267], (joints[0, [7, 10, 8, 11], 1] < np.array(M.DEFAULT_CONTACT_HEIGHT)).astype(np.float32))
    print(f"|phi_keyframe - phi_dataset| over sampled frames of 012314: max {max(dphi):.3f} rad")


def test_keyframe_contacts_from_heights():
    from pmg.data import synth_clip

    j, _ = synth_clip("stand", 2, np.random.default_rng(0))
    pose = j[0].astype(np.float64)
    pose[:, 1] -= pose[:, 1].min()
    kf = M.keyframe_raw267(pose, (0.12, 0.05, 0.12, 0.05))
    assert kf[263:267].tolist() == [1, 1, 1, 1]
    pose[[8, 11], 1] += 0.3  # lift the right foot
    kf = M.keyframe_raw267(pose, (0.12, 0.05, 0.12, 0.05))
    assert kf[263:267].tolist() == [1, 1, 0, 0]
    assert np.all(kf[4:8] == 0) and np.all(kf[71:263] == 0)


def test_encode_keyframes_errors():
    pose = np.zeros((22, 3))
    pose[1] = (0.1, 0.9, 0)
    pose[2] = (-0.1, 0.9, 0)
    pose[16] = (0.2, 1.4, 0)
    pose[17] = (-0.2, 1.4, 0)
    with pytest.raises(ValueError, match="duplicate"):
        M.encode_keyframes([(3, pose), (3, pose)], np.zeros(267), np.ones(267))
    with pytest.raises(ValueError):
        M.encode_keyframes([(0, np.zeros((21, 3)))], np.zeros(267), np.ones(267))
    with pytest.raises(ValueError, match="facing"):
        M.encode_keyframes([(0, np.zeros((22, 3)))], np.zeros(267), np.ones(267))
    with pytest.raises(ValueError):
        M.encode_keyframes([(0, pose)], np.zeros(263), np.ones(263))


def test_interpolate_smooth_is_a_hermite_spline_through_the_values():
    """pmg.motion.interpolate_smooth: scipy's cubic Hermite spline with the tangents of its
    rule (the slope from the frame before to the one after; the one segment's at the
    ends), held beyond the first and the last frame; through every value; with two
    frames the line of interpolate_held."""
    from scipy.interpolate import CubicHermiteSpline

    rng = np.random.default_rng(3)
    f = np.array([4.0, 11.0, 30.0, 37.0, 60.0])
    v = rng.normal(size=(5, 22, 3))
    got = M.interpolate_smooth(70, f, v)
    flat = v.reshape(5, -1)
    m = np.empty_like(flat)
    m[1:-1] = (flat[2:] - flat[:-2]) / (f[2:] - f[:-2])[:, None]
    m[0], m[-1] = (flat[1] - flat[0]) / (f[1] - f[0]), (flat[-1] - flat[-2]) / (f[-1] - f[-2])
    t = np.arange(70.0)
    inside = (t >= f[0]) & (t <= f[-1])
    want = CubicHermiteSpline(f, flat, m, axis=0)(t[inside]).reshape(-1, 22, 3)
    np.testing.assert_allclose(got[inside], want, atol=1e-12)
    np.testing.assert_array_equal(got[: int(f[0])], np.broadcast_to(v[0], (int(f[0]), 22, 3)))
    np.testing.assert_array_equal(got[int(f[-1]):], np.broadcast_to(v[-1], (70 - int(f[-1]), 22, 3)))
    for k, fr in enumerate(f.astype(int)):
        np.testing.assert_allclose(got[fr], v[k], atol=1e-12)
    two = M.interpolate_smooth(70, f[[0, 3]], v[[0, 3]])
    np.testing.assert_allclose(two, M.interpolate_held(70, f[[0, 3]], v[[0, 3]]), atol=1e-12)
