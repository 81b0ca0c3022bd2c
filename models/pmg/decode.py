"""Output decoding: where each generated frame's root is, from the HumanML3D velocity
channels, anchored to the given frames.

The model's absolute root channels (267 dims 0:4: yaw, root x, y, z) exist so that given
frames can say where they are; they are the worst-learned part of the output and jitter
from frame to frame. The paper discards them at test time (section IV-A) and so do we:

- yaw and root XZ are integrated from the root angular velocity (dim 4) and the root
  linear velocity in the facing frame (dims 5:7), as HumanML3D integrates them
  (``phi[t+1] = phi[t] + 2 w[t]``, ``root[t+1] = root[t] + (vx[t], 0, vz[t]) @ R_y(phi[t+1])``);
- between two consecutive given frames a < b the path is integrated forward from a and
  its remaining mismatch at b is spread linearly over a..b: first the yaw (the shortest
  way round), then, with the corrected yaw, the XZ position (eased where a or b belongs
  to a consecutive given pair, ``ease``). The motion leaves a and
  arrives at b exactly. Before the first given frame the path is integrated backwards
  from it, after the last forwards;
- the steps between two given frames are scaled by the travel ratio (``travel_ratio``:
  the given frames' displacement projected on the model's integrated one, as a share of
  it, in [0, 1]) before the mismatch is spread; beyond the first (last) given frame the
  steps and the turn are scaled by the ratio of the first (last) span with a generated
  frame inside, lowered where the model's mean step there is longer than that span's
  pace (``beyond_ratio``: its keyframe displacement per frame). On motion it does not
  know, the model walks where the keyframes stand (a punch, a sword fight), or another
  way than they go, and walks on past the last keyframe. With the length ratio alone
  (``|k| / |m|``, at most 1) a span walked across or against the keyframes' way kept its
  steps; projected, the joint error on the CMU windows (the default model, cached
  samples of pmg-eval's seed-0 placements, K = 1 / 3) went from 39.6 / 38.2 to 34.6 /
  36.4 cm at 2 given frames (lerp 39.8), 22.8 / 21.0 to 21.4 / 20.7 at 4 (lerp 23.7),
  12.5 / 12.6 to 12.3 / 12.4 at 8; on the Bandai test takes 16.0 / 15.7 to 15.8 / 15.4
  at 2, 8.8 / 8.4 unchanged at 4. When the length ratio came in (against no ratio), on
  33 windows of CMU clips, which it never saw (models/scripts/cmu_clip_folder.py; K = 3,
  2 placements each, the same samples throughout), the joint error at 2 given frames
  went from 67.1 to 42.2 cm with the steps scaled beyond the ends, 41.6 with them scaled
  between given frames too (lerp 41.1); at 4 given frames from 30.9 to 24.0 (lerp 24.4).
  On the Bandai test takes: 18.1 to 16.2 cm at 2 given frames, 8.7 to 8.0 at 4. Scaling
  the turn beyond the ends too, with the pose spread below: 40.5 and 23.4 on the CMU
  windows, 16.1 and 7.9 on Bandai. The pace limit came later: past the last keyframe the
  model walked at its training walks' pace where the CMU takes walk slower or stop (a
  careful walk over uneven ground: the keyframes 0.54 m/s, the model 0.79 beyond them,
  the take 0.47). pmg-eval on the CMU windows, seeds 0 to 3 (K = 3): 36.3 / 42.2 / 41.1
  / 38.2 cm at 2 given frames before it, 36.1 / 40.5 / 39.7 / 37.8 with it (lerp 39.8 /
  42.0 / 40.7 / 39.3); at 4, 22.98 to 22.72 on average (seed 2 21.2 to 21.6; lerp
  25.54). The Bandai test takes (15.4 / 8.3 at 2 / 4) and clip 012314 did not move by
  0.05 cm;
- beyond the ends the ratio is also scaled by ``travelling``: nothing where the nearest
  span's keyframes go at STILL_PACE (0.2 m/s) or less, all of it from WALK_PACE (0.5
  m/s). Keyframes that slow show a body that shifts its weight or steps about, and
  what it does next is not in them: on the CMU windows where lerp is closest (below 35
  cm at 2 given frames, 72 of 132 placements) the model lost to lerp by 1.6 cm, most of
  it beyond the ends, where its root drifted on (root XZ error 14.8 cm before the first
  keyframe against lerp's 10.9; ``models/scripts/error_breakdown.py --lerp-below 35``).
  Measured on stored samples of the default model (K = 3, ``--replay``; joint error at 2
  / 4 given frames, before -> after): the CMU windows, 4 placements, 38.49 / 22.71 ->
  38.15 / 22.71 cm (lerp 40.44 / 25.54), those 72 placements 20.41 -> 19.36 at 2 (lerp
  18.82; before the first keyframe 23.99 -> 22.54, lerp 21.11); clip 012314, 20
  placements, 93.40 / 55.79 -> 92.87 / 55.81 (lerp 92.59 / 55.48); the Bandai test
  takes 15.07 / 7.92 -> 15.07 / 7.87. With 0.1-0.3 m/s: 38.26 / 22.74 on CMU, 93.00 /
  55.80 on 012314; with 0.3-0.8 m/s: 37.30 / 23.01 and 92.87 / 55.84 (a slow walk
  loses its travel);
- the XZ velocity and height channels jitter from frame to frame as the poses do, so
  both go through the poses' Gaussian (``pmg.smooth.gaussian``, sigma 1 frame, over the
  generated frames) before anything else uses them. Root acceleration on the CMU windows
  (K = 3, 1 / 2 / 4 / 8 given frames): 5.13 / 3.70 / 3.59 / 3.52 m/s^2 with a 5-frame
  moving mean of the height alone, 3.19 / 3.14 / 3.16 / 3.13 with this (real 2.28); K = 1:
  6.08 / 4.47 / 4.30 / 3.66 to 3.51 / 3.51 / 3.51 / 3.17. Bandai, 2 given frames: 2.40 to
  2.13 (real 2.59). The joint error did not move. With the given frames' placeholder
  channels as samples too, a timeline's seams went from 10.6 to 13.7 m/s^2;
- root height comes from the HumanML3D root-height channel (dim 7), shifted by the
  mismatch at the given frames (a given frame's own height against its neighbour's
  channel): linearly between two of them, held beyond the first and the last. The
  mismatch is mostly the user's character against the reference skeleton the model
  knows; a taller character keeps its feet on the floor only if the shift stays (scaled
  15% up, the lowest foot went from -16 cm with a 10-frame fade to -3 cm held);
- the root's change of pace at each keyframe (each span scales the model's steps and
  spreads its own mismatch, so the pace changed in one frame there) is spread over up to
  half a second on either side (``ease_kinks``), the keyframe still met;
- with no given frame, frame 0 is at the XZ origin with yaw 0 (the training clips'
  start);
- the root-relative pose (ric) of generated frames is smoothed over time (``pmg.smooth``:
  the ric channels jitter from frame to frame), then moved by each given frame's
  mismatch (its pose minus the mean of its two generated neighbours', or minus its one
  neighbour's), spread between two given frames and fading out over 1 s beyond the first
  and the last (``anchor_poses``): without it the motion jumps into each keyframe (7.4 cm
  per frame at the given frames against 3.9 in the real takes, at 6,000 steps; 4.4 with a
  0.5 s fade). Spread over the whole span and 1 s beyond the ends rather than faded over
  0.5 s, it took the CMU windows' error from 41.6 to 40.9 cm at 2 given frames and 24.0
  to 23.4 at 4 (Bandai: 16.2 and 8.0 either way). The mismatch used to be taken against
  the next frame alone and spread linearly: the frame after a keyframe then stood on the
  keyframe's pose, and the correction's slope changed at it, a hitch at every keyframe.
  The all-joint acceleration at a given frame and the frames next to it (4 given frames,
  K = 3, cached generations replayed) went from 7.87 to 6.13 m/s^2 on the Bandai test
  takes (real 4.45, elsewhere 4.24) and from 7.11 to 6.07 on the CMU windows, centred
  (real 3.90), the joint error from 6.89 to 6.71 and 13.54 to 13.50 cm
  (docs/default-model.md);

A given frame's velocity and height dims are not part of what it carries (they are the
mean after de-normalization), so a given frame uses those of its nearest generated
neighbour (the next frame first). Two consecutive given frames (a timeline window's
context, or a user's) do say how the motion moves: the generated frames next to them
take that velocity over, for the root XZ (``carry_velocity``, fading out over 0.5 s, and
``ease``) and the pose (``anchor_poses``). Without it each window of a timeline started
from a near standstill: in the timeline test (server/tests/timeline.rs) the mean
all-joint acceleration across a window's first frame was 19.3 m/s^2 against 9.2 inside
the windows (worst seam 48.8); with the carry 12.7 against 9.0 (worst 28.5); with this
session's stages and ``ease``, 10.2 against 9.7 (worst 19.3).

``known`` restricts decoding to the frames obtained so far (a stage event): each maximal
run of known frames is decoded on its own; with keyframes every run holds one (a frame
of stage k is nearer a given frame than any frame of a later stage).

The Rust service does the same (server/src/decode.rs); docs/contract.md section 7.
"""

