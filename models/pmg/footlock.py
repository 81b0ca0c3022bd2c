"""Foot locking: a foot in contact with the floor stays where it was planted.

The model's foot-contact channels (267 dims 263:267: left ankle, left foot, right ankle,
right foot, 1 = contact) mark when a joint is on the floor; the positions it outputs
still slide there. Per foot joint (ankle 7/8, ball of the foot 10/11):

1. contact spans: maximal runs of frames in contact (``contacts``): the joint's channel
   is > 0.5, or the joint is within the bundle's contact height of the floor, the rule
   that labels the given frames' contacts (``pmg.motion.keyframe_raw267``). Why the
   height: the channel alone leaves a foot that skims the floor unlocked, and on clips
   the model never saw that was most of the slide (a foot under 5 cm with the channel
   off: 10% of the planted pairs, at 1.5 m/s);
2. each span pins the joint's XZ: at its mean XZ over the span when the span holds no
   given frame; else at the given frames' positions (so a keyframe is never moved),
   held before the first and after the last and moving linearly from one to the next
   (a keyframe is a pose of the user's take: where its feet stand is fact, and with
   one pin the foot jumped to each later keyframe and back). Heights are left as they
   are. (A pin at the point nearest the mean that the leg reaches throughout the span
   kept more spans whole and the slide fell, but the FID of text-only motions rose from
   0.097 to 0.117: docs/default-model.md.) A pin the leg cannot reach from the hip at some
   frame k of its span (farther than thigh + shin for the ankle, + the foot bone for the
   ball of the foot) ends the span before k, and the rest of it is a new span from k +
   2 BLEND (so the foot blends out of the first pin and into the next; when k is the
   span's first frame the span is halved instead): where the model
   moves the body away over a planted foot (keyframes that carry the root far) the foot
   lets go instead of dragging the leg out straight behind it;
3. a weight w per frame: 1 inside a span, falling linearly to 0 over ``BLEND`` frames
   on either side (the nearest span's pin), 0 at every given frame;
4. the joint's displacement is ``w * (pin - p)`` in XZ. An ankle that is not pinned
   follows its pinned ball of the foot and the other way round, so that the foot moves as
   one: ``ankle target = ankle + d_ankle + (1 - w_ankle) d_foot`` and likewise;
5. two-bone IK puts the ankle on its target with the hip fixed, thigh and shin lengths
   kept and the knee in the plane of hip, target and the old knee (the knee keeps
   pointing where it pointed); the foot bone then points at its target with its length
   kept. A target out of the leg's reach is brought within it (the ankle gets as close as
   the leg allows).

Bones stay rigid and frames with w = 0 for both joints of a foot are not touched. The
Rust service does the same (server/src/footlock.rs).
"""

from __future__ import annotations

import numpy as np

from .decode import runs
from .motion import FOOT_CONTACT_JOINTS

BLEND = 3  # frames over which a lock blends in before a span and out after it
CONTACT_ON = 0.5
# (hip, knee, ankle, foot, contact column of ankle, contact column of foot), per leg
LEGS = ((1, 4, 7, 10, 0, 1), (2, 5, 8, 11, 2, 3))
REACH = 1.0 - 1e-6  # an ankle target is kept within this share of thigh + shin


