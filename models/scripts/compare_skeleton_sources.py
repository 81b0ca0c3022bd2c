"""Which source should the rigid skeleton take its bone directions from? (issue 9, item 2)

A: IK of the decoded joint positions (ric), then FK on fixed bone lengths (what
   pmg.skeleton / pmg.output do);
B: FK of the model's own 6D rotation channels (267 dims 71:197, HumanML3D's local
   rotations, chained per kinematic chain from the root's facing rotation).

Both on the reference skeleton; scored as the root-relative joint error (cm) against the
real take in its facing frame, at the frames that were not given. A check first: B on a
real take's own features gives back its ric (should be ~0), so the conventions are right.

    models/.venv/bin/python models/scripts/compare_skeleton_sources.py \
        --bundle models/bundles/default --data models/data/bandai --clips 16 --given 2
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from pmg import evaluate as E
from pmg import motion as M
from pmg import skeleton
from pmg.decode import decode_root
from pmg.sampler import OrtRunner, generate_bundle


def _matrices_from_6d(x: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] of 6D vectors (the first two columns, Gram-Schmidt)."""
    c0 = x[..., :3] / np.linalg.norm(x[..., :3], axis=-1, keepdims=True)
    c1 = x[..., 3:] - np.sum(c0 * x[..., 3:], axis=-1, keepdims=True) * c0
    c1 /= np.linalg.norm(c1, axis=-1, keepdims=True)
    return np.stack([c0, c1, np.cross(c0, c1)], axis=-1)


def facing_pose_from_6d(raw: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """[N, 22, 3] in the facing frame (as ric), root at (0, height, 0): HumanML3D FK of the
    6D channels with the root rotation R_y(phi), then turned into the facing frame."""
    n = len(raw)
    rot = _matrices_from_6d(raw[:, 71:197].reshape(n, 21, 6).astype(np.float64))
    r0 = M.rot_y(phi)  # column convention: world -> facing
    off = M.RAW_OFFSETS * M.REFERENCE_BONE_LENGTHS[:, None]
    p = np.zeros((n, 22, 3))
    p[:, 0, 1] = raw[:, 7]
    for chain in M.KINEMATIC_CHAIN:
        r = r0
        for a, b in zip(chain[:-1], chain[1:]):
            r = r @ rot[:, b - 1]
            p[:, b] = p[:, a] + np.einsum("nij,j->ni", r, off[b])
    return np.einsum("nij,nkj->nki", r0, p)


def facing_pose_from_ric(raw: np.ndarray) -> np.ndarray:
    n = len(raw)
    p = np.zeros((n, 22, 3))
    p[:, 0, 1] = raw[:, 7]
    p[:, 1:] = raw[:, 8:71].reshape(n, 21, 3)
    return p


def _rel(p):
    return p - p[:, :1]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", default="models/bundles/default")
    ap.add_argument("--data", default="models/data/bandai")
    ap.add_argument("--clips", type=int, default=16)
    ap.add_argument("--given", type=int, default=2)
    a = ap.parse_args(argv)
    clips, _ = E.load_clips(a.data, "test", a.clips, 24, 196, 0)

    real_raw = lambda j: np.concatenate([np.zeros((len(j) - 1, 4)), M.joints_to_hml(j)], axis=1)  # noqa: E731
    r = real_raw(clips[0].joints)
    check = np.abs(facing_pose_from_6d(r, M.hml_to_pmg(r[:, 4:])[:, 0]) - facing_pose_from_ric(r)).max()
    print(f"convention check on a real take: max |B - ric| = {check:.2e} m")

    runner = OrtRunner(a.bundle, threads=1)
    err_a, err_b = [], []
    for ci, c in enumerate(clips):
        real = c.joints
        n = len(real)
        frames = E.given_frames(n, a.given, 0, ci)
        g = generate_bundle(runner, c.caption, n, [(f, real[f]) for f in frames],
                            generator=torch.Generator().manual_seed(ci))
        target = facing_pose_from_ric(real_raw(real))
        m = len(target)
        raw = g.raw[:m].astype(np.float64)
        given = np.zeros(len(g.raw), bool)
        given[frames] = True
        keep = ~given[:m]
        ric = facing_pose_from_ric(raw)
        pose_a = skeleton.forward_kinematics(skeleton.inverse_kinematics(ric), ric[:, 0], M.REFERENCE_BONE_LENGTHS)
        pose_b = facing_pose_from_6d(raw, decode_root(g.raw.astype(np.float64), given)[0][:m])
        err_a.append(np.linalg.norm(_rel(pose_a) - _rel(target), axis=-1)[keep].mean())
        err_b.append(np.linalg.norm(_rel(pose_b) - _rel(target), axis=-1)[keep].mean())
    print(f"{len(clips)} test takes, {a.given} given frames, root-relative joint error at the other frames:")
    print(f"  A  IK of positions + FK: {100 * np.mean(err_a):.2f} cm")
    print(f"  B  FK of the 6D channels: {100 * np.mean(err_b):.2f} cm")


if __name__ == "__main__":
    main()
