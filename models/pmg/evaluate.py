"""Does the model work? Figures on held-out clips (the test split), for a bundle (its ONNX
graphs, what ships) or a training checkpoint (PyTorch, during training).

    pmg-eval --bundle models/bundles/default --write-manifest --results docs/results.md
    pmg-eval --checkpoint models/runs/bandai/checkpoint.pt --data models/data/bandai

Figures (every definition is in docs/results.md, which this script writes):

- keyframe error: joint distance between the output and the given poses at the given frames
  (max and mean, metres);
- MPJPE (metres, world space) against the real clip at the frames that were not given, with
  1, 2, 4 and 8 given frames (at seeded random positions, or spread evenly with
  ``--placement``), for each K of ``--stages``, with two
  trivial baselines from the same given frames (hold the nearest given pose; linear
  interpolation between given poses);
- transition at given frames: joint displacement between a given frame and its neighbours
  (a pop at a keyframe shows up here), generated and real;
- foot skating: weighted mean horizontal foot speed near the floor, and the skating ratio,
  for the generated motions and for the real clips;
- text control, from one standing pose at frame 0: "a person walks forward" against "a person
  waves the right hand" (root travel), "a person raises the left hand" against "a person
  raises the right hand" (which wrist is higher when a wrist is highest), over several seeds;
- motion quality (issue 9), for every setting and row (PMG at each K, hold, lerp) and for the
  real takes: root and all-joint acceleration, planted-foot slide speed and the share of
  planted frame pairs sliding over 0.5 m/s, bone-length variation, lowest foot height, the
  largest keyframe error;
- text-only travel of the walk prompts (120 frames, no keyframe, K = 3): root travel and
  path length per seed;
- one picture (PNG): root paths seen from above and foot heights over time, model vs real
  vs lerp, for a few test takes;
- a "Done when" block: each criterion of issue 9 with its measured value and whether it holds.

The motion goes through the public generation path (``EvalModel.generate``:
``pmg.sampler.generate_bundle`` / ``generate_with``), so the output stages (decoding,
skeleton, foot locking) are evaluated as they ship.

The metric functions are plain numpy on joints [N, 22, 3] (metres, +Y up, 20 fps) and are
tested on constructed motions (tests/test_evaluate.py).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import platform
import re
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from pmg import motion as M
from pmg.floor import FEET

__all__ = [
    "FORMAT",
    "FOOT_JOINTS",
    "SKATE_HEIGHT",
    "SKATE_DISTANCE",
    "CONTROL_PROMPTS",
    "joint_errors",
    "mpjpe",
    "root_relative",
    "keyframe_error",
    "hold_baseline",
    "lerp_baseline",
    "transition_jump",
    "foot_skating_sums",
    "foot_skating",
    "root_travel",
    "wrist_lift",
    "PLANT_HEIGHT",
    "SLIDE_SPEED",
    "LOW_FOOT_JOINTS",
    "BONES",
    "WALK_PROMPT",
    "acceleration_sums",
    "mean_acceleration",
    "root_acceleration",
    "joint_acceleration",
    "planted_slide_sums",
    "planted_foot_slide",
    "bone_length_variation",
    "bone_variation",
    "lowest_foot_height",
    "mean_lowest_foot",
    "foot_lift",
    "foot_flips",
    "path_length",
    "motion_quality",
    "walk_prompts",
    "write_figure",
    "render_done_when",
    "EvalModel",
    "load_model",
    "TestClip",
    "load_clips",
    "standing_pose",
    "evaluate",
    "render_results",
    "write_manifest_evaluation",
    "main",
]

FORMAT = "pmg-eval/2"  # 2: given_8, quality, text_travel, figure, done_when
FPS = M.FPS
LEFT_WRIST, RIGHT_WRIST = 20, 21
FOOT_JOINTS = (10, 11)  # left_foot, right_foot (the ball of the foot; HumanML3D's foot joints)
SKATE_HEIGHT = 0.05  # m: a foot joint counts as near the floor below this height
SKATE_DISTANCE = 0.025  # m per frame (0.5 m/s at 20 fps): a near-floor foot moving more is skating
GIVEN_COUNTS = (1, 2, 4, 8)

# Text control prompts, in the words of the caption vocabulary (docs/data.md section 6).
CONTROL_PROMPTS = {
    "walk": "a person walks forward",
    "wave": "a person waves the right hand",
    "raise_left": "a person raises the left hand",
    "raise_right": "a person raises the right hand",
}


# --------------------------------------------------------------------------------------------
# metrics (numpy, joints [N, 22, 3])
# --------------------------------------------------------------------------------------------


def _joints(x, name: str = "joints") -> np.ndarray:
    j = np.asarray(x, dtype=np.float64)
    if j.ndim != 3 or j.shape[1:] != (M.NUM_JOINTS, 3):
        raise ValueError(f"{name} must be [N, 22, 3], got shape {j.shape}")
    return j


def joint_errors(pred, real) -> np.ndarray:
    """Euclidean distance per joint [..., 22] between two pose arrays [..., 22, 3]."""
    p, r = np.asarray(pred, np.float64), np.asarray(real, np.float64)
    if p.shape != r.shape:
        raise ValueError(f"shapes differ: {p.shape} and {r.shape}")
    return np.linalg.norm(p - r, axis=-1)


def mpjpe(pred, real, frames: Sequence[int] | None = None) -> float:
    """Mean per-joint position error (m): the mean over the chosen frames (all when None) and
    the 22 joints of |pred - real|, no alignment (world space)."""
    p, r = _joints(pred, "pred"), _joints(real, "real")
    if frames is not None:
        idx = np.asarray(list(frames), dtype=np.int64)
        if len(idx) == 0:
            raise ValueError("mpjpe over no frames")
        p, r = p[idx], r[idx]
    return float(joint_errors(p, r).mean())


def root_relative(joints) -> np.ndarray:
    """Joints [..., 22, 3] minus their root (joint 0), all three axes: the pose without the
    trajectory (no rotation is removed)."""
    j = np.asarray(joints, dtype=np.float64)
    return j - j[..., :1, :]


def keyframe_error(joints, keyframes) -> tuple[float, float]:
    """(max, mean) joint distance (m) between the output ``joints`` [N, 22, 3] and the given
    poses ``keyframes`` [(frame, joints [22, 3]), ...] at their frames."""
    j = _joints(joints)
    if not keyframes:
        raise ValueError("keyframe_error needs at least one keyframe")
    e = np.stack([joint_errors(j[int(f)], np.asarray(p, np.float64)) for f, p in keyframes])
    return float(e.max()), float(e.mean())


def _given(n_frames: int, frames, poses) -> tuple[np.ndarray, np.ndarray]:
    f = np.asarray(list(frames), dtype=np.int64)
    p = np.asarray(poses, dtype=np.float64)
    if len(f) == 0:
        raise ValueError("a baseline needs at least one given frame")
    if p.shape != (len(f), M.NUM_JOINTS, 3):
        raise ValueError(f"given poses must be [{len(f)}, 22, 3], got {p.shape}")
    if f.min() < 0 or f.max() >= n_frames or len(set(f.tolist())) != len(f):
        raise ValueError(f"given frames {f.tolist()} must be distinct and in [0, {n_frames})")
    order = np.argsort(f)
    return f[order], p[order]


def hold_baseline(n_frames: int, frames, poses) -> np.ndarray:
    """[N, 22, 3]: every frame takes the given pose nearest in time (the earlier on a tie)."""
    f, p = _given(n_frames, frames, poses)
    t = np.arange(n_frames)
    nearest = np.argmin(np.abs(t[:, None] - f[None, :]), axis=1)  # argmin keeps the first: earlier
    return p[nearest].astype(np.float32)


def lerp_baseline(n_frames: int, frames, poses) -> np.ndarray:
    """[N, 22, 3]: joint positions linearly interpolated in time between consecutive given
    poses; before the first / after the last given frame the pose is held."""
    f, p = _given(n_frames, frames, poses)
    return M.interpolate_held(n_frames, f, p).astype(np.float32)


def transition_jump(joints, frames) -> tuple[float, int]:
    """(mean joint displacement in metres, number of pairs) between each given frame and each
    of its neighbours (g-1, g+1) that exists and is not itself given: how far the motion
    jumps into and out of a keyframe in one frame."""
    j = _joints(joints)
    given = set(int(g) for g in frames)
    d = []
    for g in sorted(given):
        for h in (g - 1, g + 1):
            if 0 <= h < len(j) and h not in given:
                d.append(joint_errors(j[g], j[h]).mean())
    return (float(np.mean(d)) if d else float("nan")), len(d)


def foot_skating_sums(joints, fps: float = FPS, height: float = SKATE_HEIGHT,
                      distance: float = SKATE_DISTANCE, feet: Sequence[int] = FOOT_JOINTS) -> dict:
    """The sums behind :func:`foot_skating` for one motion (so that several motions pool
    exactly). Per frame pair (t, t+1) and foot joint: horizontal (XZ) displacement ``d`` (m),
    height ``h`` = the mean y of the two frames, weight ``w = clip(2 - 2**(h / height), 0, 1)``
    (1 on the floor, 0 at ``height`` and above)."""
    j = _joints(joints)
    if len(j) < 2:
        raise ValueError("foot skating needs at least 2 frames")
    p = j[:, list(feet)]  # [N, F, 3]
    d = np.linalg.norm(p[1:, :, [0, 2]] - p[:-1, :, [0, 2]], axis=-1)  # [N-1, F]
    h = 0.5 * (p[1:, :, 1] + p[:-1, :, 1])
    w = np.clip(2.0 - np.power(2.0, h / height), 0.0, 1.0)
    low = (p[1:, :, 1] < height) & (p[:-1, :, 1] < height)  # both frames near the floor
    skating = (low & (d > distance)).any(axis=1)  # [N-1]: some foot skates in this pair
    return {"weighted_speed": float((w * d).sum() * fps), "weight": float(w.sum()),
            "skating_pairs": int(skating.sum()), "pairs": int(len(d)),
            "low_foot_pairs": int(low.sum()), "foot_pairs": int(low.size)}


def foot_skating(motions, fps: float = FPS, height: float = SKATE_HEIGHT,
                 distance: float = SKATE_DISTANCE) -> dict:
    """Foot skating of one motion [N, 22, 3] or pooled over a list of them:

    - ``skate_speed`` (m/s): ``sum(w * d) * fps / sum(w)`` over every foot and frame pair, the
      mean horizontal foot speed near the floor, weighted by closeness to the floor (NaN when
      no foot comes near the floor);
    - ``skate_ratio``: the fraction of frame pairs in which some foot is below ``height`` in
      both frames and moves more than ``distance`` horizontally;
    - ``near_floor``: the fraction of foot x frame pairs below ``height`` in both frames.
    """
    if isinstance(motions, np.ndarray) and motions.ndim == 3:
        motions = [motions]
    s = {"weighted_speed": 0.0, "weight": 0.0, "skating_pairs": 0, "pairs": 0, "low_foot_pairs": 0, "foot_pairs": 0}
    for m in motions:
        for k, v in foot_skating_sums(m, fps, height, distance).items():
            s[k] += v
    if s["pairs"] == 0:
        raise ValueError("foot skating of no motion")
    return {
        "skate_speed": s["weighted_speed"] / s["weight"] if s["weight"] > 0 else float("nan"),
        "skate_ratio": s["skating_pairs"] / s["pairs"],
        "near_floor": s["low_foot_pairs"] / s["foot_pairs"],
        "frame_pairs": s["pairs"],
    }


def root_travel(joints) -> float:
    """Horizontal (XZ) distance (m) of the root (joint 0) from the first to the last frame."""
    j = _joints(joints)
    return float(np.linalg.norm(j[-1, 0, [0, 2]] - j[0, 0, [0, 2]]))


def wrist_lift(joints, left: int = LEFT_WRIST, right: int = RIGHT_WRIST) -> tuple[float, int]:
    """(y_left - y_right in metres, frame) at the frame where the higher of the two wrists is
    highest (the peak of a hand raise). Positive: the left wrist is the raised one. The
    frame is chosen by the higher wrist, whichever it is, so a motion that raises neither hand
    gives a value around 0 of either sign, not a positive bias."""
    j = _joints(joints)
    yl, yr = j[:, left, 1], j[:, right, 1]
    t = int(np.argmax(np.maximum(yl, yr)))
    return float(yl[t] - yr[t]), t


# --- motion quality (issue 9): what an animator sees in the motion itself -----------------------

PLANT_HEIGHT = 0.05  # m: a foot joint below this height in two consecutive frames is planted
SLIDE_SPEED = 0.5  # m/s: a planted foot moving faster than this is sliding
LOW_FOOT_JOINTS = FEET  # ankles and feet: the lowest of them is where the motion meets the floor (pmg.floor's)
FOOT_BONES = ((7, 10), (8, 11))  # ankle -> ball of the foot, left and right
FLIP_DEGREES = 30.0  # a foot bone turning more than this in one frame (600 deg/s at 20 fps) flips
BONES = tuple((M.PARENTS[j], j) for j in range(1, M.NUM_JOINTS))  # 21 bones, parent -> joint
WALK_PROMPT = "a person walks forward"
TRAVEL_RANGE = (3.0, 12.0)  # m: what the issue wants of a 120-frame WALK_PROMPT
BONE_VARIATION_LIMIT = 0.005  # std/mean: 0.5 %
KEYFRAME_LIMIT = 1e-4  # m


def _motion_list(motions) -> list[np.ndarray]:
    if isinstance(motions, np.ndarray) and motions.ndim == 3:
        motions = [motions]
    out = [_joints(m) for m in motions]
    if not out:
        raise ValueError("no motion")
    return out


def acceleration_sums(joints, fps: float = FPS, joints_idx: Sequence[int] | None = None) -> tuple[float, int]:
    """(sum, count) of ``|p[t+1] - 2 p[t] + p[t-1]| * fps^2`` (m/s^2) over the inner frames t
    and the chosen joints (all when None) of one motion [N, 22, 3]."""
    j = _joints(joints)
    if joints_idx is not None:
        j = j[:, list(joints_idx)]
    if len(j) < 3:
        return 0.0, 0
    a = np.linalg.norm(j[2:] - 2.0 * j[1:-1] + j[:-2], axis=-1) * fps * fps
    return float(a.sum()), int(a.size)


def mean_acceleration(motions, fps: float = FPS, joints_idx: Sequence[int] | None = None) -> float:
    """Mean acceleration magnitude (m/s^2) over the inner frames, the chosen joints and all the
    motions (pooled: every frame counts once). ``joints_idx=(0,)``: the root; None: all 22."""
    s = n = 0
    for m in _motion_list(motions):
        a, c = acceleration_sums(m, fps, joints_idx)
        s += a
        n += c
    return s / n if n else float("nan")


def root_acceleration(motions, fps: float = FPS) -> float:
    """Mean root (joint 0) acceleration (m/s^2), see :func:`mean_acceleration`."""
    return mean_acceleration(motions, fps, (0,))


def joint_acceleration(motions, fps: float = FPS) -> float:
    """Mean acceleration (m/s^2) over all 22 joints, see :func:`mean_acceleration`."""
    return mean_acceleration(motions, fps, None)


def planted_slide_sums(joints, fps: float = FPS, height: float = PLANT_HEIGHT, fast: float = SLIDE_SPEED,
                       feet: Sequence[int] = FOOT_JOINTS) -> dict:
    """Per foot and pair of consecutive frames where that foot is below ``height`` in both
    frames (a planted pair): the sum of horizontal (XZ) speeds (m/s), the number of planted
    pairs, and how many of them are faster than ``fast`` (m/s)."""
    j = _joints(joints)
    p = j[:, list(feet)]  # [N, F, 3]
    if len(p) < 2:
        return {"speed_sum": 0.0, "planted": 0, "fast": 0}
    v = np.linalg.norm(p[1:, :, [0, 2]] - p[:-1, :, [0, 2]], axis=-1) * fps  # [N-1, F]
    low = (p[1:, :, 1] < height) & (p[:-1, :, 1] < height)
    return {"speed_sum": float(v[low].sum()), "planted": int(low.sum()), "fast": int((v[low] > fast).sum())}


def planted_foot_slide(motions, fps: float = FPS, height: float = PLANT_HEIGHT, fast: float = SLIDE_SPEED,
                       feet: Sequence[int] = FOOT_JOINTS) -> dict:
    """Planted-foot slide of one motion or pooled over several: ``speed`` (m/s), the mean
    horizontal speed of a planted foot (NaN when no foot is ever planted); ``share_fast``, the
    fraction of planted pairs faster than ``fast``; ``planted_pairs``, how many there are."""
    s = {"speed_sum": 0.0, "planted": 0, "fast": 0}
    for m in _motion_list(motions):
        for k, v in planted_slide_sums(m, fps, height, fast, feet).items():
            s[k] += v
    n = s["planted"]
    return {"speed": s["speed_sum"] / n if n else float("nan"),
            "share_fast": s["fast"] / n if n else float("nan"), "planted_pairs": n}


def bone_length_variation(joints) -> np.ndarray:
    """[21]: per bone (parent -> joint, :data:`BONES`), std / mean of its length over the
    frames of one motion [N, 22, 3] (population std; 0 for a rigid skeleton)."""
    j = _joints(joints)
    lens = M.bone_lengths(j)[:, 1:]  # [N, 21], the bones in joint order 1..21
    mean = lens.mean(axis=0)
    return np.where(mean > 0, lens.std(axis=0) / np.where(mean > 0, mean, 1.0), 0.0)


def bone_variation(motions) -> float:
    """Mean over bones and motions of :func:`bone_length_variation` (a fraction: 0.005 is
    0.5 %); every motion counts once, whatever its length."""
    return float(np.mean([bone_length_variation(m).mean() for m in _motion_list(motions)]))


def lowest_foot_height(joints, feet: Sequence[int] = LOW_FOOT_JOINTS) -> float:
    """The lowest y (m) of the ankle and foot joints over the motion: about 0 for a motion on
    the floor, above it for a floating one, below it for one sinking into the floor."""
    return float(_joints(joints)[:, list(feet), 1].min())


def mean_lowest_foot(motions) -> float:
    """:func:`lowest_foot_height` averaged over the motions (m)."""
    return float(np.mean([lowest_foot_height(m) for m in _motion_list(motions)]))


def foot_lift(motions, feet: Sequence[int] = FOOT_JOINTS, q: float = 95.0) -> float:
    """The ``q``-th percentile (m) of the heights of the balls of the feet over every frame of
    the motions, pooled: how high the feet swing. A foot bone that an output stage re-aims
    badly flicks the toes up and shows here (14.8 cm against the real takes' 10.3 on the
    Bandai test takes, before the foot lock put the ankle on the ball's track)."""
    return float(np.percentile(np.concatenate([_joints(m)[:, list(feet), 1].reshape(-1)
                                               for m in _motion_list(motions)]), q))


def foot_flips(motions, degrees: float = FLIP_DEGREES) -> float:
    """The share (percent) of frame pairs and feet, pooled over the motions, in which the foot
    bone (ankle -> ball, :data:`FOOT_BONES`) turns by more than ``degrees``: a foot that an
    output stage re-aims badly flips from one frame to the next (the real takes do it too,
    in kicks and jumps)."""
    turned = pairs = 0
    for m in _motion_list(motions):
        v = np.stack([m[:, b] - m[:, a] for a, b in FOOT_BONES], axis=1)  # [N, 2, 3]
        v = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)
        cos = np.clip((v[1:] * v[:-1]).sum(-1), -1.0, 1.0)
        turned += int((cos < np.cos(np.radians(degrees))).sum())
        pairs += cos.size
    return 100.0 * turned / pairs if pairs else float("nan")


