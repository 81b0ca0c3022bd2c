"""Foot locking: a foot in contact with the floor stays where it was planted.

The model's foot-contact channels (267 dims 263:267: left ankle, left foot, right ankle,
right foot, 1 = contact) mark when a joint is on the floor; the positions it outputs
still slide there. Per foot joint (ankle 7/8, ball of the foot 10/11):

1. contact spans: maximal runs of frames in contact (``contacts``): the joint's channel
   is > 0.5, or the joint is within the bundle's contact height of the floor, the rule
   that labels the given frames' contacts (``pmg.motion.keyframe_raw267``). Why the
   height: the channel alone leaves a foot that skims the floor unlocked, and on clips
   the model never saw that was most of the slide (a foot under 5 cm with the channel
   off: 10% of the planted pairs, at 1.5 m/s). Except in the channel's swings
   (``swings``: at least SWING_MIN frames off, between two frames on): the model's feet
   swing low, and the height rule made two steps and the swing between them one long
   contact run, which the reach rule (step 2) then cut, so the foot slid to its next pin
   along the floor during what was a step;
1b. (``steps``, the ball's spans only; ``carve``) where a span holds two given frames (or
   has one next to it, as in step 2) whose balls stand more than STEP_MIN apart, the
   foot steps from the one to the other: ``step_count`` steps (one per STEP_MAX or
   part of it, and about one per STEP_CYCLE frames; none for a glide no faster than
   GLIDE_MAX) of STEP_FRAMES frames each, one in each equal part of the gap, where the
   model's ball moves farthest, are cut out of the span (both joints of the foot out of
   contact there) and lifted as swings are (step 6). Before, step 2's pins moved on the
   straight line from the one keyframe's ball to the other's, and the foot glided along
   the floor: on HumanML3D's clip 012314 (a tennis serve) with keyframes 2.1 to 4.3 s
   apart, at 0.4 to 1.4 m/s all the way from one to the next, where the real feet step
   (docs/default-model.md, "Steps instead of a glide");
2. each span pins the joint's XZ: at its mean XZ over the span when the span holds no
   given frame and none is next to it; else at those given frames' positions (so a
   keyframe is never moved), held before the first and after the last and moving
   linearly from one to the next (a keyframe is a pose of the user's take: where its
   feet stand is fact, and with one pin the foot jumped to each later keyframe and
   back). A given frame just before or after a span counts as next to it: pinned at
   its mean, the foot jumped from the keyframe's position to the mean in one frame, a
   hitch at the keyframe (docs/default-model.md, "Foot pins next to a keyframe").
   Heights are left as they are. (A pin at the point nearest the mean that the leg
   reaches throughout the span kept more spans whole and the slide fell, but the FID of
   text-only motions rose from 0.097 to 0.117: docs/default-model.md.) A pin the leg cannot reach from the hip at some
   frame k of its span (farther than thigh + shin for the ankle, + the foot bone for the
   ball of the foot) ends the span before k, and the rest of it is a new span from k +
   2 BLEND (the foot goes from the first pin to the next over the gap, step 3; when k
   is the span's first frame the span is halved instead): where the model
   moves the body away over a planted foot (keyframes that carry the root far) the foot
   lets go instead of dragging the leg out straight behind it;
3. the joint's XZ displacement: ``pin - p`` inside a span, 0 at every given frame (a
   keyframe is never moved); between two of these anchors at most ``2 BRIDGE`` frames
   apart (a step's swing) it goes from the one's to the other's along a smoothstep, and
   otherwise fades out from the nearer along one over ``BRIDGE`` frames (the weight w,
   1 in a span and 0 at a given frame, goes the same way). A lock that let go over 3
   frames, linearly, snapped the foot back onto the model's track after every step
   and onto the next pin before it: on pmg-quality's first replication (96 samples,
   cached, the output stages rerun) the all-joint acceleration was 5.55 / 6.06 m/s^2
   at 0 / 2 given frames against 4.16 / 4.77 with this (real 3.96), and the FID 0.097 /
   0.071 against 0.091 / 0.062;
4. the ball of the foot is locked first (steps 1-3 on its own track, ``d_foot``); the
   ankle's steps 1-3 then run on the track the ball's lock carries it to (ankle +
   ``d_foot``), so that its pins are where the ball's lock puts the heel, and its
   displacement ``d_ankle`` is on top: ``ankle target = ankle + d_foot + d_ankle``, ``foot
   target = foot + d_foot + (1 - w_foot) d_ankle`` (a ball that is not pinned follows its
   pinned ankle). Why: locked each on its own track, the two pins of one foot were often
   25 to 30 cm apart (the model's foot slides on during the stance, and the ankle's span
   comes before the ball's), a foot bone of 14 cm cannot span that, and the re-aimed foot
   bone flicked the toes up: the ball's 95th height percentile on the Bandai test takes
   (cached samples, K = 3) was 14.8 cm with the bridged lock of step 3 against 10.3 in
   the real takes and 10.4 without a lock; 11.2 with this. The FID at 2 given frames
   (pmg-quality's first replication, cached) went from 0.061 to 0.049 and the CMU
   windows' slide at K = 1 from 0.131 to 0.124 m/s; the Bandai slide rose from 0.165 to
   0.191 (real 0.214) and the all-joint acceleration from 5.40 to 5.79 m/s^2 (real
   4.25, 7.03 with the 3-frame lock). The ankle's own contact counts here only where the
   ball's is off (the heel alone on the floor); where the ball is in contact the ankle
   goes where the ball's lock carries it (``d_ankle`` is 0 there, but for the fade of
   step 3). Why: a heel span of its own, pinned at its mean or at a keyframe's ankle while
   the ball's pin moved from one keyframe's position to the next (or the reach rule sent
   it to a new pin), set the ankle up to 40 cm from where the foot bone could reach the
   pinned ball, and the re-aimed bone flipped the foot: on HumanML3D's clip 012314 with 4
   evenly spaced given frames the ball of the foot went 10.3 -> 6.7 -> 0.0 -> 7.1 cm high
   over three frames of a crouch. Measured on cached generations (K = 3, the shipped
   output stages replayed; a flip, ``pmg.evaluate.foot_flips``: a foot bone turning more
   than 30 degrees in one frame, which the real takes also do in kicks and jumps): at 4
   given frames, flips on
   012314 centred 47 -> 0 (real 4, 4 placements), 012314 over 20 placements 43 -> 1 (real
   20), the HumanML3D pair 000000 + 000612 over 10 placements 20 -> 1 (real 10), the CMU
   windows 14 -> 8 (real 78), the Bandai test takes 20 -> 21 (real 56); the ball's
   planted slide fell (Bandai 0.123 -> 0.113 m/s, real 0.214; CMU 0.039 -> 0.032, real
   0.072), the ankle's (below 10 cm) rose to about the real takes' (Bandai 0.023 -> 0.044,
   real 0.035; CMU 0.030 -> 0.045, real 0.077), joint error within 0.05 cm but 012314
   centred, 24.69 -> 23.78 cm (and 60.63 -> 60.74 at 2 given frames). On 012314 centred the
   ball's slide rose, 0.346 -> 0.456 m/s (real 0.306): the feet that flipped up before now
   stand on the floor and count as planted (docs/default-model.md);
5. two-bone IK puts the ankle on its target with the hip fixed, thigh and shin lengths
   kept and the knee in the plane of hip, target and the old knee (the knee keeps
   pointing where it pointed); the foot bone then points at its target with its length
   kept. A target out of the leg's reach is brought within it (the ankle gets as close as
   the leg allows).

6. (``lift_swings``) in each swing of the ball's channel that holds no given frame, the
   ball is raised to at least ``SWING_CLEARANCE sin(pi u)`` above the floor, the ankle by
   as much, by the IK of step 5. In the swings of text-only walks the balls of the model's
   feet peak at 7.1 / 1.9 / 8.1 / 6.6 cm (median per prompt, before the lock; the 4
   prompts x 4 seeds of ``models/scripts/walk_stance.py``), those of the real Bandai
   walks at 9.6 (1,504 swings of the clips whose caption starts with "a person walks
   forward", mirrors included; 10th percentile 6.8): a swing that low reads as a shuffle.

What the swing rule of step 1 and step 6 did (2026-12-24, the default model; before /
after): on the 16 text-only walks (walk_stance.py: "a person walks forward", "... like
an old person", "... as if exhausted", "... femininely") the planted-foot slide went from
0.48 / 0.60 / 0.28 / 0.86 to 0.33 / 0.46 / 0.33 / 0.35 m/s and the all-joint acceleration
from 7.5 / 3.9 / 6.2 / 7.1 to 5.5 / 3.7 / 5.0 / 5.7 m/s^2. On stored samples
(``models/scripts/replay_eval.py``, K = 3): the Bandai test takes' slide from 0.185 to
0.130 m/s (real 0.214), their all-joint acceleration from 5.61 to 5.01 m/s^2 (real
4.25), their joint error at 2 / 4 given frames from 15.37 / 8.29 to 15.07 / 7.92 cm; the
CMU windows' slide (4 placements) from 0.087-0.102 to 0.065-0.074 m/s (real 0.072), their
joint error unchanged to 0.02 cm; clip 012314 (20 placements) unchanged.
The swing rule alone, without the lift (and with swings from 2 frames), took the Bandai
slide to 0.298 m/s: pmg-eval counts a ball under 5 cm as planted, and the low swings
were then counted as sliding.

Bones stay rigid and frames with w = 0 for both joints of a foot are not touched. The
Rust service does the same (server/src/footlock.rs).
"""