def _pins(p: np.ndarray, given: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """A span's pin per frame [hi - lo, 2]: the mean XZ over the span when it holds no
    given frame; else the given frames' XZ, held before the first and after the last and
    linear between two of them."""
    g = [t for t in range(lo, hi) if given[t]]
    if not g:
        return np.repeat(p[lo:hi][:, [0, 2]].mean(axis=0)[None], hi - lo, axis=0)
    t = np.arange(lo, hi)
    return np.stack([np.interp(t, g, p[g, c]) for c in (0, 2)], axis=-1)


def spans(p: np.ndarray, contact: np.ndarray, given: np.ndarray, hip: np.ndarray, reach: np.ndarray
          ) -> list[tuple[int, int, np.ndarray]]:
    """(lo, hi, pin XZ) of every contact span of one joint's track p [N, 3] (frame order),
    cut where the pin is out of reach: for the first frame k of a span with
    ``|(pin.x, p[k].y, pin.z) - hip[k]| > reach[k]``, the span lo..hi becomes lo..k and
    k + 2 BLEND..hi, with k = (lo + hi) // 2 when that frame is lo; each part (with its
    own pin) is checked again. A one-frame span is its own pin, always in reach."""
    out = []
    todo = list(reversed(runs(contact > CONTACT_ON)))
    while todo:
        lo, hi = todo.pop()
        if lo >= hi:
            continue
        pin = _pins(p, given, lo, hi)
        far = [t for t in range(lo, hi)
               if np.linalg.norm(np.array([pin[t - lo, 0], p[t, 1], pin[t - lo, 1]]) - hip[t]) > reach[t]]
        if not far:
            out.append((lo, hi, pin))
        else:  # out of reach already at its first frame: the span is too long, halve it
            k = far[0] if far[0] > lo else (lo + hi) // 2
            todo += [(k + 2 * BLEND, hi), (lo, k)]
    return out


def lock_targets(p: np.ndarray, contact: np.ndarray, given: np.ndarray, hip: np.ndarray, reach: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(weight [N], XZ displacement [N, 2]) for one joint's track p [N, 3] and its contact
    channel [N] (steps 1-4 before the ankle/foot coupling); ``hip`` [N, 3] and ``reach``
    [N] for the reach rule of step 2."""
    n = len(p)
    w = np.zeros(n)
    pin = np.zeros((n, 2))
    dist = np.full(n, np.inf)  # distance (frames) to the span that set w
    for lo, hi, target in spans(p, contact, given, hip, reach):
        for t in range(max(0, lo - BLEND), min(n, hi + BLEND)):
            d = 0 if lo <= t < hi else (lo - t if t < lo else t - hi + 1)
            if d < dist[t]:
                dist[t] = d
                w[t] = 1.0 - d / (BLEND + 1)
                pin[t] = target[min(max(t - lo, 0), hi - lo - 1)]
    w[given] = 0.0
    disp = w[:, None] * (pin - p[:, [0, 2]])
    disp[w == 0] = 0.0
    return w, disp


def two_bone_ik(hip: np.ndarray, knee: np.ndarray, target: np.ndarray, l1: float, l2: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """(knee, ankle) [3] with |knee - hip| = l1, |ankle - knee| = l2, the ankle at
    ``target`` (or as near as the leg reaches) and the knee in the plane of hip, target
    and the old knee."""
    v = target - hip
    d = float(np.linalg.norm(v))
    lo, hi = abs(l1 - l2) * (1.0 + 1e-6) + 1e-9, (l1 + l2) * REACH
    if d < 1e-9:
        return knee.copy(), target.copy()
    u = v / d
    d = min(max(d, lo), hi)
    kp = (knee - hip) - np.dot(knee - hip, u) * u  # the old knee, off the hip-target line
    nk = float(np.linalg.norm(kp))
    if nk < 1e-9:  # knee on the line: bend towards the body's forward (+Z) by default
        ref = np.array([0.0, 0.0, 1.0]) if abs(u[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        kp = ref - np.dot(ref, u) * u
        nk = float(np.linalg.norm(kp))
    kp /= nk
    a = (l1 * l1 - l2 * l2 + d * d) / (2.0 * d)
    h = float(np.sqrt(max(l1 * l1 - a * a, 0.0)))
    return hip + a * u + h * kp, hip + d * u


def contacts(channels: np.ndarray, joints: np.ndarray, floor: float, contact_height) -> np.ndarray:
    """Contact [N, 4] (1.0 or the channel) of the 4 foot joints (step 1): the raw contact
    ``channels`` [N, 4], raised to 1 where the joint of ``joints`` [N, 22, 3] is less than
    ``contact_height`` [4] above ``floor``."""
    channels = np.asarray(channels, dtype=np.float64)
    heights = np.asarray(joints, dtype=np.float64)[:, list(FOOT_CONTACT_JOINTS), 1] - floor
    return np.where(heights < np.asarray(contact_height, dtype=np.float64), 1.0, channels)


def lock_feet(joints: np.ndarray, contact: np.ndarray, given: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Joints [N, 22, 3] with the feet locked (module doc). ``contact`` [N, 4] from
    ``contacts``, ``given`` bool [N], ``lengths`` [N, 22] the bone lengths."""
    out = np.array(joints, dtype=np.float64, copy=True)
    contact = np.asarray(contact, dtype=np.float64)
    given = np.asarray(given, dtype=bool)
    lengths = np.asarray(lengths, dtype=np.float64)
    for hip, knee, ankle, foot, ca, cf in LEGS:
        leg = lengths[:, knee] + lengths[:, ankle]
        wa, da = lock_targets(out[:, ankle], contact[:, ca], given, out[:, hip], leg)
        wf, df = lock_targets(out[:, foot], contact[:, cf], given, out[:, hip], leg + lengths[:, foot])
        for t in np.nonzero((wa > 0) | (wf > 0))[0]:
            ta = out[t, ankle].copy()
            tf = out[t, foot].copy()
            ta[[0, 2]] += da[t] + (1.0 - wa[t]) * df[t]
            tf[[0, 2]] += df[t] + (1.0 - wf[t]) * da[t]
            k, a = two_bone_ik(out[t, hip], out[t, knee], ta, lengths[t, knee], lengths[t, ankle])
            f = tf - a
            nf = float(np.linalg.norm(f))
            f = (out[t, foot] - out[t, ankle]) if nf < 1e-9 else f
            out[t, knee], out[t, ankle] = k, a
            out[t, foot] = a + f / np.linalg.norm(f) * lengths[t, foot]
    return out
