"""Pose smoothing: the generated root-relative poses (ric) without their frame-to-frame
jitter.

The model's ric channels jitter from one frame to the next (the all-joint acceleration
of generated motion was about 5x the real takes'), while the pose itself is close to
the real one. A short Gaussian over time (``SIGMA = 1`` frame, weights
``exp(-k^2 / 2 SIGMA^2)`` for offsets ``|k| <= RADIUS``) removes that jitter and keeps
the motion; docs/results.md has what it measures with the other output stages.

- It runs per run of known frames, before the keyframe anchoring of ``pmg.decode``.
- At a run's ends the kernel is cut at the run and its weights renormalized.
- Given frames take part as samples (the generated frames next to a keyframe are pulled
  toward its pose) and are never changed themselves.
- The same kernel (``gaussian``) smooths the root's XZ velocity and height channels in
  ``pmg.decode``, which jitter in the same way; there only the generated frames are
  samples (a given frame's velocity and height dims are not the model's).

The Rust service does the same (server/src/smooth.rs); docs/contract.md section 7.
"""

from __future__ import annotations

import numpy as np

SIGMA = 1.0  # frames (50 ms at 20 fps)
RADIUS = 3  # frames each side: ceil(3 SIGMA)


def windowed(x: np.ndarray, radius: int, reduce) -> np.ndarray:
    """Each frame's ``reduce`` (np.max, np.mean, ...) of ``x`` [n] over the frames within
    ``radius`` of it, the window cut at the ends (``pmg.floor``'s running maximum and mean)."""
    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    return np.array([reduce(x[max(0, t - radius):min(n, t + radius + 1)]) for t in range(n)])


def weights() -> np.ndarray:
    """The kernel for offsets -RADIUS..RADIUS (not normalized)."""
    k = np.arange(-RADIUS, RADIUS + 1, dtype=np.float64)
    return np.exp(-0.5 * (k / SIGMA) ** 2)


def gaussian(x: np.ndarray, samples: np.ndarray | None = None) -> np.ndarray:
    """A series [n, ...] with every frame t replaced by the normalized Gaussian mean of
    the frames max(0, t - RADIUS) .. min(n - 1, t + RADIUS) that are ``samples`` (bool
    [n], default all); a frame with no sample in reach keeps its value."""
    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    use = np.ones(n, bool) if samples is None else np.asarray(samples, dtype=bool)
    w = weights()
    out = x.copy()
    for t in range(n):
        lo, hi = max(0, t - RADIUS), min(n, t + RADIUS + 1)
        k = w[lo - t + RADIUS:hi - t + RADIUS] * use[lo:hi]
        if k.sum() > 0.0:
            out[t] = np.tensordot(k / k.sum(), x[lo:hi], axes=(0, 0))
    return out


def smooth_poses(ric: np.ndarray, given: np.ndarray) -> np.ndarray:
    """Root-relative poses [n, ...] of one run, each generated frame smoothed by
    ``gaussian``; given frames are returned unchanged."""
    ric = np.asarray(ric, dtype=np.float64)
    given = np.asarray(given, dtype=bool)
    out = gaussian(ric)
    out[given] = ric[given]
    return out