from __future__ import annotations

import numpy as np

from .decode import runs
from .motion import FOOT_CONTACT_JOINTS

BLEND = 3  # a span cut by the reach rule goes on 2 BLEND frames after the cut
#: A run of at least this many frames with a contact channel off, between two frames with
#: it on, is a swing: the foot is in the air whatever its height (step 1, ``swings``).
SWING_MIN = 3
#: In a swing the ball of the foot clears the floor by at least SWING_CLEARANCE sin(pi u)
#: metres, u the share of the swing gone (``lift_swings``).
SWING_CLEARANCE = 0.08
#: Frames over which a lock's displacement fades out beyond a span; two anchors (span
#: frames or given frames) at most 2 BRIDGE frames apart are bridged instead.
BRIDGE = 8
CONTACT_ON = 0.5
#: A ball in contact at two given frames of one span that stand farther apart than this
#: (XZ, metres) steps from the one to the other (``steps``) ...
STEP_MIN = 0.10
#: ... in steps of at most this length: a walking stride, one foot's travel per swing ...
STEP_MAX = 1.5
#: ... and about one step in this many frames (1 s: a walking stride's period), none
#: of them shorter than STEP_LEN_MIN (metres) for it;
STEP_CYCLE = 20
STEP_LEN_MIN = 0.3
#: but a glide no faster than this (metres a frame: 0.1 m/s at 20 fps) stays: the real
#: takes' own planted feet drift as fast (pmg-eval's planted-foot slide: 0.07 to 0.31 m/s
#: on the unseen sets).
GLIDE_MAX = 0.005
#: A step's swing, in frames (0.4 s at 20 fps, a walking swing's).
STEP_FRAMES = 8
# (hip, knee, ankle, foot, contact column of ankle, contact column of foot), per leg
LEGS = ((1, 4, 7, 10, 0, 1), (2, 5, 8, 11, 2, 3))
REACH = 1.0 - 1e-6  # an ankle target is kept within this share of thigh + shin


