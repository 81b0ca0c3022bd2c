"""The keyframes' check on the model: how far to trust its motion on one request.

On motion like its training data the model beats the keyframes' interpolation by far; on
motion it never saw it is level with it or behind (docs/default-model.md, "Self-check").
The caller's keyframes can tell which of the two a request is: hide each in turn, generate
from the others, and compare, at the hidden frame, the model's pose and the interpolation
of the same others with the given pose. The least-squares weight ``w`` of
``lerp + w (model - lerp)`` over the hidden frames, shrunk toward an even blend as far as
the hidden frames disagree on it and clipped to [0, 1] (:func:`fit_trust`), is the trust
the keyframes give the model. The output stages then move every generated frame by ``1 - w``
toward the keyframes' smooth interpolation (:func:`blend`), before the skeleton and the foot lock,
so the bones stay rigid and the feet planted, and the keyframes are met as before.

From :data:`MIN_GIVEN` given frames on: with two, hiding one leaves one, and the check
would measure the travel the text asks for from a single pose, not in-betweening. It costs
one generation per hidden frame beside the request's own, :data:`MAX_HIDDEN` at most.
"""

from __future__ import annotations

import numpy as np

from .motion import interpolate_held, interpolate_smooth

#: Fewest given frames the check runs on.
MIN_GIVEN = 3
#: Most keyframes hidden (each costs a generation): with more, this many spread evenly.
MAX_HIDDEN = 8
#: The trust's prior (:func:`fit_trust`): before the keyframes say anything, the model and
#: the interpolation are as good as each other, and their even blend beats both.
PRIOR = 0.5
#: ... and its standard deviation: wider than a uniform weight in [0, 1] (0.29).
PRIOR_SD = 0.4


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


def _weight(d: np.ndarray, y: np.ndarray) -> float:
    """The least-squares ``w`` of ``y ~ w d`` (flat arrays), unclipped; 1 where ``d`` is 0."""
    den = float(d @ d)
    return 1.0 if den < 1e-12 else float(d @ y) / den


def fit_trust(model: np.ndarray, lerp: np.ndarray, given: np.ndarray) -> float:
    """The trust of the hidden poses (arrays [H, 22, 3]): the least-squares ``w`` of
    ``given ~ lerp + w (model - lerp)``, shrunk toward :data:`PRIOR` as far as the hidden
    frames disagree on it, clipped to [0, 1]; 1 where the model equals the interpolation
    (nothing to weigh).

    The shrink is the posterior mean of a normal prior ``N(PRIOR, PRIOR_SD^2)`` and the
    fit's normal likelihood, whose variance ``s^2`` is the fit's jackknife variance over
    the hidden frames (each left out in turn): ``w + (PRIOR - w) s^2 / (PRIOR_SD^2 +
    s^2)``. Hidden frames that agree keep their fit; a fit that rests on one frame's luck
    moves toward the even blend. With one hidden frame there is no variance: the fit as
    it is."""
    model, lerp, given = (np.asarray(a, np.float64) for a in (model, lerp, given))
    h = len(model)
    d = (model - lerp).reshape(h, -1)
    y = (given - lerp).reshape(h, -1)
    if float(np.sum(d * d)) < 1e-12:
        return 1.0
    w = _weight(d.reshape(-1), y.reshape(-1))
    if h >= 2:
        loo = np.array([_weight(np.delete(d, i, 0).reshape(-1), np.delete(y, i, 0).reshape(-1)) for i in range(h)])
        s2 = (h - 1) / h * float(np.sum((loo - loo.mean()) ** 2))
        w += (PRIOR - w) * s2 / (PRIOR_SD ** 2 + s2)
    return float(np.clip(w, 0.0, 1.0))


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
    """Known generated frames moved by ``1 - w`` toward the given frames' joints'
    smooth interpolation (``pmg.motion.interpolate_smooth``, held beyond the ends); given
    frames and unknown ones unchanged.

    Smooth, not the line that :func:`fit_trust` weighs the model against: where the
    motion leans toward its keyframes the spline is nearer the real motion than the
    line, and has no kink at each keyframe. The fit keeps the line: at the hidden frames
    the gap is doubled, the spline through the other keyframes overshoots there, and a
    fit against it trusted the model more (docs/default-model.md)."""
    given = np.asarray(given, bool)
    if w >= 1.0 or not given.any():
        return joints
    frames = np.nonzero(given)[0]
    target = interpolate_smooth(len(joints), frames, joints[frames])
    out = np.array(joints, np.float64, copy=True)
    move = np.asarray(known, bool) & ~given
    out[move] = target[move] + w * (out[move] - target[move])
    return out