def path_length(joints) -> float:
    """Length (m) of the root's horizontal (XZ) path: the sum of its per-frame steps."""
    r = _joints(joints)[:, 0, [0, 2]]
    return float(np.linalg.norm(np.diff(r, axis=0), axis=-1).sum())


def motion_quality(motions, fps: float = FPS) -> dict:
    """The quality figures of a set of motions, JSON-ready (None where undefined): root and
    all-joint acceleration (m/s^2), planted-foot slide speed (m/s) and share over
    :data:`SLIDE_SPEED`, bone-length variation (percent), lowest foot height (m), foot lift
    (m, :func:`foot_lift`), foot flips (percent, :func:`foot_flips`)."""
    ms = _motion_list(motions)
    sl = planted_foot_slide(ms, fps)
    return {"motions": len(ms),
            "root_accel_mps2": _r(root_acceleration(ms, fps)),
            "joint_accel_mps2": _r(joint_acceleration(ms, fps)),
            "slide_speed_mps": _r(sl["speed"]), "slide_share": _r(sl["share_fast"]),
            "planted_pairs": sl["planted_pairs"],
            "bone_variation_pct": _r(100.0 * bone_variation(ms)),
            "lowest_foot_m": _r(mean_lowest_foot(ms)),
            "foot_lift_m": _r(foot_lift(ms)),
            "foot_flips_pct": _r(foot_flips(ms))}