def _given_near(given: np.ndarray, lo: int, hi: int) -> list[int]:
    """The given frames of the span lo..hi and of the frames just next to it (lo - 1, hi)."""
    return [t for t in range(max(lo - 1, 0), min(hi + 1, len(given))) if given[t]]


def _pins(p: np.ndarray, given: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """A span's pin per frame [hi - lo, 2]: the mean XZ over the span when it holds no
    given frame and none is next to it (frame lo - 1 or hi); else those given frames' XZ,
    held before the first and after the last and linear between two of them."""
    g = _given_near(given, lo, hi)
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


def _smoothstep(u: float) -> float:
    u = min(max(u, 0.0), 1.0)
    return u * u * (3.0 - 2.0 * u)


def lock_targets(p: np.ndarray, contact: np.ndarray, given: np.ndarray, hip: np.ndarray, reach: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(weight [N], XZ displacement [N, 2]) for one joint's track p [N, 3] and its contact
    channel [N] (steps 1-3, before the ankle/foot coupling); ``hip`` [N, 3] and ``reach``
    [N] for the reach rule of step 2."""
    n = len(p)
    w = np.zeros(n)
    disp = np.zeros((n, 2))
    anchor = np.asarray(given, dtype=bool).copy()  # given frames: displacement 0, weight 0
    for lo, hi, target in spans(p, contact, given, hip, reach):
        inside = ~anchor[lo:hi]
        disp[lo:hi][inside] = (target - p[lo:hi][:, [0, 2]])[inside]
        w[lo:hi][inside] = 1.0
        anchor[lo:hi] = True
    if not w.any():
        return w, disp
    idx = np.nonzero(anchor)[0]
    out_w, out_d = w.copy(), disp.copy()
    for t in np.nonzero(~anchor)[0]:
        j = int(np.searchsorted(idx, t))
        a = int(idx[j - 1]) if j > 0 else None  # the anchors before and after t
        b = int(idx[j]) if j < len(idx) else None
        if a is not None and b is not None and b - a <= 2 * BRIDGE:  # bridged
            s = _smoothstep((t - a) / (b - a))
            ka, kb = 1.0 - s, s
        else:  # faded out from the nearer (at most one is within BRIDGE frames)
            ka = 0.0 if a is None else 1.0 - _smoothstep((t - a) / (BRIDGE + 1))
            kb = 0.0 if b is None else 1.0 - _smoothstep((b - t) / (BRIDGE + 1))
        for k, src in ((ka, a), (kb, b)):
            if k > 0.0:
                out_w[t] += k * w[src]
                out_d[t] += k * disp[src]
    return out_w, out_d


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


def aim_foot(ankle: np.ndarray, target: np.ndarray, fallback: np.ndarray, length: float) -> np.ndarray:
    """The ball of the foot [3] at ``length`` from ``ankle``, toward ``target`` (along
    ``fallback`` when the target is within 1e-9 m of the ankle)."""
    f = target - ankle
    f = fallback if float(np.linalg.norm(f)) < 1e-9 else f
    return ankle + f / np.linalg.norm(f) * length


def place_leg(p: np.ndarray, leg: tuple, ankle_target: np.ndarray, foot_target: np.ndarray,
              lengths: np.ndarray) -> None:
    """One frame's leg (``leg`` a row of LEGS) put on its targets, in place on the pose
    ``p`` [22, 3] (step 5): the ankle by two-bone IK with the hip fixed, then the foot bone
    aimed at ``foot_target``; ``lengths`` [22] the frame's bone lengths."""
    hip, knee, ankle, foot = leg[:4]
    k, a = two_bone_ik(p[hip], p[knee], ankle_target, lengths[knee], lengths[ankle])
    p[foot] = aim_foot(a, foot_target, p[foot] - p[ankle], lengths[foot])
    p[knee], p[ankle] = k, a


def swings(channel: np.ndarray) -> list[tuple[int, int]]:
    """The swings [lo, hi) of one contact channel [N]: runs of at least SWING_MIN frames
    with it at most CONTACT_ON, each between two frames with it above."""
    on = np.asarray(channel, dtype=np.float64) > CONTACT_ON
    return [(lo, hi) for lo, hi in runs(~on) if lo > 0 and hi < len(on) and hi - lo >= SWING_MIN]


def _xz_distance(p: np.ndarray, a: int, b: int) -> float:
    """|p[b].xz - p[a].xz| of one joint's track p [N, 3]."""
    dx, dz = float(p[b, 0] - p[a, 0]), float(p[b, 2] - p[a, 2])
    return float(np.sqrt(dx * dx + dz * dz))


def _step_at(p: np.ndarray, s0: int, s1: int, length: int) -> int:
    """The first frame of the ``length`` frames within s0..s1 - 1 over which the track p
    [N, 3] moves farthest (XZ, from the frame before them to the frame after; the first
    such when several tie)."""
    best, at = -1.0, s0
    for s in range(s0, s1 - length + 1):
        m = _xz_distance(p, s - 1, s + length)
        if m > best:
            best, at = m, s
    return at


def step_count(distance: float, frames: int) -> int:
    """How many steps carry a ball ``distance`` metres over ``frames`` frames: none when
    that glide is no faster than GLIDE_MAX a frame, else ``max(ceil(distance / STEP_MAX),
    min(frames // STEP_CYCLE, floor(distance / STEP_LEN_MIN)))``. Why the cadence: with
    one step per 1.5 m, a foot 2 m from its next keyframe 6 s on stood still for 3 s at a
    time under a body that walks on (HumanML3D's clip 012314, 2 keyframes evenly spaced:
    joint error 61.23 cm against the glide's 60.75; with the cadence 60.84). Why the
    glide that stays: two keyframes 8 s apart with a foot 17 cm apart made it stand the
    whole way and step at the end (012314, keyframes at the clip's ends: 89.21 cm
    against 88.48)."""
    if distance / frames <= GLIDE_MAX:
        return 0
    return max(int(np.ceil(distance / STEP_MAX)),
               min(frames // STEP_CYCLE, int(np.floor(distance / STEP_LEN_MIN))))


def steps(contact: np.ndarray, joints: np.ndarray, given: np.ndarray) -> list[list[tuple[int, int]]]:
    """Per leg (``LEGS`` order), the steps [lo, hi) cut into its ball's contact spans (step
    1b). For two given frames a < b in one span of the ball's ``contact`` [N, 4] (or next
    to it, as for the pins of step 2) whose balls stand more than STEP_MIN apart (XZ):
    ``n = step_count(d, b - a)`` steps, one in each of the n equal parts of a..b, each
    ``min(STEP_FRAMES, s1 - s0)`` frames within s0 = ceil(part start) + 1 .. s1 =
    floor(part end) - 1 (none when that is under SWING_MIN), where the model's ball moves
    farthest (``_step_at``). Why: the pins of such a span move on a straight line from
    one keyframe's ball to the other's, and the foot glided along the floor at a constant
    speed where a real foot steps (module doc, step 1b)."""
    given = np.asarray(given, dtype=bool)
    joints = np.asarray(joints, dtype=np.float64)
    contact = np.asarray(contact)
    out: list[list[tuple[int, int]]] = []
    for leg in LEGS:
        foot, cf = leg[3], leg[5]
        p = joints[:, foot]
        found = []
        for lo, hi in runs(contact[:, cf] > CONTACT_ON):
            near = _given_near(given, lo, hi)
            for a, b in zip(near, near[1:]):
                d = _xz_distance(p, a, b)
                if d <= STEP_MIN:
                    continue
                n = step_count(d, b - a)
                for i in range(n):
                    s0 = int(np.ceil(a + i * (b - a) / n)) + 1
                    s1 = int(np.floor(a + (i + 1) * (b - a) / n)) - 1
                    length = min(STEP_FRAMES, s1 - s0)
                    if length >= SWING_MIN:
                        at = _step_at(p, s0, s1, length)
                        found.append((at, at + length))
        out.append(found)
    return out


def carve(contact: np.ndarray, leg_steps: list[list[tuple[int, int]]]) -> np.ndarray:
    """``contact`` [N, 4] with both joints of a leg out of contact in its ``steps``."""
    out = np.array(contact, dtype=np.float64, copy=True)
    for leg, found in zip(LEGS, leg_steps):
        for lo, hi in found:
            out[lo:hi, [leg[4], leg[5]]] = 0.0
    return out


def contacts(channels: np.ndarray, joints: np.ndarray, floor: float, contact_height) -> np.ndarray:
    """Contact [N, 4] (1.0 or the channel) of the 4 foot joints (step 1): the raw contact
    ``channels`` [N, 4], raised to 1 where the joint of ``joints`` [N, 22, 3] is less than
    ``contact_height`` [4] above ``floor``, except in the channel's swings (``swings``)."""
    channels = np.asarray(channels, dtype=np.float64)
    heights = np.asarray(joints, dtype=np.float64)[:, list(FOOT_CONTACT_JOINTS), 1] - floor
    low = heights < np.asarray(contact_height, dtype=np.float64)
    for c in range(channels.shape[1]):
        for lo, hi in swings(channels[:, c]):
            low[lo:hi, c] = False
    return np.where(low, 1.0, channels)


def lift_swings(joints: np.ndarray, channels: np.ndarray, given: np.ndarray, lengths: np.ndarray,
                floor: float, leg_steps: list[list[tuple[int, int]]] | None = None) -> np.ndarray:
    """Joints [N, 22, 3] with each foot raised in its swings (step 6): at frame t of a
    swing lo..hi of the ball's channel (``swings``; none holding a given frame) or of one
    of its leg's ``leg_steps`` (``steps``; none by default) the ball and the ankle go up by
    what the ball lacks of ``floor + SWING_CLEARANCE sin(pi u)``, ``u = (t - lo + 1) / (hi
    - lo + 1)``, by the leg IK of step 5. ``channels`` [N, 4] the raw contact channels,
    ``lengths`` [N, 22] the bone lengths."""
    out = np.array(joints, dtype=np.float64, copy=True)
    channels = np.asarray(channels, dtype=np.float64)
    given = np.asarray(given, dtype=bool)
    leg_steps = leg_steps or [[] for _ in LEGS]
    for leg, found in zip(LEGS, leg_steps):
        ankle, foot, cf = leg[2], leg[3], leg[5]
        for lo, hi in swings(channels[:, cf]) + list(found):
            if given[lo:hi].any():
                continue
            for t in range(lo, hi):
                u = (t - lo + 1) / (hi - lo + 1)
                d = floor + SWING_CLEARANCE * np.sin(np.pi * u) - out[t, foot, 1]
                if d > 0.0:
                    up = np.array([0.0, d, 0.0])
                    place_leg(out[t], leg, out[t, ankle] + up, out[t, foot] + up, lengths[t])
    return out


def lock_feet(joints: np.ndarray, contact: np.ndarray, given: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Joints [N, 22, 3] with the feet locked (module doc). ``contact`` [N, 4] from
    ``contacts``, ``given`` bool [N], ``lengths`` [N, 22] the bone lengths."""
    out = np.array(joints, dtype=np.float64, copy=True)
    contact = np.asarray(contact, dtype=np.float64)
    given = np.asarray(given, dtype=bool)
    lengths = np.asarray(lengths, dtype=np.float64)
    for row in LEGS:
        hip, knee, ankle, foot, ca, cf = row
        leg = lengths[:, knee] + lengths[:, ankle]
        wf, df = lock_targets(out[:, foot], contact[:, cf], given, out[:, hip], leg + lengths[:, foot])
        carried = out[:, ankle].copy()  # the ankle where the ball's lock carries it (step 4)
        carried[:, [0, 2]] += df
        heel = np.where(contact[:, cf] > CONTACT_ON, 0.0, contact[:, ca])  # pinned on its own: heel only
        wa, da = lock_targets(carried, heel, given, out[:, hip], leg)
        for t in np.nonzero((wa > 0) | (wf > 0))[0]:
            ta = out[t, ankle].copy()
            tf = out[t, foot].copy()
            ta[[0, 2]] += df[t] + da[t]
            tf[[0, 2]] += df[t] + (1.0 - wf[t]) * da[t]
            place_leg(out[t], row, ta, tf, lengths[t])
    return out
