"""Pose trust: between two keyframes, the model's poses are kept as far as the model
continues the keyframes' poses, and give way to the interpolation of the keyframes
where it does not; beyond the first and the last keyframe, to the keyframe's pose while
the body stays where it was.

On motion it knows, the model's generated frame next to a keyframe carries the
keyframe's pose on: the mean angle between their bone directions is 2 to 21 degrees
on the Bandai test takes (median 7). On motion it never saw it starts a pose of its
own: 14 to 53 degrees on the CMU windows (median 25), 25 to 46 on HumanML3D's clip
012314; there, between the keyframes, its root-relative poses were further from the
real ones than the keyframes' linear interpolation (1.3 cm on the CMU windows at 2 to 8
given frames, 3.4 cm on 012314 at 4), and the further the larger that angle was
(correlation 0.43 over the spans). So each given frame a gets a distrust

    c_a = clip((theta_a - TRUST_FULL) / (TRUST_NONE - TRUST_FULL), 0, 1),

theta_a the mean angle (degrees) between the bone directions of a's pose and of its
nearest generated neighbour (``pmg.decode.neighbour``, the frame ``anchor_poses`` takes
the mismatch from), in the raw ric, over the bones not attached to the root (their
direction needs no root height). Between consecutive given frames a < b each generated
frame's root-relative pose (its joints less the root's XZ) moves toward the linear
interpolation of a's and b's by ``w = (1 - u) c_a + u c_b``, ``u = (t - a) / (b - a)``.
Beyond the first (last) given frame a it moves toward a's pose by
``c_a max(0, 1 - d / HOLD_REACH)``, d the root's XZ distance from a's: an untrusted pose
is held while the body stays near where it was, and a body that walks on takes the
model's poses back. The root's XZ never changes (``pmg.decode`` keeps it to the
keyframes).

Measured on cached samples of the default model (pmg-eval's seed-0 placements, the
output stages rerun; joint error in cm at 2 / 4 / 8 given frames):

- CMU windows, K = 3: 39.3 / 22.8 / 14.3 before, 38.9 / 21.5 / 13.2 with the blend
  between keyframes, 38.2 / 21.0 / 13.1 with the hold beyond them too (lerp 39.8 / 23.7
  / 14.2); K = 1: 40.7 / 24.4 / 13.8, then 40.4 / 23.3 / 12.8, then 39.6 / 22.8 / 12.7.
  The planted-foot slide at K = 1 (all given counts) went from 0.153 to 0.135 m/s (real
  0.072), the all-joint acceleration at 2 given frames (K = 3) from 8.7 to 4.2 m/s^2
  (real 3.7), the root acceleration (K = 3, all given counts) from 3.16 to 1.91 (real
  2.28).
- Bandai test takes, K = 3: 15.7 / 8.4 / 6.9 throughout; slide 0.162 to 0.169 m/s.
- The thresholds 10-25, 12-30 and 15-35 degrees measured the same to 0.1 cm on CMU;
  15-35 kept the Bandai slide (0.18 m/s at 4 given frames against 0.23 with 10-25).
- The cost: where the keyframes are untrusted and show no motion, so does the output.
  On a CMU punch (02_05) with two guard-stance keyframes 76 frames apart the body now
  stands in guard between them (the take punches; the model's own frames bounced
  instead, 4.8 m/s^2 of vertical root acceleration against the take's 0.7).

The Rust service does the same (server/src/trust.rs); docs/contract.md section 7.
"""

from __future__ import annotations

import numpy as np

from .decode import neighbour, runs
from .motion import PARENTS, PMG_RIC, NUM_JOINTS

#: Mean bone-direction angle (degrees) up to which the model's poses are kept as they are.
TRUST_FULL = 15.0
#: ... and from which the frames between two given frames follow the interpolation.
TRUST_NONE = 35.0
#: Beyond the first and the last given frame, an untrusted given pose is held while the
#: root stays this close to where it was (metres, about a step); it fades out linearly
#: with the distance, so a body that walks on takes the model's poses back.
HOLD_REACH = 0.5
#: The bones (child joints) whose parent is not the root: their directions in ric need
#: no root height.
BONES = tuple(j for j in range(1, NUM_JOINTS) if PARENTS[j] != 0)


def _directions(ric: np.ndarray) -> np.ndarray:
    """Unit bone directions [len(BONES), 3] of one frame's ric [21, 3] (joints 1..21)."""
    d = np.array([ric[j - 1] - ric[PARENTS[j] - 1] for j in BONES])
    return d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)


def distrust(ric: np.ndarray, given: np.ndarray) -> dict[int, float]:
    """{given frame a: c_a} for one run's raw ric [n, 21, 3] (0 for a given frame without
    a generated neighbour)."""
    out = {}
    for a in np.nonzero(given)[0]:
        a = int(a)
        nb = neighbour(given, a)
        if nb is None:
            out[a] = 0.0
            continue
        cos = np.clip(np.sum(_directions(ric[a]) * _directions(ric[nb]), axis=-1), -1.0, 1.0)
        theta = float(np.degrees(np.arccos(cos)).mean())
        out[a] = float(np.clip((theta - TRUST_FULL) / (TRUST_NONE - TRUST_FULL), 0.0, 1.0))
    return out


def blend(joints: np.ndarray, given: np.ndarray, c: dict[int, float]) -> np.ndarray:
    """Canonical joints [n, 22, 3] of one run with each generated frame between two given
    frames moved toward their interpolation, and each frame beyond the first (last) given
    frame toward that frame's pose while the root stays within HOLD_REACH of it (weights
    from ``c``, :func:`distrust`)."""
    out = joints.copy()
    anchors = [int(a) for a in np.nonzero(given)[0]]
    if not anchors:
        return out
    flat = np.array([1.0, 0.0, 1.0])  # the root's XZ: root-relative poses keep their heights

    def local(t):
        return joints[t] - joints[t, 0] * flat

    def toward(t, w, pose):  # frame t moved by w toward `pose` (root-relative) at its own root XZ
        out[t] = joints[t] + w * (joints[t, 0] * flat + pose - joints[t])

    for a, b in zip(anchors[:-1], anchors[1:]):
        for t in range(a + 1, b):
            u = (t - a) / (b - a)
            toward(t, (1 - u) * c[a] + u * c[b], (1 - u) * local(a) + u * local(b))
    for a, beyond in ((anchors[0], range(0, anchors[0])), (anchors[-1], range(anchors[-1] + 1, len(joints)))):
        for t in beyond:
            away = float(np.linalg.norm((joints[t, 0] - joints[a, 0])[[0, 2]]))
            toward(t, c[a] * max(0.0, 1.0 - away / HOLD_REACH), local(a))
    return out


def trust_poses(raw: np.ndarray, joints: np.ndarray, given: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Decoded canonical joints [N, 22, 3] (``pmg.decode.decode_joints``) of raw features
    [N, 267], each run of ``known`` frames blended on its own; rows outside ``known`` stay."""
    raw = np.asarray(raw, dtype=np.float64)
    n = len(raw)
    ric = raw[:, PMG_RIC].reshape(n, NUM_JOINTS - 1, 3)
    out = np.array(joints, dtype=np.float64)
    for lo, hi in runs(known):
        out[lo:hi] = blend(out[lo:hi], given[lo:hi], distrust(ric[lo:hi], given[lo:hi]))
    return out