# --------------------------------------------------------------------------------------------
# the model: a bundle (ONNX Runtime) or a checkpoint (PyTorch)
# --------------------------------------------------------------------------------------------


@dataclass
class EvalModel:
    source: str  # "bundle" | "checkpoint"
    path: str
    model_id: str
    runner: object  # pmg.sampler.GraphRunner
    mean: np.ndarray
    std: np.ndarray
    contact_height: np.ndarray
    min_frames: int
    max_frames: int
    defaults: dict  # stages, steps, guidance
    info: dict  # what the output records about the model
    data_hint: str | None = None  # the training data root, if recorded
    self_check: bool = True  # pmg.selfcheck on every generation, as the service does (--no-self-check: off)

    def generate(self, text: str, n_frames: int, keyframes, stages: int, steps: int, guidance: float,
                 seed: int) -> np.ndarray:
        import torch

        from pmg.sampler import generate_bundle, generate_with

        g = torch.Generator().manual_seed(int(seed))
        if self.source == "bundle":  # the shipped path: ONNX graphs, the manifest's mean/std/contacts
            res = generate_bundle(self.runner, text, n_frames, keyframes, stages=stages, steps=steps,
                                  guidance=guidance, generator=g, self_check=self.self_check)
        else:
            res = generate_with(self.runner, text, n_frames, keyframes, self.mean, self.std, self.contact_height,
                                stages=stages, steps=steps, guidance=guidance, generator=g,
                                self_check=self.self_check)
        return res.joints


def _bundle_model(path: str, int8: bool, threads: int | None) -> EvalModel:
    from pmg.bundle import load_bundle
    from pmg.sampler import OrtRunner

    b = load_bundle(path)
    m = b.manifest
    runner = OrtRunner(b, int8=int8, threads=threads or None)
    tr = m.get("training", {}) or {}
    info = {"source": "bundle", "path": str(path), "model_id": b.model_id, "int8": bool(int8),
            "training_steps": tr.get("steps"), "checkpoint_sha256": tr.get("checkpoint_sha256"),
            "text_encoder": m["text_encoder"]["kind"], "parameters": m["model"].get("parameters"),
            "data": m.get("data", {}).get("name")}
    data = tr.get("data") if isinstance(tr.get("data"), str) else None
    return EvalModel("bundle", str(path), b.model_id, runner, b.mean, b.std, b.contact_height,
                     int(m["motion"]["min_frames"]), int(m["motion"]["max_frames"]), dict(m["defaults"]), info, data)


def _checkpoint_model(path: str, clip_checkpoint: str | None) -> EvalModel:
    import torch

    from pmg.bundle import sha256_file
    from pmg.config import TextConfig
    from pmg.model import load_checkpoint
    from pmg.sampler import TorchRunner
    from pmg.text import load_text_encoder

    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    config, model = load_checkpoint(path)
    tc = TextConfig(**config.get("text", {}))
    kw = tc.encoder_kwargs()
    if tc.kind == "clip-vit-b32":
        kw["checkpoint"] = clip_checkpoint or tc.checkpoint
        if not kw["checkpoint"]:
            raise SystemExit("this checkpoint uses the CLIP text encoder: pass --clip-checkpoint PATH")
    enc = load_text_encoder(tc.kind, **kw)
    norm = ckpt.get("normalization")
    if not norm:
        raise SystemExit(f"{path}: the checkpoint has no 'normalization' (mean/std)")
    prov = ckpt.get("provenance", {}) or {}
    step = int(ckpt.get("step", prov.get("steps", 0)) or 0)
    name = config.get("name", "run")
    mid = f"pmg-{name}@step{step}"
    info = {"source": "checkpoint", "path": str(path), "model_id": mid, "training_steps": step,
            "checkpoint_sha256": sha256_file(path), "text_encoder": tc.kind,
            "parameters": int(sum(p.numel() for p in model.parameters())), "weights": "ema"}
    max_frames = min(196, int(model.config.max_position))
    data = prov.get("data") if isinstance(prov.get("data"), str) else None
    return EvalModel("checkpoint", str(path), mid, TorchRunner(model.float(), enc.float()),
                     np.asarray(norm["mean"], np.float32), np.asarray(norm["std"], np.float32),
                     np.asarray(ckpt.get("contact_height") or M.DEFAULT_CONTACT_HEIGHT, np.float32),
                     40, max_frames, {"stages": 3, "steps": 10, "guidance": 3.0}, info, data)


def load_model(bundle: str | None = None, checkpoint: str | None = None, *, int8: bool = False,
               threads: int | None = None, clip_checkpoint: str | None = None) -> EvalModel:
    if (bundle is None) == (checkpoint is None):
        raise ValueError("give exactly one of bundle and checkpoint")
    if bundle is not None:
        return _bundle_model(bundle, int8, threads)
    return _checkpoint_model(checkpoint, clip_checkpoint)


# --------------------------------------------------------------------------------------------
# held-out clips
# --------------------------------------------------------------------------------------------


@dataclass
class TestClip:
    id: str
    joints: np.ndarray  # f32 [N, 22, 3] world (the dataset's canonical frame)
    caption: str


def load_clips(root: str | Path, split: str, n_clips: int, min_frames: int, max_frames: int,
               seed: int) -> tuple[list[TestClip], int]:
    """(clips, number eligible): ``n_clips`` clips of the split with ``min_frames <= N <=
    max_frames`` feature frames, drawn without replacement with ``default_rng(seed)`` from the
    eligible ids in sorted order (all of them when there are fewer), returned in id order.
    Joints: ``new_joints/<id>.npy`` (else hml_to_joints of the features); caption: the first
    line of ``texts/<id>.txt``."""
    from pmg.data import load_features, read_captions, read_split

    root = Path(root)
    ids = sorted(set(read_split(root, split)))
    lengths = {}
    for cid in ids:
        p = root / "new_joint_vecs" / f"{cid}.npy"
        lengths[cid] = int(np.load(p, mmap_mode="r").shape[0]) if p.is_file() else 0
    ok = [c for c in ids if min_frames <= lengths[c] <= max_frames]
    if not ok:
        raise SystemExit(f"{root / (split + '.txt')}: no clip with {min_frames}..{max_frames} frames")
    rng = np.random.default_rng(seed)
    pick = sorted(rng.choice(len(ok), size=min(n_clips, len(ok)), replace=False).tolist())
    out = []
    for k in pick:
        cid = ok[k]
        jp = root / "new_joints" / f"{cid}.npy"
        j = np.load(jp).astype(np.float32) if jp.is_file() else None
        if j is None or j.shape != (lengths[cid], M.NUM_JOINTS, 3):
            j = M.hml_to_joints(load_features(root / "new_joint_vecs" / f"{cid}.npy"))
        out.append(TestClip(cid, j, read_captions(root / "texts" / f"{cid}.txt")[0].text))
    return out, len(ok)


def standing_pose(clips: Sequence[TestClip], window: int = 5) -> tuple[str, np.ndarray]:
    """(clip id, pose [22, 3]) of frame 0 of the clip whose first ``window`` frames move
    least (mean joint displacement per frame): a standing start."""
    best = None
    for c in clips:
        w = min(window, len(c.joints) - 1)
        s = float(joint_errors(c.joints[1:w + 1], c.joints[:w]).mean())
        if best is None or s < best[0]:
            best = (s, c)
    return best[1].id, best[1].joints[0].astype(np.float32)


def _derive(*keys: int) -> int:
    return int(np.random.SeedSequence([int(k) for k in keys]).generate_state(1)[0])


#: How the given frames are placed in a test clip (``--placement``): "random", seeded by
#: (seed, clip index, count); "ends", evenly spaced from the first frame to the last (only
#: in-betweening); "centred", the centres of ``count`` equal parts of the clip (in-betweening
#: and half a part beyond each end). A caller's keyframes are often spread like the last
#: two, and interpolation is hardest to beat there: no frame lies far beyond a keyframe.
PLACEMENTS = ("random", "ends", "centred")


def given_frames(n_frames: int, count: int, seed: int, clip_index: int, placement: str = "random") -> list[int]:
    """``count`` distinct frames of [0, n_frames) placed as ``placement`` says (:data:`PLACEMENTS`)."""
    if placement == "random":
        rng = np.random.default_rng([seed, clip_index, count])
        return sorted(rng.choice(n_frames, size=count, replace=False).tolist())
    if count > n_frames:
        raise ValueError(f"{count} given frames in {n_frames}")
    if placement == "ends":  # spaced >= 1 frame apart (count <= n_frames): distinct after rounding
        return [int(round(x)) for x in np.linspace(0, n_frames - 1, count)]
    if placement == "centred":
        return [int((i + 0.5) * n_frames / count) for i in range(count)]
    raise ValueError(f"placement {placement!r}: one of {', '.join(PLACEMENTS)}")


# --------------------------------------------------------------------------------------------
# the run
# --------------------------------------------------------------------------------------------


def _r(x, nd: int = 4):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return None
    return round(float(x), nd)


def walk_prompts(root: str | Path, limit: int = 4) -> list[str]:
    """The text-only travel prompts: :data:`WALK_PROMPT` first, then the most frequent other
    captions of the dataset's ``texts/`` that start with "a person walks" (ties in alphabetical
    order), ``limit`` prompts in all."""
    from collections import Counter

    from pmg.data import read_captions

    counts: Counter = Counter()
    tdir = Path(root) / "texts"
    for p in sorted(tdir.glob("*.txt")) if tdir.is_dir() else ():
        try:
            caps = read_captions(p)
        except Exception:  # a malformed file is the data checker's business, not this list's
            continue
        for c in caps:
            t = " ".join(c.text.strip().lower().split())
            if t.startswith("a person walks") and t != WALK_PROMPT:
                counts[t] += 1
    extra = [t for t, _ in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))]
    return [WALK_PROMPT, *extra][:max(1, int(limit))]