from __future__ import annotations

import math

import numpy as np

from .motion import FPS, PMG_DIM, PMG_RIC, NUM_JOINTS, rot_y
from .smooth import gaussian, smooth_poses

ROOT_ROT_VEL = 4  # 267 index of the HumanML3D root angular velocity (half the yaw change)
ROOT_LIN_VEL = slice(5, 7)  # root XZ velocity in the facing frame (m/frame)
ROOT_HEIGHT = 7
#: Frames over which a given pair's velocity fades out (0.5 s at 20 fps); pmg.floor's lift
#: fades in over as many from each given frame.
FADE = 10
#: Frames on each side of a keyframe over which the root's change of pace there is spread
#: (``ease_kinks``; 0.5 s at 20 fps).
KINK_REACH = 10
#: Frames over which a keyframe's pose mismatch fades out beyond the first and the last
#: given frame (1 s at 20 fps); between two given frames it is spread over the whole span.
POSE_FADE_OUT = 20
#: Keyframe paces (m/s) of the span next to the first (last) given frame: at or below
#: STILL_PACE the keyframes show a body that shifts its weight or steps about, not one
#: that travels, and beyond them the root stays where they leave it; from WALK_PACE (a
#: slow walk) on the model's travel is kept; linear in between (``travelling``).
STILL_PACE = 0.2
WALK_PACE = 0.5


