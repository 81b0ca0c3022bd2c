"""The training poses of the web studio (server/web/poses.json): about a dozen varied
poses picked from the Bandai Namco training clips by simple heuristics, each moved to
the origin (pelvis at x = z = 0, height kept) and turned to face +Z.

    cd models
    .venv/bin/python scripts/studio_poses.py --data data/bandai --out ../server/web/poses.json

Each pose is the best frame, by a score on the canonical pose, of the train-split clips
of one action (the clip id names it: ``dataset-N_<action>_<style>_NNN``, ``M`` prefix
for the mirrored copy): for example the walk frame with the left ankle furthest ahead
of the right, or the raise-up-both-hands frame with the wrists highest above the head.
The output is a JSON array of ``{"name", "source", "frame", "joints": [22][3]}``
(metres, HumanML3D joint order, 4 decimals).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Callable

import numpy as np

from pmg import data as D
from pmg import motion as M

# HumanML3D joint indices (pmg.motion.JOINT_NAMES); +X is the body's left when facing +Z.
PELVIS, L_HIP, R_HIP, L_KNEE, R_KNEE = 0, 1, 2, 4, 5
L_ANKLE, R_ANKLE, L_FOOT, R_FOOT = 7, 8, 10, 11
HEAD, L_SHOULDER, R_SHOULDER, L_WRIST, R_WRIST = 15, 16, 17, 20, 21

Score = Callable[[np.ndarray], np.ndarray]  # [T, 22, 3] canonical poses -> [T] (higher is better)


def _y(p: np.ndarray, j: int) -> np.ndarray:
    return p[:, j, 1]


def _z(p: np.ndarray, j: int) -> np.ndarray:
    return p[:, j, 2]


def _still(p: np.ndarray) -> np.ndarray:
    """Minus the joints' mean speed (m/frame): 0 for a pose held still."""
    speed = np.linalg.norm(np.diff(p, axis=0), axis=-1).mean(axis=-1)
    return -np.concatenate([speed, speed[-1:]])


# (name, actions, score). The first frames of a clip are its most neutral ones, so the
# rest pose takes frames 0..9 of the raise-up clips and prefers still, arms-down poses.
CHOICES: list[tuple[str, tuple[str, ...], Score]] = [
    ("stand", ("raise-up-both-hands",), lambda p: 20 * _still(p) - _y(p, L_WRIST) - _y(p, R_WRIST)
     - np.abs(_z(p, L_ANKLE) - _z(p, R_ANKLE)) - np.where(np.arange(len(p)) < 10, 0.0, 9.0)),
    ("walk, left foot forward", ("walk",), lambda p: _z(p, L_ANKLE) - _z(p, R_ANKLE)),
    ("walk, right foot forward", ("walk",), lambda p: _z(p, R_ANKLE) - _z(p, L_ANKLE)),
    ("run, mid-stride", ("run", "dash"),
     lambda p: np.abs(_z(p, L_ANKLE) - _z(p, R_ANKLE)) + 2 * np.minimum(_y(p, L_FOOT), _y(p, R_FOOT))),
    ("walk backwards", ("walk-back",), lambda p: np.abs(_z(p, L_ANKLE) - _z(p, R_ANKLE))),
    ("both hands raised", ("raise-up-both-hands",),
     lambda p: np.minimum(_y(p, L_WRIST), _y(p, R_WRIST)) - _y(p, HEAD)),
    ("right hand raised", ("raise-up-right-hand",), lambda p: _y(p, R_WRIST) - _y(p, L_WRIST)),
    ("left hand raised", ("raise-up-left-hand",), lambda p: _y(p, L_WRIST) - _y(p, R_WRIST)),
    ("wave, right hand", ("wave-right-hand",),
     lambda p: _y(p, R_WRIST) - _y(p, HEAD) + np.abs(p[:, R_WRIST, 0] - p[:, R_SHOULDER, 0])),
    ("bow", ("bow",), lambda p: (_z(p, HEAD) - _z(p, PELVIS)) - (_y(p, HEAD) - _y(p, PELVIS))),
    ("kick", ("kick",), lambda p: np.maximum(_y(p, L_FOOT), _y(p, R_FOOT))),
    ("punch", ("punch",), lambda p: np.maximum(_z(p, L_WRIST), _z(p, R_WRIST)) - _z(p, PELVIS)),
    ("pointing the way", ("guide",),
     lambda p: np.maximum(np.abs(p[:, L_WRIST, 0]), np.abs(p[:, R_WRIST, 0]))),
    # the lowest pelvis of all clips, feet on the floor (not a jump's landing)
    ("crouch", ("slash", "dance-short", "bow", "kick", "punch", "guide"),
     lambda p: -_y(p, PELVIS) - 5 * np.maximum(_y(p, L_FOOT), _y(p, R_FOOT))),
]


def action_of(clip_id: str) -> str:
    """``dataset-2_walk-turn-left_happy_001`` (or ``M...``) -> ``walk-turn-left``."""
    parts = clip_id.removeprefix("M").split("_")
    return parts[1] if len(parts) > 2 and parts[0].startswith("dataset-") else parts[0]


def canonical(poses: np.ndarray) -> np.ndarray:
    """Each pose [T, 22, 3] moved to pelvis x = z = 0 and turned to face +Z (float64)."""
    p = poses.astype(np.float64) - poses[:, :1, :] * np.array([1.0, 0.0, 1.0])
    phi = M.facing_yaw(p)  # R_y(phi) (column vectors) takes the facing to +Z
    return np.einsum("tij,tkj->tki", M.rot_y(phi), p)


def pick(data: Path, split: str) -> list[dict]:
    ids = D.read_split(data, split)
    by_action: dict[str, list[str]] = {}
    for clip_id in ids:
        by_action.setdefault(action_of(clip_id), []).append(clip_id)
    cache: dict[str, np.ndarray] = {}

    def clip(clip_id: str) -> np.ndarray:
        if clip_id not in cache:
            cache[clip_id] = canonical(np.load(data / "new_joints" / f"{clip_id}.npy"))
        return cache[clip_id]

    out = []
    for name, actions, score in CHOICES:
        best = (-np.inf, "", 0)
        for clip_id in (c for a in actions for c in by_action.get(a, [])):
            s = score(clip(clip_id))
            t = int(np.argmax(s))
            if s[t] > best[0]:
                best = (float(s[t]), clip_id, t)
        if not best[1]:
            print(f"skipped {name!r}: no {split} clip of {actions}", file=sys.stderr)
            continue
        pose = clip(best[1])[best[2]]
        out.append({
            "name": name,
            "source": f"{best[1]} frame {best[2]}",
            "frame": best[2],
            "joints": np.round(pose, 4).tolist(),
        })
        print(f"{name:26s} {best[1]} frame {best[2]} (score {best[0]:.3f})", file=sys.stderr)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=Path("data/bandai"), help="pmg.data dataset root")
    ap.add_argument("--split", default="train")
    ap.add_argument("--out", type=Path, default=Path("../server/web/poses.json"))
    args = ap.parse_args(argv)
    poses = pick(args.data, args.split)
    # one pose per line: small diffs when a heuristic changes
    text = "[\n" + ",\n".join(json.dumps(p, separators=(",", ":")) for p in poses) + "\n]\n"
    args.out.write_text(text, encoding="utf-8")
    print(f"wrote {len(poses)} poses to {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
