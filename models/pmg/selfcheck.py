"""The keyframes' check on the model: how far to trust its motion on one request.

On motion like its training data the model beats the keyframes' interpolation by far; on
motion it never saw it is level with it or behind (docs/default-model.md, "Self-check").
The caller's keyframes can tell which of the two a request is: hide each in turn, generate
from the others, and compare, at the hidden frame, the model's pose and the interpolation
of the same others with the given pose. The least-squares weight ``w`` in [0, 1] of
``lerp + w (model - lerp)`` over the hidden frames (:func:`fit_trust`) is the trust the
keyframes give the model. The output stages then move every generated frame by ``1 - w``
toward the keyframes' interpolation (:func:`blend`), before the skeleton and the foot lock,
so the bones stay rigid and the feet planted, and the keyframes are met as before.

From :data:`MIN_GIVEN` given frames on: with two, hiding one leaves one, and the check
would measure the travel the text asks for from a single pose, not in-betweening. It costs
one generation per hidden frame beside the request's own, :data:`MAX_HIDDEN` at most.
"""

from __future__ import annotations

import numpy as np

from .motion import interpolate_held

#: Fewest given frames the check runs on.
MIN_GIVEN = 3
#: Most keyframes hidden (each costs a generation): with more, this many spread evenly.
MAX_HIDDEN = 8


def hidden_indices(n: int) -> list[int]:
    """Which of ``n`` keyframes (by index) the check hides: none below :data:`MIN_GIVEN`,
    all up to :data:`MAX_HIDDEN`, else :data:`MAX_HIDDEN` of them from the first to the
    last, evenly spaced (``round(i (n - 1) / (MAX_HIDDEN - 1))``, halves up)."""
    if n < MIN_GIVEN:
        return []
    if n <= MAX_HIDDEN:
        return list(range(n))
    m = MAX_HIDDEN - 1
    return [(2 * i * (n - 1) + m) // (2 * m) for i in range(MAX_HIDDEN)]


def hidden_requests(keyframes: list) -> list[tuple[int, list]]:
    """``(hidden frame, the other keyframes)`` per hidden keyframe (:func:`hidden_indices`
    of the keyframes ``(frame, pose)`` in frame order, as the service sorts them)."""
    kfs = sorted(keyframes, key=lambda k: k[0])
    return [(kfs[i][0], kfs[:i] + kfs[i + 1:]) for i in hidden_indices(len(kfs))]


def interpolate(n_frames: int, frames, poses) -> np.ndarray:
    """[N, 22, 3]: the poses linearly interpolated between consecutive frames, held before
    the first and after the last."""
    f = np.asarray(frames, np.float64)
    order = np.argsort(f)
    return interpolate_held(n_frames, f[order], np.asarray(poses, np.float64)[order])


def fit_trust(model: np.ndarray, lerp: np.ndarray, given: np.ndarray) -> float:
    """Least-squares ``w`` of ``given ~ lerp + w (model - lerp)`` over the hidden poses
    (arrays [H, 22, 3]), clipped to [0, 1]; 1 where the model equals the interpolation
    (nothing to weigh)."""
    d = (np.asarray(model, np.float64) - lerp).reshape(-1)
    den = float(d @ d)
    if den < 1e-12:
        return 1.0
    return float(np.clip(d @ (np.asarray(given, np.float64) - lerp).reshape(-1) / den, 0.0, 1.0))


def trust_of(n_frames: int, keyframes: list, predicted: dict[int, np.ndarray]) -> float:
    """The trust of a request with ``keyframes`` ``(frame, pose)``, from ``predicted``: per
    hidden frame, the model's pose there when generated from the other keyframes; 1 with
    none."""
    model, lerp, real = [], [], []
    for f, pose in keyframes:
        if f in predicted:
            rest = [k for k in keyframes if k[0] != f]
            lerp.append(interpolate(n_frames, [a for a, _ in rest], [b for _, b in rest])[f])
            model.append(predicted[f])
            real.append(pose)
    if not model:
        return 1.0
    return fit_trust(np.stack(model), np.stack(lerp), np.stack(real))


def blend(joints: np.ndarray, given: np.ndarray, known: np.ndarray, w: float) -> np.ndarray:
    """Known generated frames moved by ``1 - w`` toward the interpolation of the given
    frames' joints (held beyond the ends); given frames and unknown ones unchanged."""
    given = np.asarray(given, bool)
    if w >= 1.0 or not given.any():
        return joints
    frames = np.nonzero(given)[0]
    lerp = interpolate(len(joints), frames, joints[frames])
    out = np.array(joints, np.float64, copy=True)
    move = np.asarray(known, bool) & ~given
    out[move] = lerp[move] + w * (out[move] - lerp[move])
    return out