def _wrap(a: float) -> float:
    """a wrapped into [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs [start, end) of True in a bool vector."""
    out, start = [], None
    for i, m in enumerate(mask.tolist() + [False]):
        if m and start is None:
            start = i
        elif not m and start is not None:
            out.append((start, i))
            start = None
    return out


def _root_channels(raw: np.ndarray, given: np.ndarray, lo: int, hi: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(yaw rate w [N], XZ velocity v [N, 2], height h [N]): the HumanML3D root channels
    (v and h smoothed over the generated frames of [lo, hi)), a given frame taking those of
    its nearest generated neighbour inside [lo, hi) (next first); with none, w = v = 0 and
    its own root height."""
    w = raw[:, ROOT_ROT_VEL].copy()
    v = raw[:, ROOT_LIN_VEL].copy()
    h = raw[:, ROOT_HEIGHT].copy()
    # the velocity and height channels jitter from frame to frame, as the poses do (most
    # of the root's acceleration): the poses' Gaussian over the generated frames (a given
    # frame's dims 4:8 are only the mean)
    v[lo:hi] = gaussian(v[lo:hi], ~given[lo:hi])
    h[lo:hi] = gaussian(h[lo:hi], ~given[lo:hi])
    for t in range(lo, hi):
        if not given[t]:
            continue
        src = next((s for s in (t + 1, t - 1) if lo <= s < hi and not given[s]), None)
        if src is None:
            w[t], v[t], h[t] = 0.0, 0.0, raw[t, 2]
        else:
            w[t], v[t], h[t] = w[src], v[src], h[src]
    carry_velocity(raw, given, lo, hi, v)
    return w, v, h


def carry_velocity(raw: np.ndarray, given: np.ndarray, lo: int, hi: int, v: np.ndarray) -> None:
    """Two consecutive given frames say how the root moves (a timeline window's context
    does): the generated frames next to them take that over. For a given frame a with a
    given frame on one side and a generated one on the other, the pair's XZ velocity (in
    the channels' convention) minus the channel of the first generated step is added to
    the generated steps going away from a, fading linearly over FADE steps (weight
    ``1 - k / FADE`` for the k-th step). In place on v. The yaw rate is not carried: a
    given frame's yaw is its own pose's facing, which moves with the pose from frame to
    frame (carried, it turned the path: at 4 given frames, on the 5 of 32 Bandai test takes
    whose given frames held a consecutive pair, the joint error went from 7.7 cm without
    any carry to 18.2 with the yaw rate carried too, and to 7.2 with this)."""
    for a in range(lo, hi):
        if not given[a]:
            continue
        for side in (1, -1):
            nb, other = a + side, a - side
            if not (lo <= nb < hi and not given[nb] and lo <= other < hi and given[other]):
                continue
            # the pair's step, from the earlier frame p to the later q (index p)
            p, q = min(a, other), max(a, other)
            d = raw[q, [1, 3]] - raw[p, [1, 3]]
            c, s = math.cos(raw[q, 0]), math.sin(raw[q, 0])
            pair_v = np.array([d[0] * c + d[1] * s, -d[0] * s + d[1] * c])  # _step inverted
            first = a if side == 1 else a - 1  # the index of the first generated step
            dv = pair_v - v[first]
            for k in range(FADE):
                t = first + side * k
                if not lo <= t < hi or (given[t] and (side == -1 or k > 0)):
                    break
                v[t] += dv * (1.0 - k / FADE)


def ease(u: float, paired: tuple[bool, bool]) -> float:
    """The share of a span's XZ mismatch added at ``u = (t - a) / (b - a)``: linear, except
    that it leaves a given frame that ends a consecutive given pair (``paired[0]``) and
    arrives at one that starts one (``paired[1]``) with zero slope, so that the motion keeps
    the pair's velocity there (a timeline window leaves its context at the context's pace:
    with a linear share, a keyframe 40 m from where the model ran made a seam of 88 m/s^2
    in the timeline test; with this, 19)."""
    start, end = bool(paired[0]), bool(paired[1])
    if start and end:
        return u * u * (3.0 - 2.0 * u)
    if start:
        return u * u
    if end:
        return u * (2.0 - u)
    return u


def travel_ratio(keyframes: np.ndarray, model: np.ndarray) -> float:
    """How much of the model's travel between two given frames the given frames confirm:
    the projection of their XZ displacement on the model's integrated one, as a share of
    the model's (``k . m / |m|^2``), clipped to [0, 1]. On motion the model does not know
    it walks where the keyframes stand (a punch, a sword fight), or walks the wrong way;
    scaled by this, its steps keep their shape and lose the part of the distance the
    keyframes do not show: all of it when it walks across or against their displacement
    (the path is then the keyframes' straight line), ``|k| / |m|`` when it walks their way
    but further. A model that does not move (``|m|`` below 1 micrometre) keeps its
    steps."""
    k, m = np.asarray(keyframes, dtype=np.float64), np.asarray(model, dtype=np.float64)
    mm = float(m @ m)
    if mm < 1e-12:
        return 1.0
    return float(np.clip((k @ m) / mm, 0.0, 1.0))


def travelling(pace: float) -> float:
    """How much the keyframes next to the first (last) given frame travel, in [0, 1]: 0 at
    a pace (m/frame) of STILL_PACE m/s or less, 1 from WALK_PACE m/s, linear between."""
    return float(np.clip((pace * FPS - STILL_PACE) / (WALK_PACE - STILL_PACE), 0.0, 1.0))


def beyond_ratio(r: float, pace: float, v: np.ndarray) -> float:
    """The scale of the turn and the steps before the first (after the last) given frame:
    the nearest span's travel ratio ``r``, lowered to ``pace / s`` when that is smaller,
    where ``pace`` is the span's keyframe displacement per frame and ``s`` the mean
    length of the model's steps ``v`` [M, 2] there (m/frame), and times
    ``travelling(pace)``. Past the keyframes the model goes back to the pace its training
    walks had; the keyframes say how fast this motion moves, so it goes on no faster than
    they do (its steps keep their shape), and not at all when they show a body that does
    not travel. No steps, or steps under 1 nanometre: ``r travelling(pace)``."""
    s = float(np.linalg.norm(v, axis=1).mean()) if len(v) else 0.0
    if s < 1e-9:
        return r * travelling(pace)
    return min(r, pace / s) * travelling(pace)


def _step(v: np.ndarray, phi: float) -> np.ndarray:
    """(vx, 0, vz) @ R_y(phi), XZ only."""
    c, s = math.cos(phi), math.sin(phi)
    # row vector (x, 0, z) @ [[c,0,s],[0,1,0],[-s,0,c]] = (x c - z s, 0, x s + z c)
    return np.array([v[0] * c - v[1] * s, v[0] * s + v[1] * c])


def _forward(phi: np.ndarray, xz: np.ndarray, w: np.ndarray, v: np.ndarray, t: int, r: float) -> None:
    """One step from t - 1 to t, the turn and the step scaled by r (the travel ratio, or 1)."""
    phi[t] = phi[t - 1] + r * 2.0 * w[t - 1]
    xz[t] = xz[t - 1] + r * _step(v[t - 1], phi[t])


def decode_root(raw: np.ndarray, given: np.ndarray, known: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(phi [N], root [N, 3], height_shift [N]) of raw (de-normalized) canonical features
    [N, 267]. ``given`` bool [N]: the given frames (their dims 0:4 are exact); ``known``
    bool [N]: the frames to decode (default all). ``root[:, 1]`` is the decoded root height
    (the model's height plus ``height_shift``); rows outside ``known`` are 0."""
    raw = np.asarray(raw, dtype=np.float64)
    n = raw.shape[0]
    if raw.ndim != 2 or raw.shape[1] != PMG_DIM:
        raise ValueError(f"expected raw features [N, {PMG_DIM}], got shape {raw.shape}")
    given = np.asarray(given, dtype=bool).reshape(n)
    known = np.ones(n, dtype=bool) if known is None else np.asarray(known, dtype=bool).reshape(n)
    if np.any(given & ~known):
        raise ValueError("every given frame must be known")
    phi = np.zeros(n)
    xz = np.zeros((n, 2))
    shift = np.zeros(n)
    height = np.zeros(n)
    for lo, hi in runs(known):
        w, v, h = _root_channels(raw, given, lo, hi)
        anchors = [t for t in range(lo, hi) if given[t]]
        if not anchors:  # text only: start at the origin, yaw 0
            phi[lo], xz[lo] = 0.0, 0.0
            for t in range(lo + 1, hi):
                _forward(phi, xz, w, v, t, 1.0)
            height[lo:hi] = h[lo:hi]
            continue
        a0 = anchors[0]
        phi[a0], xz[a0] = raw[a0, 0], raw[a0, [1, 3]]
        ratios, paces = [], []  # each span with a generated frame inside: ratio, pace
        for a, b in zip(anchors[:-1], anchors[1:]):
            # yaw: integrate, then spread the mismatch (shortest way round) over a..b
            for t in range(a + 1, b + 1):
                phi[t] = phi[t - 1] + 2.0 * w[t - 1]
            e = _wrap(raw[b, 0] - phi[b])
            span = b - a
            for t in range(a + 1, b + 1):
                phi[t] += e * (t - a) / span
            # position, with the corrected yaw: integrate, scale the steps by the travel
            # ratio (the path from a shrinks by r), spread the rest of the mismatch
            for t in range(a + 1, b + 1):
                xz[t] = xz[t - 1] + _step(v[t - 1], phi[t])
            r = travel_ratio(raw[b, [1, 3]] - raw[a, [1, 3]], xz[b] - xz[a])
            xz[a + 1:b + 1] = xz[a] + r * (xz[a + 1:b + 1] - xz[a])
            err = raw[b, [1, 3]] - xz[b]
            paired = (a > lo and given[a - 1], b + 1 < hi and given[b + 1])
            for t in range(a + 1, b + 1):
                xz[t] += err * ease((t - a) / span, paired)
            if span >= 2:
                ratios.append(r)
                paces.append(float(np.linalg.norm(raw[b, [1, 3]] - raw[a, [1, 3]])) / span)
        # beyond the given frames the nearest span's ratio scales the travel and the turn,
        # lowered so that the model's mean step there is no longer than that span's pace
        last = anchors[-1]
        r0 = beyond_ratio(ratios[0], paces[0], v[lo:a0]) if ratios else 1.0
        r1 = beyond_ratio(ratios[-1], paces[-1], v[last:hi - 1]) if ratios else 1.0
        for t in range(a0 - 1, lo - 1, -1):  # backwards from the first given frame
            phi[t] = phi[t + 1] - r0 * 2.0 * w[t]
            xz[t] = xz[t + 1] - r0 * _step(v[t], phi[t + 1])
        for t in range(last + 1, hi):  # forwards from the last given frame
            _forward(phi, xz, w, v, t, r1)
        # height: the model's channel, shifted to meet the given frames
        d = {a: float(raw[a, 2] - h[a]) for a in anchors}
        for t in range(lo, hi):
            if t <= a0:
                shift[t] = d[a0]
            elif t >= last:
                shift[t] = d[last]
        for a, b in zip(anchors[:-1], anchors[1:]):
            for t in range(a + 1, b):
                shift[t] = d[a] + (d[b] - d[a]) * (t - a) / (b - a)
        height[lo:hi] = h[lo:hi]
    root = np.zeros((n, 3))
    root[:, 0], root[:, 2] = xz[:, 0], xz[:, 1]
    root[:, 1] = np.where(known, height + shift, 0.0)
    phi = np.where(known, phi, 0.0)
    root[~known] = 0.0
    return phi, root, np.where(known, shift, 0.0)


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def ease_kinks(xz: np.ndarray, given: np.ndarray) -> np.ndarray:
    """The root's XZ path [n, 2] of one run with its velocity change at each given frame a
    that has generated frames on both sides spread over the R frames on either side, R =
    KINK_REACH or fewer so as to stop short of the given frames next to a: with
    ``dv = xz[a+1] - 2 xz[a] + xz[a-1]`` (from the path before any is spread), frames a - d
    and a + d for d = 1..R move by ``-dv/2 d (1 - S((d - 1) / R))``, S the smoothstep.
    The path still meets every keyframe, and the velocity at a is the mean of the two
    sides'. Why: each span between two keyframes scales the model's steps and spreads its
    own mismatch, so the root's pace changed in one frame at every keyframe
    (docs/default-model.md, "The root's pace through a keyframe")."""
    n = len(xz)
    out = np.array(xz, dtype=np.float64, copy=True)
    anchors = [int(a) for a in np.nonzero(given)[0]]
    for i, a in enumerate(anchors):
        if a == 0 or a == n - 1 or given[a - 1] or given[a + 1]:
            continue
        before = a - (anchors[i - 1] if i > 0 else -1)
        after = (anchors[i + 1] if i + 1 < len(anchors) else n) - a
        reach = min(before, after, KINK_REACH + 1) - 1
        dv = xz[a + 1] - 2.0 * xz[a] + xz[a - 1]
        for d in range(1, reach + 1):
            c = -0.5 * dv * d * (1.0 - _smoothstep((d - 1) / reach))
            out[a - d] += c
            out[a + d] += c
    return out


def neighbour(given: np.ndarray, a: int) -> int | None:
    """A given frame a's nearest generated neighbour in one run's mask: a+1, else a-1,
    else None."""
    n = len(given)
    if a + 1 < n and not given[a + 1]:
        return a + 1
    if a > 0 and not given[a - 1]:
        return a - 1
    return None


def anchor_poses(ric: np.ndarray, given: np.ndarray) -> np.ndarray:
    """Root-relative poses [n, 21, 3] (ric) of one run, each generated frame moved by the
    given frames' mismatches so that the motion runs through every keyframe instead of
    jumping to it. The mismatch at a given frame a with generated frames on both sides is
    its pose minus the mean of theirs: both are moved alike, so the motion passes through
    a with the model's velocity there instead of stopping at it. With one generated
    neighbour nb it is a's pose minus nb's, plus a's velocity when the frame on a's other
    side is given too (consecutive given frames, e.g. a timeline window's context, say
    how the motion moves: the neighbour continues it). It is added with weight ``1 -
    S(|t - a| / L)``, ``S(u) = u^2 (3 - 2 u)`` on [0, 1] and ``L`` the distance to the next
    (previous) given frame, POSE_FADE_OUT beyond the last (first): flat at a, so the
    correction adds no kink there, and between two given frames the weights sum to 1."""
    n = len(ric)
    out = ric.copy()
    anchors = [int(a) for a in np.nonzero(given)[0]]
    if not anchors:
        return out
    err = {}
    for a in anchors:
        sides = [t for t in (a - 1, a + 1) if 0 <= t < n and not given[t]]
        if len(sides) == 2:
            err[a] = ric[a] - 0.5 * (ric[a - 1] + ric[a + 1])
            continue
        if not sides:
            err[a] = np.zeros_like(ric[a])
            continue
        nb = sides[0]
        # a given frame on a's other side gives the motion's velocity: the neighbour
        # should continue it, not stop at a's pose
        other = 2 * a - nb
        carry = ric[a] - ric[other] if 0 <= other < n and given[other] else 0.0
        err[a] = ric[a] + carry - ric[nb]
    t = np.arange(n, dtype=np.float64)
    corr = np.zeros_like(ric)
    nxt = {a: b for a, b in zip(anchors[:-1], anchors[1:])}
    prv = {b: a for a, b in nxt.items()}
    for a in anchors:
        # to the next / previous anchor, over POSE_FADE_OUT frames beyond the ends
        after = nxt[a] - a if a in nxt else POSE_FADE_OUT
        before = a - prv[a] if a in prv else POSE_FADE_OUT
        w = 1.0 - _smoothstep(np.where(t >= a, (t - a) / after, (a - t) / before))
        corr += w[:, None, None] * err[a]
    gen = ~given
    out[gen] = ric[gen] + corr[gen]
    return out


def decode_joints(raw: np.ndarray, given: np.ndarray, known: np.ndarray | None = None) -> np.ndarray:
    """Canonical joints [N, 22, 3] (float64) of raw features [N, 267]: every joint from
    ric (dims 8:71) rotated by the decoded yaw plus the decoded root XZ (its pace eased
    through the keyframes, ``ease_kinks``), its height raised
    by the decoded height shift; joint 0 = the decoded root. Given frames are returned
    exactly as they were given (their own yaw, root and ric). Rows outside ``known``
    are 0."""
    raw = np.asarray(raw, dtype=np.float64)
    n = raw.shape[0]
    given = np.asarray(given, dtype=bool).reshape(n)
    known_m = np.ones(n, dtype=bool) if known is None else np.asarray(known, dtype=bool).reshape(n)
    phi, root, shift = decode_root(raw, given, known_m)
    for lo, hi in runs(known_m):
        root[lo:hi, 0::2] = ease_kinks(root[lo:hi, 0::2], given[lo:hi])
    # given frames: their own channels, exactly as the keyframe encoder made them
    phi = np.where(given, raw[:, 0], phi)
    root = np.where(given[:, None], raw[:, 1:4], root)
    shift = np.where(given, 0.0, shift)
    ric = raw[:, PMG_RIC].reshape(n, NUM_JOINTS - 1, 3)
    ric = ric.copy()
    for lo, hi in runs(known_m):
        ric[lo:hi] = anchor_poses(smooth_poses(ric[lo:hi], given[lo:hi]), given[lo:hi])
    body = np.einsum("tji,tik->tjk", ric, rot_y(phi))
    body[..., 0] += root[:, None, 0]
    body[..., 2] += root[:, None, 2]
    body[..., 1] += shift[:, None]
    out = np.concatenate([root[:, None], body], axis=1)
    out[~known_m] = 0.0
    return out