def _figure_clips(clips: Sequence[TestClip], n: int) -> list[int]:
    """Indices of ``n`` evaluated clips for the picture, in clip order: half (rounded up) whose
    real root path turns most (path length minus straight-line travel), the rest whose path is
    longest among the others (the picture shows paths: still clips would show dots)."""
    idx = list(range(len(clips)))
    turn = sorted(idx, key=lambda i: (-(path_length(clips[i].joints) - root_travel(clips[i].joints)), i))
    pick = turn[:(n + 1) // 2]
    rest = sorted((i for i in idx if i not in pick), key=lambda i: (-path_length(clips[i].joints), i))
    return sorted(pick + rest[:n - len(pick)])


def write_figure(path: str | Path, runs: Sequence[dict], fps: float = FPS) -> Path:
    """One PNG: per run (a test take), the root path seen from above (X right, Z up) and the
    foot heights (joints 10, 11) over time, for the model, the real take and lerp; the given
    frames are marked. ``runs``: dicts with id, caption, frames, real, model, lerp, label."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(runs)
    fig, axes = plt.subplots(3, n, figsize=(4.2 * n, 10.5), squeeze=False,
                             gridspec_kw={"height_ratios": [1.4, 1.0, 1.0]})
    styles = (("real", "real take", "black", "-", 1.6), ("model", None, "tab:blue", "-", 1.3),
              ("lerp", "lerp", "tab:orange", "--", 1.3))
    feet = ((FOOT_JOINTS[0], "left foot"), (FOOT_JOINTS[1], "right foot"))
    for c, run in enumerate(runs):
        top = axes[0][c]
        frames = list(run["frames"])
        for key, label, color, ls, lw in styles:
            j = np.asarray(run[key], np.float64)
            top.plot(j[:, 0, 0], j[:, 0, 2], ls, color=color, lw=lw + 0.3, label=label or run["label"])
            top.plot(j[0, 0, 0], j[0, 0, 2], "o", color=color, ms=4, mfc="white")  # the start
            t = np.arange(len(j)) / fps
            for r, (fj, _) in enumerate(feet):
                axes[1 + r][c].plot(t, j[:, fj, 1], ls, color=color, lw=lw)
        real = np.asarray(run["real"], np.float64)
        top.plot(real[frames, 0, 0], real[frames, 0, 2], "D", color="tab:red", ms=7, mfc="none", mew=1.8,
                 label="given frames", zorder=5)
        top.set_aspect("equal", adjustable="datalim")
        top.set_xlabel("x (m)")
        top.set_ylabel("z (m)")
        cap = run["caption"] if len(run["caption"]) <= 44 else run["caption"][:42] + "..."
        top.set_title(f"{run['id']}\n\"{cap}\"", fontsize=8)
        top.grid(alpha=0.3)
        for r, (fj, name) in enumerate(feet):
            ax = axes[1 + r][c]
            for f in frames:
                ax.axvline(f / fps, color="tab:red", lw=0.8, alpha=0.6)
            ax.axhline(PLANT_HEIGHT, color="grey", lw=0.8, ls=":")
            ax.axhline(0.0, color="grey", lw=0.6)
            ax.set_xlabel("time (s)")
            ax.set_ylabel(f"{name} ({fj}) height (m)")
            ax.grid(alpha=0.3)
        if c == 0:
            top.legend(fontsize=7.5, loc="best")
            axes[1][0].text(0.01, 0.98, f"red lines: given frames; dotted: {100 * PLANT_HEIGHT:.0f} cm (planted below)",
                            transform=axes[1][0].transAxes, fontsize=7, va="top")
    fig.suptitle("Root paths seen from above (top) and foot heights over time (below): model vs real take vs lerp",
                 fontsize=11)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _done_when(ev: dict) -> list[dict]:
    """The issue's "Done when" criteria, each with what was measured and whether it holds
    (None: not measured in this run). Computed from the evaluation dict, nothing hard-coded."""
    ks = ev["settings"]["stages"]
    q = ev["quality"]
    out = []

    def k_holds(oks: dict) -> bool | None:
        vals = [v for v in oks.values() if v is not None]
        return None if not vals else all(vals)

    for g in (2, 4):
        row = q["rows"].get(f"given_{g}")
        if row is None:
            out.append({"criterion": f"mean joint error at non-given frames <= lerp's, {g} given frames",
                        "measured": f"not run ({g} given frames not among the settings)", "holds": None})
            continue
        lerp = row["lerp"]["mpjpe_m"]
        oks = {k: (None if row[f"pmg_k{k}"]["mpjpe_m"] is None or lerp is None
                   else row[f"pmg_k{k}"]["mpjpe_m"] <= lerp) for k in ks}
        out.append({"criterion": f"mean joint error at non-given frames <= lerp's, {g} given frames",
                    "measured": ", ".join(f"K={k} {_cm(row[f'pmg_k{k}']['mpjpe_m'])} cm" for k in ks)
                    + f"; lerp {_cm(lerp)} cm",
                    "values": {**{f"pmg_k{k}": row[f"pmg_k{k}"]["mpjpe_m"] for k in ks}, "lerp": lerp},
                    "per_k": {f"k{k}": v for k, v in oks.items()}, "holds": k_holds(oks)})
    real = q["real"]
    allg = q["all_given"]
    for field, name, unit in (("root_accel_mps2", "root acceleration", "m/s^2"),
                              ("slide_speed_mps", "planted-foot slide speed", "m/s")):
        r = real[field]
        oks = {k: (None if r is None or allg[f"pmg_k{k}"][field] is None else allg[f"pmg_k{k}"][field] <= 2 * r)
               for k in ks}
        out.append({"criterion": f"{name} <= 2x the real takes'",
                    "measured": ", ".join(f"K={k} {_f(allg[f'pmg_k{k}'][field], 2)}" for k in ks)
                    + f"; real {_f(r, 2)}, limit {_f(None if r is None else 2 * r, 2)} {unit}",
                    "values": {**{f"pmg_k{k}": allg[f"pmg_k{k}"][field] for k in ks}, "real": r},
                    "per_k": {f"k{k}": v for k, v in oks.items()}, "holds": k_holds(oks)})
    lim = 100 * BONE_VARIATION_LIMIT
    oks = {k: (None if allg[f"pmg_k{k}"]["bone_variation_pct"] is None
               else allg[f"pmg_k{k}"]["bone_variation_pct"] <= lim) for k in ks}
    out.append({"criterion": f"bone-length variation <= {lim:g}%",
                "measured": ", ".join(f"K={k} {_f(allg[f'pmg_k{k}']['bone_variation_pct'], 3)}%" for k in ks)
                + f"; real {_f(real['bone_variation_pct'], 3)}%",
                "values": {**{f"pmg_k{k}": allg[f"pmg_k{k}"]["bone_variation_pct"] for k in ks},
                           "real": real["bone_variation_pct"]},
                "per_k": {f"k{k}": v for k, v in oks.items()}, "holds": k_holds(oks)})
    kmax = max([ev["keyframe_error_m"][f"pmg_k{k}"]["max"] for k in ks] + [ev["text_control"]["keyframe_error"]["max"]])
    out.append({"criterion": f"keyframes met to {KEYFRAME_LIMIT:g} m",
                "measured": f"max joint error at the given frames {kmax:.2e} m (every K, every setting, "
                            "and the text-control runs)",
                "values": {"max_m": kmax}, "holds": bool(kmax <= KEYFRAME_LIMIT)})
    tt = ev["text_travel"]
    w = tt["runs"].get(WALK_PROMPT)
    lo, hi = tt["target_range_m"]
    if w is None:
        out.append({"criterion": f"{tt['frames']}-frame \"{WALK_PROMPT}\" travels {lo:g} to {hi:g} m",
                    "measured": "not run", "holds": None})
    else:
        inside = sum(1 for v in w["travel_m"] if v is not None and lo <= v <= hi)
        out.append({"criterion": f"{tt['frames']}-frame \"{WALK_PROMPT}\" travels {lo:g} to {hi:g} m",
                    "measured": f"mean {_f(w['travel_mean_m'], 2)} m (seeds: "
                                f"{', '.join(_f(v, 2) for v in w['travel_m'])}); {inside}/{tt['seeds']} seeds in range",
                    "values": {"travel_m": w["travel_m"], "seeds_in_range": inside},
                    "holds": bool(inside == tt["seeds"])})
    tc = ev["text_control"]
    n = tc["seeds"]
    ww, rl = tc["walk_vs_wave"], tc["raise_left"]
    right_ok = sum(1 for v in rl["right_prompt"] if v is not None and v < 0)
    out.append({"criterion": f"text control holds on {n} of {n} seeds (walk vs wave, left vs right hand)",
                "measured": f"walk > wave {ww['seeds_holding']}/{n}, left hand up {rl['seeds_holding']}/{n}, "
                            f"right hand up {right_ok}/{n}",
                "values": {"walk_vs_wave": ww["seeds_holding"], "raise_left": rl["seeds_holding"],
                           "raise_right": right_ok, "seeds": n},
                "holds": bool(ww["seeds_holding"] == n and rl["seeds_holding"] == n and right_ok == n)})
    return out


def evaluate(model: EvalModel, data_root: str | Path, *, split: str = "test", n_clips: int = 32, seed: int = 0,
             stages: Sequence[int] = (1, 3), steps: int | None = None, guidance: float | None = None,
             given_counts: Sequence[int] = GIVEN_COUNTS, control_seeds: int = 5, control_frames: int = 80,
             travel_seeds: int = 5, travel_frames: int = 120, travel_stages: int = 3, travel_prompts: int = 4,
             placement: str = "random", figure: str | Path | None = None, figure_clips: int = 4,
             command: str | None = None, log: Callable[[str], None] | None = None) -> dict:
    """Run every figure; returns the "evaluation" dict (JSON-ready). With ``figure`` (a PNG
    path) also draws the picture of :func:`write_figure`."""
    log = log or (lambda s: None)
    t_start = time.time()
    load0 = _loadavg()
    steps = int(steps if steps is not None else model.defaults["steps"])
    guidance = float(guidance if guidance is not None else model.defaults["guidance"])
    stages = [int(k) for k in stages]
    given_counts = [int(g) for g in given_counts]
    control_stages = int(model.defaults["stages"])
    min_frames = max(model.min_frames, max(given_counts) + 1)
    clips, eligible = load_clips(data_root, split, n_clips, min_frames, model.max_frames, seed)
    control_frames = int(min(max(control_frames, model.min_frames), model.max_frames))
    travel_frames = int(min(max(travel_frames, model.min_frames), model.max_frames))
    log(f"{len(clips)} of {eligible} eligible {split} clips; K in {stages}, {steps} steps, guidance {guidance}")

    n_gen = 0
    gen_time = 0.0

    def gen(text, n, kfs, k, s):
        nonlocal n_gen, gen_time
        t0 = time.time()
        j = model.generate(text, n, kfs, k, steps, guidance, s)
        gen_time += time.time() - t0
        n_gen += 1
        return np.asarray(j, np.float32)

    kf_err = {k: [] for k in stages}  # per K: per-joint errors at given frames
    cols = ["hold", "lerp", *[f"k{k}" for k in stages]]
    rows = {g: {"frames": 0, **{c: [] for c in cols}} for g in given_counts}
    rows_local = {g: {c: [] for c in cols} for g in given_counts}
    jumps = {"real": [], **{f"k{k}": [] for k in stages}}
    motions = {g: {c: [] for c in cols} for g in given_counts}  # the whole motions, per setting and row
    row_kf = {g: {c: [] for c in cols} for g in given_counts}  # max keyframe error per motion

    fig_g = 4 if 4 in given_counts else (2 if 2 in given_counts else given_counts[-1])
    fig_k = travel_stages if travel_stages in stages else stages[-1]
    fig_idx = set(_figure_clips(clips, figure_clips)) if figure else set()
    fig_runs = []

    def score(g, col, motion, real):  # motion, real: the frames that were not given
        rows[g][col].append(joint_errors(motion, real))
        rows_local[g][col].append(joint_errors(root_relative(motion), root_relative(real)))

    generated = {k: [] for k in stages}
    for ci, clip in enumerate(clips):
        n = len(clip.joints)
        for g in given_counts:
            frames = given_frames(n, g, seed, ci, placement)
            kfs = [(f, clip.joints[f]) for f in frames]
            fs = set(frames)
            other = [t for t in range(n) if t not in fs]
            poses = clip.joints[frames]
            real = clip.joints[other]
            rows[g]["frames"] += len(other)
            base = {"hold": hold_baseline(n, frames, poses), "lerp": lerp_baseline(n, frames, poses)}
            for col, mo in base.items():
                score(g, col, mo[other], real)
                motions[g][col].append(mo)
                row_kf[g][col].append(keyframe_error(mo, kfs)[0])
            jr, nj = transition_jump(clip.joints, frames)
            if nj:
                jumps["real"].append((jr, nj))
            for k in stages:
                out = gen(clip.caption, n, kfs, k, _derive(seed, ci, g))
                score(g, f"k{k}", out[other], real)
                e = np.stack([joint_errors(out[f], p) for f, p in kfs])
                kf_err[k].append(e)
                row_kf[g][f"k{k}"].append(float(e.max()))
                jg, nj = transition_jump(out, frames)
                if nj:
                    jumps[f"k{k}"].append((jg, nj))
                generated[k].append(out)
                motions[g][f"k{k}"].append(out)
                if ci in fig_idx and g == fig_g and k == fig_k:
                    fig_runs.append({"id": clip.id, "caption": clip.caption, "frames": frames, "real": clip.joints,
                                     "model": out, "lerp": base["lerp"], "label": f"PMG K={k}"})
        log(f"clip {ci + 1}/{len(clips)} {clip.id} ({n} frames): {n_gen} generations, {gen_time:.0f} s")

    def pooled(lst):
        return float(np.concatenate([e.reshape(-1) for e in lst]).mean())

    def key(c):
        return c if c in ("hold", "lerp") else f"pmg_{c}"

    mp, mp_local = {}, {}
    for g in given_counts:
        mp[f"given_{g}"] = {"frames": rows[g]["frames"], **{key(c): _r(pooled(rows[g][c])) for c in cols}}
        mp_local[f"given_{g}"] = {"frames": rows[g]["frames"], **{key(c): _r(pooled(rows_local[g][c])) for c in cols}}
    kfe = {}
    for k in stages:
        e = np.concatenate([x.reshape(-1) for x in kf_err[k]])
        kfe[f"pmg_k{k}"] = {"max": float(f"{e.max():.3g}"), "mean": float(f"{e.mean():.3g}"),
                            "given_frames": int(sum(len(x) for x in kf_err[k]))}

    def wmean(lst):
        nn = sum(c for _, c in lst)
        return (_r(sum(v * c for v, c in lst) / nn), nn) if nn else (None, 0)

    trans = {}
    for kk, lst in jumps.items():
        v, nn = wmean(lst)
        trans["real" if kk == "real" else f"pmg_{kk}"] = {"mean_m": v, "pairs": nn}

    def skate(ms):
        s = foot_skating(ms)
        return {"skate_speed": _r(s["skate_speed"]), "skate_ratio": _r(s["skate_ratio"]),
                "near_floor": _r(s["near_floor"]), "frame_pairs": s["frame_pairs"]}

    fs = {"real": skate([c.joints for c in clips]), **{f"pmg_k{k}": skate(generated[k]) for k in stages}}

    # motion quality: per setting and row, pooled over the settings, and the real takes
    quality_rows = {}
    for g in given_counts:
        quality_rows[f"given_{g}"] = {
            key(c): {"mpjpe_m": mp[f"given_{g}"][key(c)], **motion_quality(motions[g][c]),
                     "keyframe_error_max_m": float(f"{max(row_kf[g][c]):.3g}")} for c in cols}
    all_given = {key(c): motion_quality([m for g in given_counts for m in motions[g][c]]) for c in cols}
    quality = {
        "measures": {
            "root_accel_mps2": "mean over inner frames and motions of |p[t+1] - 2 p[t] + p[t-1]| * fps^2, joint 0",
            "joint_accel_mps2": "the same over all 22 joints",
            "slide_speed_mps": f"mean horizontal speed of a foot joint ({FOOT_JOINTS[0]}, {FOOT_JOINTS[1]}) over "
                               f"the frame pairs where it is below {PLANT_HEIGHT} m in both frames",
            "slide_share": f"share of those planted pairs faster than {SLIDE_SPEED} m/s",
            "bone_variation_pct": "std/mean of each bone's length over the frames, mean over the 21 bones "
                                  "and the motions, percent",
            "lowest_foot_m": f"minimum y of joints {', '.join(map(str, LOW_FOOT_JOINTS))} over the motion, "
                             "mean over motions",
            "foot_lift_m": f"95th percentile of the y of joints {FOOT_JOINTS[0]}, {FOOT_JOINTS[1]} (the balls of "
                           "the feet) over every frame of the motions, pooled",
            "foot_flips_pct": f"share of frame pairs and feet in which the foot bone (ankle -> ball) turns by more "
                              f"than {FLIP_DEGREES:g} degrees, pooled over the motions, percent",
        },
        "rows": quality_rows,
        "all_given": all_given,
        "real": motion_quality([c.joints for c in clips]),
    }

    # text control
    pose_id, pose = standing_pose(clips)
    kfs0 = [(0, pose)]
    ctrl_raw = {name: [] for name in CONTROL_PROMPTS}
    ctrl_kf = []
    for s in range(control_seeds):
        for name, text in CONTROL_PROMPTS.items():
            out = gen(text, control_frames, kfs0, control_stages, _derive(seed, 1_000_000, s))
            ctrl_kf.append(joint_errors(out[0], pose))
            ctrl_raw[name].append(out)
    log(f"text control: {control_seeds} seeds x {len(CONTROL_PROMPTS)} prompts")
    walk = [root_travel(j) for j in ctrl_raw["walk"]]
    wave = [root_travel(j) for j in ctrl_raw["wave"]]
    lift_l = [wrist_lift(j)[0] for j in ctrl_raw["raise_left"]]
    lift_r = [wrist_lift(j)[0] for j in ctrl_raw["raise_right"]]
    ce = np.concatenate([e.reshape(-1) for e in ctrl_kf])
    control = {
        "pose": {"clip": pose_id, "frame": 0}, "frames": control_frames, "stages": control_stages,
        "seeds": control_seeds, "prompts": dict(CONTROL_PROMPTS),
        "walk_vs_wave": {
            "measure": "root XZ distance from frame 0 to the last frame (m)",
            "walk": [_r(v) for v in walk], "wave": [_r(v) for v in wave],
            "walk_mean": _r(np.mean(walk)), "wave_mean": _r(np.mean(wave)),
            "seeds_holding": int(sum(a > b for a, b in zip(walk, wave))),
            "holds": bool(np.mean(walk) > np.mean(wave)),
        },
        "raise_left": {
            "measure": "y(left wrist 20) - y(right wrist 21) at the frame where the higher wrist is highest (m)",
            "left_prompt": [_r(v) for v in lift_l], "right_prompt": [_r(v) for v in lift_r],
            "left_mean": _r(np.mean(lift_l)), "right_mean": _r(np.mean(lift_r)),
            "seeds_holding": int(sum(v > 0 for v in lift_l)),
            "holds": bool(np.mean(lift_l) > 0),
            "right_prompt_holds": bool(np.mean(lift_r) < 0),
        },
        "keyframe_error": {"max": float(f"{ce.max():.3g}"), "mean": float(f"{ce.mean():.3g}")},
    }

    # text-only travel of the walk prompts: no keyframe, the motion starts at the origin
    prompts = walk_prompts(data_root, travel_prompts)
    runs = {}
    for text in prompts:
        outs = [gen(text, travel_frames, [], travel_stages, _derive(seed, 2_000_000, s)) for s in range(travel_seeds)]
        tr = [root_travel(j) for j in outs]
        pl = [path_length(j) for j in outs]
        runs[text] = {"travel_m": [_r(v) for v in tr], "path_m": [_r(v) for v in pl],
                      "travel_mean_m": _r(np.mean(tr)), "path_mean_m": _r(np.mean(pl)),
                      "root_accel_mps2": _r(root_acceleration(outs)),
                      "slide_speed_mps": _r(planted_foot_slide(outs)["speed"])}
    log(f"text-only travel: {len(prompts)} prompts x {travel_seeds} seeds, {travel_frames} frames")
    travel = {"frames": travel_frames, "stages": travel_stages, "seeds": travel_seeds, "prompts": prompts,
              "target_prompt": WALK_PROMPT, "target_range_m": list(TRAVEL_RANGE), "runs": runs}

    fig_info = None
    if figure and fig_runs:
        fig_path = write_figure(figure, fig_runs)
        fig_info = {"path": str(fig_path), "clips": [r["id"] for r in fig_runs], "given_frames": fig_g,
                    "stages": fig_k}
        log(f"wrote {fig_path}")

    total = time.time() - t_start
    load = _loadavg()
    ev = {
        "format": FORMAT,
        "date": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
        "command": command,
        "model": model.info,
        "data": {"root": str(data_root), "split": split, "clips": len(clips), "eligible": eligible,
                 "frames": [min_frames, model.max_frames], "ids": [c.id for c in clips]},
        "settings": {"seed": seed, "placement": placement, "stages": stages, "steps": steps, "guidance": guidance,
                     "self_check": bool(model.self_check), "given_counts": list(given_counts), "skate_height_m": SKATE_HEIGHT,
                     "skate_distance_m": SKATE_DISTANCE, "foot_joints": list(FOOT_JOINTS), "fps": FPS,
                     "control_seeds": control_seeds, "control_frames": control_frames,
                     "plant_height_m": PLANT_HEIGHT, "slide_speed_mps": SLIDE_SPEED,
                     "low_foot_joints": list(LOW_FOOT_JOINTS), "flip_degrees": FLIP_DEGREES, "travel_seeds": travel_seeds,
                     "travel_frames": travel_frames, "travel_stages": travel_stages},
        "keyframe_error_m": kfe,
        "mpjpe_m": mp,
        "mpjpe_root_relative_m": mp_local,
        "transition_m": trans,
        "foot_skating": fs,
        "quality": quality,
        "text_control": control,
        "text_travel": travel,
        "figure": fig_info,
        "runtime": {"seconds": round(total, 1), "generations": n_gen,
                    "seconds_per_generation": round(gen_time / max(n_gen, 1), 3),
                    "machine": f"{platform.machine()}, {_cpu_count()} CPUs, python {platform.python_version()}",
                    "load_average_start": load0, "load_average_end": load},
    }
    ev["done_when"] = _done_when(ev)
    return ev


def _loadavg() -> float | None:
    import os

    try:
        return round(os.getloadavg()[0], 2)  # 1-minute load average: other work on the machine
    except (AttributeError, OSError):  # pragma: no cover
        return None


def _cpu_count() -> int:
    import os

    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover
        return os.cpu_count() or 1


# --------------------------------------------------------------------------------------------
# outputs
# --------------------------------------------------------------------------------------------


def write_manifest_evaluation(bundle_dir: str | Path, evaluation: dict) -> dict:
    """Set the bundle manifest's "evaluation" key and rewrite manifest.json (pmg.bundle's
    write_manifest, which also re-checks it and recomputes the file hashes)."""
    from pmg.bundle import MANIFEST, write_manifest

    root = Path(bundle_dir)
    m = json.loads((root / MANIFEST).read_text(encoding="utf-8"))
    m["evaluation"] = evaluation
    return write_manifest(root, m)


def _f(x, nd=3) -> str:
    if x is None:
        return "n/a"
    return f"{x:.{nd}f}"


def _cm(x) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}"


def _verdict(ev: dict, table: str, ks) -> str:
    """One line: in how many rows PMG (each K) is below the better of the two baselines."""
    rows = [ev[table][f"given_{g}"] for g in ev["settings"]["given_counts"]]
    parts = []
    for k in ks:
        n = sum(1 for r in rows if None not in (r[f"pmg_k{k}"], r["hold"], r["lerp"])
                and r[f"pmg_k{k}"] < min(r["hold"], r["lerp"]))
        parts.append(f"K={k} in {n} of {len(rows)}")
    return "PMG is below the better baseline: " + ", ".join(parts) + " rows."


def _yes(h) -> str:
    return "n/a" if h is None else ("yes" if h else "**no**")


def render_done_when(ev: dict) -> list[str]:
    """The "Done when" block (issue 9): one row per criterion, measured value, holds."""
    L = ["## Done when (issue 9)", "",
         f"Measured by this run (`{ev['model']['model_id']}`, {ev['data']['clips']} `{ev['data']['split']}` takes of "
         f"`{ev['data']['root']}`); the motion figures pool every setting of section 5 for each K. "
         "Computed by `pmg-eval`, not typed in.", "",
         "| criterion | measured | holds |", "|---|---|---|"]
    crit = ev.get("done_when") or []
    for c in crit:
        per = c.get("per_k")
        h = _yes(c["holds"])
        if per and c["holds"] is False and any(per.values()):
            h += " (" + ", ".join(f"K={k[1:]} {'yes' if v else 'no'}" for k, v in per.items()) + ")"
        L.append(f"| {c['criterion']} | {c['measured']} | {h} |")
    n_ok = sum(1 for c in crit if c["holds"])
    L += ["", f"{n_ok} of {len(crit)} criteria hold. The issue's last criteria (the same figures on clips the "
          "project has never seen; the test suite) are not measured here: rerun with `--data` on such clips.", ""]
    return L


def _placement_words(placement: str) -> str:
    return {"random": "drawn uniformly from the clip (`numpy.random.default_rng([seed, clip index, count])`)",
            "ends": "spaced evenly from the clip's first frame to its last (`--placement ends`)",
            "centred": "at the centres of equal parts of the clip (`--placement centred`)"}[placement]


def render_results(ev: dict, figure_href: str | None = None) -> str:
    """docs/results.md from an evaluation dict. ``figure_href``: the picture's link from the
    page (default: the file name of ``ev["figure"]["path"]``, i.e. next to the page)."""
    st, mo, da = ev["settings"], ev["model"], ev["data"]
    ks = st["stages"]
    L = []
    a = L.append
    a("# Results: does the model work?")
    a("")
    a("<!-- Written by `pmg-eval` (models/pmg/evaluate.py). Do not edit by hand: rerun the command below. -->")
    a("")
    if ev.get("done_when"):
        L.extend(render_done_when(ev))
    a(f"- Model: `{mo['model_id']}` ({mo['source']} `{mo['path']}`"
      + (f", {mo['training_steps']} training steps" if mo.get("training_steps") is not None else "")
      + (f", text encoder {mo['text_encoder']}" if mo.get("text_encoder") else "")
      + (f", {mo['parameters']:,} parameters" if mo.get("parameters") else "") + ")")
    if mo.get("checkpoint_sha256"):
        a(f"- Checkpoint sha256: `{mo['checkpoint_sha256']}`")
    a(f"- Date (UTC): {ev['date']}")
    a(f"- Command: `{ev['command']}`")
    a(f"- Held-out clips: {da['clips']} of the {da['eligible']} `{da['split']}` clips of `{da['root']}` with "
      f"{da['frames'][0]}-{da['frames'][1]} frames, drawn with seed {st['seed']} (ids under `data.ids` of the "
      "evaluation record). Each clip is generated at its own length with its first caption.")
    a(f"- Sampler: K in {{{', '.join(map(str, ks))}}}, {st['steps']} UniPC steps, guidance {st['guidance']}; "
      f"one sample per clip and setting (noise seeded from seed, clip and number of given frames).")
    if st.get("self_check") is not None:
        a("- Self-check (`pmg.selfcheck`, the service's `self_check`): "
          + ("on, as the service runs it: from 3 given frames, one generation more per given frame without "
             "it, and the motion moved toward the keyframes' interpolation as far as the model missed them."
             if st["self_check"] else "off (`--no-self-check`)."))
    rt = ev["runtime"]
    a(f"- Runtime: {rt['seconds']:.0f} s for {rt['generations']} generations "
      f"({rt['seconds_per_generation']:.2f} s each) on {rt['machine']}"
      + (f"; 1-minute load average {rt['load_average_start']} at the start (other work on the machine)"
         if rt.get("load_average_start") is not None else "") + ".")
    a("")
    a("## 1. Keyframe error")
    a("")
    a("Distance between each joint of the output and of the given pose, at the given frames (all runs of section 2). "
      "The sampler keeps the given dims of a given frame and the joints come from the public generation path "
      "(`pmg.sampler.generate_with`), so this measures the whole keyframe path (canonical transform, encoding, "
      "normalization, decoding, output stages, inverse transform); it should stay below 1e-4 m.")
    a("")
    a("| | given frames | max (m) | mean (m) |")
    a("|---|---|---|---|")
    for k in ks:
        e = ev["keyframe_error_m"][f"pmg_k{k}"]
        a(f"| PMG K={k} | {e['given_frames']} | {e['max']:.2e} | {e['mean']:.2e} |")
    c = ev["text_control"]["keyframe_error"]
    a(f"| text control runs (frame 0) | {ev['text_control']['seeds'] * len(ev['text_control']['prompts'])} "
      f"| {c['max']:.2e} | {c['mean']:.2e} |")
    a("")
    a("## 2. Joint error at the frames that were not given")
    a("")
    a("MPJPE: the mean over the frames of the clip that were not given and the 22 joints of the Euclidean "
      "distance (metres) between the generated and the real joint, in world space (no alignment: the root "
      f"trajectory counts). Given frames: {', '.join(map(str, st['given_counts']))} distinct frames "
      + _placement_words(st.get("placement", "random")) + ", the same for every row. Baselines from the same "
      "given poses: *hold* copies the nearest given pose (the earlier on a tie); *lerp* interpolates joint "
      "positions linearly between consecutive given frames and holds the first/last given pose outside them "
      "(with one given frame both are the held pose). Figures in centimetres.")
    a("")
    a("| given frames | frames scored | " + " | ".join(f"PMG K={k}" for k in ks) + " | hold | lerp |")
    a("|---|---|" + "---|" * len(ks) + "---|---|")
    for g in st["given_counts"]:
        r = ev["mpjpe_m"][f"given_{g}"]
        a(f"| {g} | {r['frames']} | " + " | ".join(_cm(r[f'pmg_k{k}']) for k in ks)
          + f" | {_cm(r['hold'])} | {_cm(r['lerp'])} |")
    a("")
    a(_verdict(ev, "mpjpe_m", ks))
    a("")
    a("Root-relative MPJPE: the same, after subtracting the root joint (all three axes) from every joint of "
      "both motions in each frame: the pose without the trajectory. Centimetres.")
    a("")
    a("| given frames | " + " | ".join(f"PMG K={k}" for k in ks) + " | hold | lerp |")
    a("|---|" + "---|" * len(ks) + "---|---|")
    for g in st["given_counts"]:
        r = ev["mpjpe_root_relative_m"][f"given_{g}"]
        a(f"| {g} | " + " | ".join(_cm(r[f'pmg_k{k}']) for k in ks) + f" | {_cm(r['hold'])} | {_cm(r['lerp'])} |")
    a("")
    a(_verdict(ev, "mpjpe_root_relative_m", ks))
    a("")
    a("Transition at given frames: the mean joint displacement (cm) between a given frame and each neighbour "
      "(frame -1, +1) that is not given, over the same runs. Far above the real clips' value means the motion "
      "jumps into the keyframe.")
    a("")
    a("| | pairs | mean displacement (cm) |")
    a("|---|---|---|")
    for k in ks:
        t = ev["transition_m"][f"pmg_k{k}"]
        a(f"| PMG K={k} | {t['pairs']} | {_cm(t['mean_m'])} |")
    t = ev["transition_m"]["real"]
    a(f"| real clips | {t['pairs']} | {_cm(t['mean_m'])} |")
    a("")
    a("## 3. Foot skating")
    a("")
    h, d = st["skate_height_m"], st["skate_distance_m"]
    a(f"Foot joints {st['foot_joints'][0]} and {st['foot_joints'][1]} (left/right foot, the ball of the foot), "
      f"world y = 0 is the floor. For each pair of consecutive frames (t, t+1) and each foot: horizontal (XZ) "
      f"displacement `d` (m), height `h` = mean y of the two frames, weight `w = clip(2 - 2^(h / {h}), 0, 1)` "
      f"(1 on the floor, 0 from {100 * h:.0f} cm up).")
    a("")
    a(f"- **skate speed** (m/s) = `sum(w * d) * {st['fps']} / sum(w)` over all feet and frame pairs of all motions: "
      "the mean horizontal speed of a foot near the floor, weighted by closeness to it.")
    a(f"- **skate ratio** = the fraction of frame pairs in which some foot is below {100 * h:.0f} cm in both frames "
      f"and moves more than {100 * d:.1f} cm ({d * st['fps']:.1f} m/s).")
    a(f"- **near floor** = the fraction of foot x frame pairs below {100 * h:.0f} cm in both frames.")
    a("")
    a("| motions | frame pairs | skate speed (m/s) | skate ratio | near floor |")
    a("|---|---|---|---|---|")
    for k in ks:
        s = ev["foot_skating"][f"pmg_k{k}"]
        a(f"| PMG K={k} (all runs of section 2) | {s['frame_pairs']} | {_f(s['skate_speed'])} | "
          f"{_f(s['skate_ratio'])} | {_f(s['near_floor'])} |")
    s = ev["foot_skating"]["real"]
    a(f"| real clips | {s['frame_pairs']} | {_f(s['skate_speed'])} | {_f(s['skate_ratio'])} | {_f(s['near_floor'])} |")
    a("")
    a("## 4. Text control")
    a("")
    tc = ev["text_control"]
    a(f"One given pose, frame 0 of test clip `{tc['pose']['clip']}` (the evaluated clip whose first 5 frames move "
      f"least: a standing start); {tc['frames']} frames, K={tc['stages']}, {tc['seeds']} seeds (the same noise "
      "seeds for every prompt). No threshold is tuned: each claim compares the two prompts' means (or a sign).")
    a("")
    w = tc["walk_vs_wave"]
    r = tc["raise_left"]
    P = tc["prompts"]
    a("| claim | measure | per seed | mean | seeds holding | holds |")
    a("|---|---|---|---|---|---|")
    a(f"| \"{P['walk']}\" travels farther than \"{P['wave']}\" | root XZ distance frame 0 -> last (m) | "
      f"walk {', '.join(_f(v, 2) for v in w['walk'])}; wave {', '.join(_f(v, 2) for v in w['wave'])} | "
      f"walk {_f(w['walk_mean'], 2)}, wave {_f(w['wave_mean'], 2)} | {w['seeds_holding']}/{tc['seeds']} | "
      f"{'yes' if w['holds'] else 'no'} |")
    a(f"| \"{P['raise_left']}\" lifts the left wrist above the right | y(wrist 20) - y(wrist 21) when the higher "
      f"wrist is highest (m) | {', '.join(_f(v, 2) for v in r['left_prompt'])} | {_f(r['left_mean'], 2)} | "
      f"{r['seeds_holding']}/{tc['seeds']} | {'yes' if r['holds'] else 'no'} |")
    a(f"| control: \"{P['raise_right']}\" gives the opposite sign | same | "
      f"{', '.join(_f(v, 2) for v in r['right_prompt'])} | {_f(r['right_mean'], 2)} | "
      f"{sum(1 for v in r['right_prompt'] if v is not None and v < 0)}/{tc['seeds']} | "
      f"{'yes' if r['right_prompt_holds'] else 'no'} |")
    a("")
    a("\"Seeds holding\" counts the seeds where the pair (walk > wave) or the sign holds; \"holds\" is the claim on the "
      "means. The wrist frame is picked by the higher wrist, whichever it is, so a motion that raises neither hand "
      "scores around 0 of either sign, not a positive bias.")
    a("")
    L.extend(_render_quality(ev))
    L.extend(_render_travel(ev))
    fg = ev.get("figure")
    if fg:
        href = figure_href or Path(fg["path"]).name
        a("## 7. Picture")
        a("")
        a(f"{len(fg['clips'])} of the evaluated takes (half whose real root path turns most, the others whose path "
          f"is longest), {fg['given_frames']} given frames, PMG K={fg['stages']} (the same runs as in sections 2 "
          "and 5). Top: the root (joint 0) seen from above, X to the right and Z up, the start marked with a "
          f"circle, the given frames with red diamonds. Below: the height of the foot joints {FOOT_JOINTS[0]} "
          f"(left) and {FOOT_JOINTS[1]} (right) over time, the given frames as red lines, "
          f"{100 * st.get('plant_height_m', PLANT_HEIGHT):.0f} cm dotted.")
        a("")
        a(f"![root paths and foot heights, model vs real vs lerp]({href})")
        a("")
    a("## Reproduce")
    a("")
    a("```")
    a(ev["command"] or "pmg-eval ...")
    a("```")
    a("")
    a("The same figures are in the bundle's `manifest.json` under `evaluation` (with `--write-manifest`). "
      "`pmg-eval --help` lists the options; `--checkpoint RUN_DIR/checkpoint.pt` evaluates a training "
      "checkpoint with PyTorch instead of a bundle's ONNX graphs.")
    a("")
    return "\n".join(L)


def _render_quality(ev: dict) -> list[str]:
    q = ev.get("quality")
    if not q:
        return []
    st = ev["settings"]
    ks = st["stages"]
    ph, sv = st.get("plant_height_m", PLANT_HEIGHT), st.get("slide_speed_mps", SLIDE_SPEED)
    fps = st["fps"]
    L = ["## 5. Motion quality against the real takes", "",
         "For every setting of section 2 (the same given frames, the same runs), the whole motions of each row "
         "against the real test takes themselves. Definitions (world space, metres, "
         f"{fps} fps, y up, y = 0 the floor):", "",
         f"- **MPJPE**: section 2's mean joint error at the frames that were not given (cm).",
         f"- **root acc.** / **all-joint acc.** (m/s^2): `|p[t+1] - 2 p[t] + p[t-1]| * {fps}^2` of joint 0 / of "
         "all 22 joints, the mean over every inner frame (and joint) of every motion.",
         f"- **slide** (m/s): for the foot joints {FOOT_JOINTS[0]} and {FOOT_JOINTS[1]}, every pair of consecutive "
         f"frames where that foot is below {100 * ph:.0f} cm in both frames (planted): the mean horizontal (XZ) "
         f"speed; **> {sv} m/s**: the share of those planted pairs faster than {sv} m/s; **planted**: their number.",
         "- **bone var.** (%): per motion and bone (parent -> joint, 21 bones), std / mean of the bone's length "
         "over the frames; the mean over bones and motions (0 for a rigid skeleton).",
         f"- **lowest foot** (m): the minimum y of joints {', '.join(map(str, st.get('low_foot_joints', LOW_FOOT_JOINTS)))} "
         "(ankles, feet) over the motion, the mean over motions: above 0 floats, below 0 sinks into the floor.",
         "- **foot lift** (m): the 95th percentile of the heights of the balls of the feet (joints 10, 11) over "
         "every frame, pooled: how high the feet swing (toes flicked up by a badly re-aimed foot bone show here).",
         f"- **foot flips** (%): the share of consecutive frame pairs and feet in which the foot bone (ankle -> "
         f"ball) turns by more than {st.get('flip_degrees', FLIP_DEGREES):g} degrees, pooled (a badly re-aimed foot "
         "flips from one frame to the next; real takes do it in kicks and jumps).",
         "- **kf max** (m): the largest joint error at the given frames.",
         "",
         "Hold and lerp do not depend on K; with one given frame both hold the pose (a motion that does not move).",
         "",
         "| given | motion | MPJPE (cm) | root acc. | all-joint acc. | slide (m/s) | > " + f"{sv} m/s | planted | "
         "bone var. (%) | lowest foot (m) | foot lift (m) | foot flips (%) | kf max (m) |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def cells(r, kf=True):
        return (f"{_f(r['root_accel_mps2'], 2)} | {_f(r['joint_accel_mps2'], 2)} | {_f(r['slide_speed_mps'], 3)} | "
                f"{_f(r['slide_share'], 3)} | {r['planted_pairs']} | {_f(r['bone_variation_pct'], 3)} | "
                f"{_f(r['lowest_foot_m'], 3)} | {_f(r.get('foot_lift_m'), 3)} | {_f(r.get('foot_flips_pct'), 2)} | "
                + (f"{r['keyframe_error_max_m']:.1e}" if kf and r.get("keyframe_error_max_m") is not None else "-")
                + " |")

    names = [(f"pmg_k{k}", f"PMG K={k}") for k in ks] + [("hold", "hold"), ("lerp", "lerp")]
    for g in st["given_counts"]:
        row = q["rows"][f"given_{g}"]
        for col, name in names:
            r = row[col]
            a_ = f"| {g} | {name} | {_cm(r['mpjpe_m'])} | " + cells(r)
            L.append(a_)
    for col, name in names:
        L.append(f"| all | {name} | - | " + cells(q["all_given"][col], kf=False))
    L.append("| - | **real takes** | 0 | " + cells(q["real"], kf=False))
    L += ["", "\"all\" pools the motions of every given count (the figures the \"Done when\" block compares with the "
          "real takes).", ""]
    return L


def _render_travel(ev: dict) -> list[str]:
    tt = ev.get("text_travel")
    if not tt:
        return []
    lo, hi = tt["target_range_m"]
    L = ["## 6. Text-only travel", "",
         f"Walk prompts, no keyframe (the motion starts at the origin facing +Z), {tt['frames']} frames, "
         f"K={tt['stages']}, {tt['seeds']} seeds (the same noise seeds for every prompt). The prompts: "
         f"\"{tt['target_prompt']}\" and the most frequent other captions of the data starting with \"a person walks\". "
         "**travel**: root XZ distance from frame 0 to the last (m); **path**: the length of the root's XZ path (m); "
         "root acc. and slide as in section 5. "
         f"The issue wants \"{tt['target_prompt']}\" to travel {lo:g} to {hi:g} m.", "",
         "| prompt | travel per seed (m) | mean travel (m) | path per seed (m) | mean path (m) | root acc. (m/s^2) | "
         "slide (m/s) |",
         "|---|---|---|---|---|---|---|"]
    for text in tt["prompts"]:
        r = tt["runs"][text]
        L.append(f"| \"{text}\" | {', '.join(_f(v, 2) for v in r['travel_m'])} | {_f(r['travel_mean_m'], 2)} | "
                 f"{', '.join(_f(v, 2) for v in r['path_m'])} | {_f(r['path_mean_m'], 2)} | "
                 f"{_f(r['root_accel_mps2'], 2)} | {_f(r['slide_speed_mps'], 3)} |")
    L.append("")
    return L


def _summary(ev: dict) -> str:
    ks = ev["settings"]["stages"]
    out = [f"pmg-eval: {ev['model']['model_id']}: {ev['data']['clips']} clips, {ev['runtime']['seconds']:.0f} s"]
    for k in ks:
        e = ev["keyframe_error_m"][f"pmg_k{k}"]
        out.append(f"  keyframe error K={k}: max {e['max']:.2e} m, mean {e['mean']:.2e} m")
    for g in ev["settings"]["given_counts"]:
        r = ev["mpjpe_m"][f"given_{g}"]
        out.append(f"  MPJPE given={g}: " + ", ".join(f"K={k} {_cm(r[f'pmg_k{k}'])} cm" for k in ks)
                   + f", hold {_cm(r['hold'])} cm, lerp {_cm(r['lerp'])} cm")
    for key, s in ev["foot_skating"].items():
        out.append(f"  foot skating {key}: speed {_f(s['skate_speed'])} m/s, ratio {_f(s['skate_ratio'])}")
    w, r = ev["text_control"]["walk_vs_wave"], ev["text_control"]["raise_left"]
    out.append(f"  walk vs wave travel: {_f(w['walk_mean'], 2)} vs {_f(w['wave_mean'], 2)} m -> "
               f"{'holds' if w['holds'] else 'does not hold'} ({w['seeds_holding']}/{ev['text_control']['seeds']})")
    out.append(f"  raise left: {_f(r['left_mean'], 2)} m (right prompt {_f(r['right_mean'], 2)} m) -> "
               f"{'holds' if r['holds'] else 'does not hold'} ({r['seeds_holding']}/{ev['text_control']['seeds']})")
    if ev.get("done_when"):
        out.append("  done when (issue 9):")
        for c in ev["done_when"]:
            out.append(f"    [{'ok' if c['holds'] else ('--' if c['holds'] is None else 'NO')}] {c['criterion']}: "
                       f"{c['measured']}")
    return "\n".join(out)


# Other commands own blocks of the results file (pmg-quality's) between these markers;
# pmg-eval rewrites the rest of the file and keeps them.
_ANY_BLOCK = re.compile(r"<!-- keep:([\w-]+) -->.*?<!-- /keep:\1 -->", re.S)


def _block(name: str) -> re.Pattern:
    n = re.escape(name)
    return re.compile(rf"<!-- keep:{n} -->.*?<!-- /keep:{n} -->", re.S)


def keep_blocks(old: str, new: str) -> str:
    """``new`` followed by every ``<!-- keep:NAME -->`` ... ``<!-- /keep:NAME -->`` block of
    ``old``."""
    return new.rstrip("\n") + "\n" + "".join("\n" + m.group(0) + "\n" for m in _ANY_BLOCK.finditer(old))


def replace_block(text: str, block: str, name: str) -> str:
    """``text`` with its ``<!-- keep:name -->`` ... ``<!-- /keep:name -->`` block replaced by
    ``block`` (appended when there is none)."""
    m = _block(name).search(text)
    if m:
        return text[: m.start()] + block.rstrip("\n") + text[m.end():]
    return text.rstrip("\n") + "\n\n" + block


def _stages_arg(s: str) -> list[int]:
    try:
        ks = [int(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--stages wants integers like 1,3, got {s!r}") from None
    if not ks or any(k < 1 for k in ks):
        raise argparse.ArgumentTypeError(f"--stages wants integers >= 1, got {s!r}")
    return ks


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pmg-eval", description="Evaluate a PMG bundle or checkpoint on held-out clips.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--bundle", help="bundle directory (ONNX graphs, as shipped)")
    src.add_argument("--checkpoint", help="RUN_DIR/checkpoint.pt (PyTorch, EMA weights)")
    p.add_argument("--data", help="dataset root in the HumanML3D layout (default: the training data the "
                                  "bundle/checkpoint records)")
    p.add_argument("--split", default="test")
    p.add_argument("--clips", type=int, default=32, help="held-out clips (default 32)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--placement", choices=PLACEMENTS, default="random",
                   help="where the given frames lie in a test clip: seeded random positions (default), evenly "
                        "spaced from the first frame to the last (ends), or the centres of equal parts (centred)")
    p.add_argument("--stages", type=_stages_arg, default=[1, 3], help="values of K, comma separated (default 1,3)")
    p.add_argument("--steps", type=int, help="UniPC steps (default: the bundle's)")
    p.add_argument("--guidance", type=float, help="guidance scale (default: the bundle's)")
    p.add_argument("--control-seeds", type=int, default=5, help="seeds of the text-control runs (default 5)")
    p.add_argument("--control-frames", type=int, default=80, help="frames of the text-control runs (default 80)")
    p.add_argument("--travel-seeds", type=int, default=5, help="seeds of the text-only travel runs (default 5)")
    p.add_argument("--travel-frames", type=int, default=120, help="frames of the text-only travel runs (default 120)")
    p.add_argument("--travel-prompts", type=int, default=4,
                   help=f"walk prompts of the travel runs: {WALK_PROMPT!r} and the most frequent other "
                        "'a person walks ...' captions of the data (default 4 in all)")
    p.add_argument("--figure", help="write the picture (PNG) here (default: RESULTS-motion.png next to --results; "
                                    "none without --results)")
    p.add_argument("--figure-clips", type=int, default=4, help="test takes in the picture (default 4)")
    p.add_argument("--no-figure", action="store_true", help="do not draw the picture")
    p.add_argument("--int8", action="store_true", help="use the bundle's int8 graphs")
    p.add_argument("--no-self-check", action="store_true",
                   help="leave out the keyframes' check on the model (pmg.selfcheck), which the service runs by "
                        "default from 3 given frames")
    p.add_argument("--threads", type=int, default=0, help="ONNX Runtime / torch threads (0: library default)")
    p.add_argument("--clip-checkpoint", help="local CLIP directory (checkpoints with the CLIP text encoder)")
    p.add_argument("--write-manifest", action="store_true", help="write the figures to the bundle's manifest.json "
                                                                 "under 'evaluation'")
    p.add_argument("--results", help="write the results page here (e.g. docs/results.md)")
    p.add_argument("--json", help="write the evaluation dict here (e.g. for pmg-export --evaluation)")
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    if a.clips < 1:
        p.error("--clips must be >= 1")
    if a.seed < 0:
        p.error("--seed must be >= 0")
    if a.control_seeds < 1:
        p.error("--control-seeds must be >= 1")
    if a.travel_seeds < 1 or a.travel_prompts < 1 or a.figure_clips < 1:
        p.error("--travel-seeds, --travel-prompts and --figure-clips must be >= 1")
    if a.write_manifest and not a.bundle:
        p.error("--write-manifest needs --bundle")
    if a.threads:
        import torch

        torch.set_num_threads(a.threads)

    def log(msg):
        if not a.quiet:
            print(f"pmg-eval: {msg}", file=sys.stderr, flush=True)

    model = load_model(a.bundle, a.checkpoint, int8=a.int8, threads=a.threads or None,
                       clip_checkpoint=a.clip_checkpoint)
    model.self_check = not a.no_self_check
    data = a.data or model.data_hint
    if not data or not Path(data).is_dir():
        p.error(f"--data is needed (the model records {model.data_hint!r}, not a directory here)")
    command = "pmg-eval " + " ".join(shlex.quote(x) for x in (sys.argv[1:] if argv is None else list(argv)))
    figure = None
    if not a.no_figure:
        if a.figure:
            figure = Path(a.figure)
        elif a.results:
            r = Path(a.results)
            figure = r.with_name(f"{r.stem}-motion.png")
    ev = evaluate(model, data, split=a.split, n_clips=a.clips, seed=a.seed, stages=a.stages, steps=a.steps,
                  guidance=a.guidance, control_seeds=a.control_seeds, control_frames=a.control_frames,
                  travel_seeds=a.travel_seeds, travel_frames=a.travel_frames, travel_prompts=a.travel_prompts,
                  placement=a.placement, figure=figure, figure_clips=a.figure_clips, command=command, log=log)
    if a.json:
        Path(a.json).write_text(json.dumps(ev, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    if a.write_manifest:
        write_manifest_evaluation(a.bundle, ev)
        log(f"wrote {Path(a.bundle) / 'manifest.json'} (evaluation)")
    if a.results:
        Path(a.results).parent.mkdir(parents=True, exist_ok=True)
        href = None
        if ev.get("figure"):
            href = Path(os.path.relpath(Path(ev["figure"]["path"]).resolve(),
                                        Path(a.results).resolve().parent)).as_posix()
        old = Path(a.results).read_text(encoding="utf-8") if Path(a.results).is_file() else ""
        Path(a.results).write_text(keep_blocks(old, render_results(ev, href)), encoding="utf-8")
        log(f"wrote {a.results}")
    print(_summary(ev))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
