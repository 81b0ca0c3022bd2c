"""Floor: generated feet do not sink below the floor.

The root height comes from the model's height channel, shifted to meet the keyframes
(``pmg.decode``); the legs come from the model's pose. When the two disagree (a keyframe
crouches deeper than the model does, a character stands on bent knees where the model's
legs are straight) the feet go through the floor: on HumanML3D clip 012314 the lowest
foot of a motion was 17.5 cm under it on average (pmg-eval, 4 placements of the given
frames), 6.3 cm with this stage. It lifts the whole body by what the lowest foot joint
lacks, smoothly:

1. the floor is ``y = 0`` (the contract's), or the lowest foot joint of the given frames
   when that is lower (a user's character on a lower floor is not lifted onto ours);
2. per frame t of a run, the sink ``d[t] = max(0, floor - min y of joints 7, 8, 10, 11)``
   (ankles and balls of the feet);
3. its running maximum over ``t - WINDOW .. t + WINDOW`` (cut at the run), then the
   running mean of that over the same window: a lift that covers the sink and changes
   slowly;
4. the lift fades in from the given frames, ``min(1, distance to the nearest given frame /
   FADE)``, so that keyframes stay where they are and the motion does not jump next to
   them; every joint's y is raised by the faded lift;
5. (:func:`plant`) a generated frame's foot still under the floor after that (next to a
   given frame, where the lift fades out) is raised by leg IK, the keyframe left where
   it is.

It runs last, after the rigid skeleton and the foot lock: the lock re-aims a foot bone
when it pins the ankle and the ball of the foot apart, and that can take the ball under
the floor (run before the lock, the lowest foot of the Bandai test takes was 2.0 cm under
the floor on average, pmg-eval; run after it, 1.2). A lift is vertical, so a pinned foot
stays pinned. The Rust service does the same
(server/src/floor.rs); docs/contract.md section 7.
"""

from __future__ import annotations

import numpy as np

from .decode import FADE
from .footlock import LEGS, aim_foot, two_bone_ik
from .smooth import windowed

FEET = (7, 8, 10, 11)  # ankles and balls of the feet
WINDOW = 5  # frames each side of the lift's running maximum and mean


def floor_level(keyframes: np.ndarray) -> float:
    """The floor's height: 0, or the lowest foot joint of the given poses [G, 22, 3]
    when that is lower."""
    keyframes = np.asarray(keyframes, dtype=np.float64)
    if len(keyframes) == 0:
        return 0.0
    return min(0.0, float(keyframes[:, FEET, 1].min()))


def lift(joints: np.ndarray, given: np.ndarray, floor: float) -> np.ndarray:
    """Joints [n, 22, 3] of one run with the body raised where a foot is below
    ``floor``; given frames (weight 0) are not moved."""
    p = np.array(joints, dtype=np.float64)
    given = np.asarray(given, dtype=bool)
    n = len(p)
    sink = np.maximum(0.0, floor - p[:, FEET, 1].min(axis=1))
    up = windowed(windowed(sink, WINDOW, np.max), WINDOW, np.mean)
    anchors = np.nonzero(given)[0]
    if len(anchors):
        dist = np.abs(np.arange(n)[:, None] - anchors[None, :]).min(axis=1)
        up = up * np.minimum(1.0, dist / FADE)
    p[:, :, 1] += up[:, None]
    return p


def _ball(ankle: np.ndarray, target: np.ndarray, old: np.ndarray, length: float, floor: float) -> np.ndarray:
    """The ball of the foot at ``length`` from ``ankle``, aimed at ``target``, and no lower
    than ``floor`` while the bone reaches it (the foot then lies flat on the floor, its
    heading that of the aim, else of the ``old`` foot bone, else +Z)."""
    f = aim_foot(ankle, target, old - ankle, length) - ankle
    if ankle[1] + f[1] >= floor:
        return ankle + f
    h = float(np.clip(floor - ankle[1], -length, length))
    aims = (f[[0, 2]], (old - ankle)[[0, 2]])
    xz = next((d for d in aims if np.linalg.norm(d) > 1e-9), np.array([0.0, 1.0]))
    xz = xz / np.linalg.norm(xz) * np.sqrt(max(length * length - h * h, 0.0))
    return ankle + np.array([xz[0], h, xz[1]])


def plant(joints: np.ndarray, given: np.ndarray, floor: float, lengths: np.ndarray) -> np.ndarray:
    """Joints [n, 22, 3] of one run (after :func:`lift`) with each generated frame's foot
    that is still below ``floor`` raised by leg IK. Next to a given frame the lift fades
    out, and there feet stayed under the floor: of the frames within 10 of a given frame,
    1.0% had a foot more than 2 cm under it on the Bandai test takes (worst 5.8 cm), 0.5% on
    the CMU windows (4.4), 0.4% on clip 012314 (2.2); with this none (pmg-eval's samples of
    seed 0, K = 3; the joint error moved by 0.01 cm at most, the Bandai planted-foot slide
    from 0.181 to 0.185 m/s). The ankle goes up to the floor (``pmg.footlock.two_bone_ik``,
    the knee bending in its own plane), the ball of the foot is re-aimed at its own point
    raised to the floor, at its bone's length (:func:`_ball`). ``lengths`` [n, 22]: the bone
    lengths. Given frames, and feet on or above the floor, do not move."""
    p = np.array(joints, dtype=np.float64)
    lengths = np.asarray(lengths, dtype=np.float64)
    for t in np.nonzero(~np.asarray(given, dtype=bool))[0]:
        for hip, knee, ankle, foot, _, _ in LEGS:
            if min(p[t, ankle, 1], p[t, foot, 1]) >= floor:
                continue
            ta, tf = p[t, ankle].copy(), p[t, foot].copy()
            ta[1], tf[1] = max(ta[1], floor), max(tf[1], floor)
            k, a = two_bone_ik(p[t, hip], p[t, knee], ta, lengths[t, knee], lengths[t, ankle])
            p[t, foot] = _ball(a, tf, p[t, foot], lengths[t, foot], floor)
            p[t, knee], p[t, ankle] = k, a
    return p
