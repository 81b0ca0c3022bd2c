"""From generated features to the joints and rotations a user gets: the output stages in
order (docs/contract.md section 7).

1. ``pmg.decode``: root yaw, XZ and height from the velocity channels, anchored to the
   given frames; joints from ric, smoothed over time (``pmg.smooth``); then
   ``pmg.trust``: as far as the model does not carry the keyframes' poses on, its poses
   give way to the keyframes' (their interpolation between two, beyond the ends the
   keyframe's own pose while the body stays near it); then, with the request's
   self-check (``pmg.selfcheck``), every generated frame moved by ``1 - trust`` toward the
   keyframes' interpolation;
2. ``pmg.skeleton``: IK to joint rotations, FK on the keyframes' offsets (the
   reference skeleton without keyframes);
3. ``pmg.footlock``: feet pinned while in contact: the contact channels, or a foot
   joint within the bundle's contact height of the floor outside the channels' swings
   (``foot_lock``), a foot planted at two keyframes that stand apart stepping from the
   one to the other; then each foot raised in its swings and steps to clear the floor;
4. ``pmg.floor``: the body lifted where a foot is below the floor, and a foot still
   below it next to a given frame (where the lift fades out) raised by leg IK;
5. given frames are set to the given poses exactly (the stages above reproduce them to
   round-off; this makes it exact);
6. the placement (``pmg.motion.output_placement``) to world space, and the rotations of
   the final joints (``pmg.skeleton.inverse_kinematics``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import decode, floor, footlock, selfcheck, skeleton, trust
from .motion import DEFAULT_CONTACT_HEIGHT, PMG_CONTACT, CanonicalTransform, output_placement


@dataclass
class Output:
    joints: np.ndarray  # f32 [N, 22, 3] world space (rows outside `known` are 0)
    rotations: np.ndarray  # f32 [N, 22, 4] (w, x, y, z), pmg.skeleton's layout
    offsets: np.ndarray  # f32 [N, 22, 3] the skeleton of each frame (pmg.skeleton's layout)
    placement: CanonicalTransform  # joints = placement.invert(canonical joints)


def canonical_joints(raw: np.ndarray, given: np.ndarray, known: np.ndarray | None = None,
                     foot_lock: bool = True, contact_height=DEFAULT_CONTACT_HEIGHT,
                     trust_weight: float = 1.0) -> np.ndarray:
    """Canonical joints [N, 22, 3] (float64) of raw features [N, 267] (stages 1-5);
    rows outside ``known`` are 0. ``contact_height``: the bundle's (manifest keyframe
    section); ``trust_weight``: the self-check's (1: the model's motion as it is)."""
    return _canonical(raw, given, known, foot_lock, contact_height, trust_weight)[0]


def decoded_joints(raw: np.ndarray, given: np.ndarray, known: np.ndarray, trust_weight: float = 1.0) -> np.ndarray:
    """Stage 1: canonical joints [N, 22, 3] decoded from raw features [N, 267] (float64),
    the poses given way to the keyframes' (``pmg.trust``) and moved by the self-check's
    ``trust_weight``."""
    decoded = trust.trust_poses(raw, decode.decode_joints(raw, given, known), given, known)
    return selfcheck.blend(decoded, given, known, trust_weight)


def run_stages(decoded: np.ndarray, channels: np.ndarray, given: np.ndarray, offsets: np.ndarray, level: float,
               foot_lock: bool, contact_height) -> dict[str, np.ndarray]:
    """Stages 2-4 on one run of known frames: the joints after each, in order
    (``skeleton``, with ``foot_lock`` also ``lock`` and ``swings``, then ``floor``, the
    run's output). ``channels`` [n, 4] the raw contact channels, ``offsets`` [n, 22, 3]
    the run's skeleton, ``level`` the floor (``pmg.floor.floor_level``)."""
    lengths = skeleton.bone_lengths(offsets)
    out = {"skeleton": skeleton.rebuild(decoded, offsets)[0]}
    p = out["skeleton"]
    if foot_lock:
        contact = footlock.contacts(channels, p, level, contact_height)
        steps = footlock.steps(contact, p, given)
        p = out["lock"] = footlock.lock_feet(p, footlock.carve(contact, steps), given, lengths)
        p = out["swings"] = footlock.lift_swings(p, channels, given, lengths, level, steps)
    out["floor"] = floor.plant(floor.lift(p, given, level), given, level, lengths)
    return out


def _canonical(raw, given, known, foot_lock, contact_height, trust_weight=1.0) -> tuple[np.ndarray, np.ndarray]:
    """(canonical joints [N, 22, 3], offsets [N, 22, 3]), float64."""
    raw = np.asarray(raw, dtype=np.float64)
    n = len(raw)
    given = np.asarray(given, dtype=bool).reshape(n)
    known = np.ones(n, dtype=bool) if known is None else np.asarray(known, dtype=bool).reshape(n)
    decoded = decoded_joints(raw, given, known, trust_weight)
    offsets = skeleton.frame_offsets(n, [(int(f), decoded[f]) for f in np.nonzero(given)[0]])
    level = floor.floor_level(decoded[given])
    out = np.zeros_like(decoded)
    for lo, hi in decode.runs(known):
        out[lo:hi] = run_stages(decoded[lo:hi], raw[lo:hi, PMG_CONTACT], given[lo:hi], offsets[lo:hi], level,
                                foot_lock, contact_height)["floor"]
    out[given] = decoded[given]
    return out, offsets


def output(raw: np.ndarray, given: np.ndarray, transform: CanonicalTransform, *,
           known: np.ndarray | None = None, foot_lock: bool = True,
           contact_height=DEFAULT_CONTACT_HEIGHT,
           placement: CanonicalTransform | None = None, trust_weight: float = 1.0) -> Output:
    """World joints and rotations of raw canonical features [N, 267]. ``transform`` is the
    keyframes' canonical transform; ``placement`` (when known, e.g. from an earlier stage)
    overrides the one derived here (with no given frame it is fixed by frame 0);
    ``trust_weight``: the self-check's (``pmg.selfcheck``; 1: the model's motion as it is)."""
    given = np.asarray(given, dtype=bool)
    canon, offsets = _canonical(raw, given, known, foot_lock, contact_height, trust_weight)
    if placement is None:
        placement = output_placement(transform, bool(given.any()), canon[0].astype(np.float32))
    world = placement.invert(canon).astype(np.float64)
    n = len(world)
    known_m = np.ones(n, dtype=bool) if known is None else np.asarray(known, dtype=bool).reshape(n)
    rot = np.zeros(world.shape[:-1] + (4,))
    rot[..., 0] = 1.0
    rot[known_m] = skeleton.inverse_kinematics(world[known_m])
    world[~known_m] = 0.0
    return Output(joints=world.astype(np.float32), rotations=rot.astype(np.float32),
                  offsets=offsets.astype(np.float32), placement=placement)
