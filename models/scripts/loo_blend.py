"""Leave-one-out trust: can the model's own check on the caller's keyframes tell how far to
trust it on motion it may not know? (An experiment for issue 9; measured, not shipped.)

On motion like its training data the model beats interpolation by far; on motion it never
saw (HumanML3D's clip 012314) it is level with it, or a little behind. A per-request
answer would be to ask the keyframes: hide each given frame in turn, generate from the
others, and compare, at the hidden frame, the model's pose and lerp's (from the same
others) with the real one. The weight ``w`` of ``lerp + w (model - lerp)`` over the
hidden frames that ``pmg.selfcheck.fit_trust`` fits (least squares, shrunk toward 0.5 as
far as the hidden frames disagree, clipped to [0, 1]) is the trust the keyframes earn, and
the returned motion is that blend of the full run and lerp. Both terms pass through every
keyframe, so the blend does too. Two forms are measured:

- ``loo_one``: one weight for the whole body;
- ``loo_two``: one for the root's XZ path and one for the pose around it.

Beside them: fixed blends (``--fixed``), the model and lerp. Per count of given frames it
prints the mean joint error at the frames that were not given (cm), the all-joint
acceleration (m/s^2, pmg.evaluate's) and the mean weights. It costs 1 + g generations per
placement of g given frames (the service would pay the same).

    python models/scripts/loo_blend.py --bundle models/bundles/default --data DIR \\
        [--seeds N] [--clips 64] [--placement random] [--counts 2,4,8] [--json OUT]

Placements and noise are pmg-eval's for the same seed (``pmg.evaluate.given_frames`` and
``_derive``), so the model's column is pmg-eval's K-default run.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pmg import evaluate as E  # noqa: E402
from pmg import selfcheck  # noqa: E402

FLAT = np.array([1.0, 0.0, 1.0])  # the root's XZ


def root_path(joints: np.ndarray) -> np.ndarray:
    """[..., 22, 3]: every joint moved by the root's XZ only (the path part of a motion)."""
    return np.broadcast_to(joints[..., :1, :] * FLAT, joints.shape)


def blend(model: np.ndarray, lerp: np.ndarray, w_path: float, w_pose: float) -> np.ndarray:
    """lerp + w_path (model's path - lerp's) + w_pose (model's pose - lerp's), the pose
    being the joints less the root's XZ."""
    m, l = np.asarray(model, np.float64), np.asarray(lerp, np.float64)
    return l + w_path * (root_path(m) - root_path(l)) + w_pose * ((m - root_path(m)) - (l - root_path(l)))


def weights(hidden: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> dict[str, float]:
    """The trust of one placement from its hidden frames [(model, lerp, real) poses]: one
    weight, and the path's and the pose's. 1.0 each where no frame could be hidden."""
    if not hidden:
        return {"one": 1.0, "path": 1.0, "pose": 1.0}
    m, l, r = (np.stack(x) for x in zip(*hidden))
    return {"one": selfcheck.fit_trust(m, l, r),
            "path": selfcheck.fit_trust(root_path(m), root_path(l), root_path(r)),
            "pose": selfcheck.fit_trust(m - root_path(m), l - root_path(l), r - root_path(r))}


def run(model: E.EvalModel, data: str, seeds: list[int], n_clips: int, placement: str,
        counts: list[int], log=lambda s: None) -> list[dict]:
    """One record per placement: the full run, lerp, the real motion, the given frames and
    the hidden frames' (model, lerp, real) poses."""
    d = model.defaults
    recs = []
    for seed in seeds:
        clips, _ = E.load_clips(data, "test", n_clips, max(model.min_frames, max(counts) + 1), model.max_frames, seed)
        for ci, clip in enumerate(clips):
            n = len(clip.joints)
            for g in counts:
                frames = E.given_frames(n, g, seed, ci, placement)
                kfs = [(f, clip.joints[f]) for f in frames]
                full = model.generate(clip.caption, n, kfs, d["stages"], d["steps"], d["guidance"],
                                      E._derive(seed, ci, g))
                hidden = []
                for i, f in enumerate(frames if g > 1 else []):
                    rest = [k for k in kfs if k[0] != f]
                    out = model.generate(clip.caption, n, rest, d["stages"], d["steps"], d["guidance"],
                                         E._derive(seed, ci, g, 100 + i))
                    rf = [k[0] for k in rest]
                    lerp_rest = E.lerp_baseline(n, rf, clip.joints[rf])
                    hidden.append((np.asarray(out[f], np.float64), lerp_rest[f].astype(np.float64),
                                   clip.joints[f].astype(np.float64)))
                recs.append({"seed": seed, "clip": clip.id, "given": g, "frames": frames,
                             "model": np.asarray(full, np.float64),
                             "lerp": E.lerp_baseline(n, frames, clip.joints[frames]).astype(np.float64),
                             "real": clip.joints.astype(np.float64), "hidden": hidden})
            log(f"seed {seed}: clip {ci + 1}/{len(clips)} {clip.id}")
    return recs


def score(recs: list[dict], fixed: list[float]) -> dict:
    """Per count of given frames: joint error (cm) and all-joint acceleration per column,
    the mean weights, the placements."""
    res = {}
    for g in sorted({r["given"] for r in recs}):
        rows = [r for r in recs if r["given"] == g]
        motions: dict[str, list[np.ndarray]] = {}
        errors: dict[str, list[np.ndarray]] = {}
        ws = []
        for r in rows:
            m, l = r["model"], r["lerp"]
            w = weights(r["hidden"])
            ws.append(w)
            cols = {"model": m, "lerp": l, **{f"fixed_{x:g}": blend(m, l, x, x) for x in fixed},
                    "loo_one": blend(m, l, w["one"], w["one"]), "loo_two": blend(m, l, w["path"], w["pose"])}
            other = [t for t in range(len(m)) if t not in set(r["frames"])]
            for c, mo in cols.items():
                motions.setdefault(c, []).append(mo)
                errors.setdefault(c, []).append(E.joint_errors(mo[other], r["real"][other]).reshape(-1))
        res[f"given_{g}"] = {
            "placements": len(rows),
            "joint_error_cm": {c: round(100 * float(np.concatenate(e).mean()), 2) for c, e in errors.items()},
            "joint_acceleration": {c: round(E.joint_acceleration(ms), 2) for c, ms in motions.items()},
            "mean_weight": {k: round(float(np.mean([w[k] for w in ws])), 3) for k in ("one", "path", "pose")}}
    return res


def render(res: dict) -> str:
    lines = []
    for key, r in res.items():
        cols = list(r["joint_error_cm"])
        w = r["mean_weight"]
        lines += [f"## {key.replace('_', ' ')} frames: {r['placements']} placements; mean weights one {w['one']},"
                  f" path {w['path']}, pose {w['pose']}", "",
                  "| | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|",
                  "| joint error (cm) | " + " | ".join(f"{r['joint_error_cm'][c]:.2f}" for c in cols) + " |",
                  "| all-joint acceleration (m/s^2) | "
                  + " | ".join(f"{r['joint_acceleration'][c]:.2f}" for c in cols) + " |", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="loo_blend.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", required=True)
    p.add_argument("--data", required=True, help="dataset folder (pmg.data layout); its test split is used")
    p.add_argument("--seeds", type=int, default=1, help="pmg-eval seeds 0..N-1 (default 1)")
    p.add_argument("--clips", type=int, default=64)
    p.add_argument("--placement", default="random", choices=E.PLACEMENTS)
    p.add_argument("--counts", default="2,4,8", help="counts of given frames, comma-separated (default 2,4,8)")
    p.add_argument("--fixed", default="0.9,0.7,0.5", help="fixed blend weights to show beside (default 0.9,0.7,0.5)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json")
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    try:
        counts = [int(x) for x in a.counts.split(",")]
        fixed = [float(x) for x in a.fixed.split(",") if x.strip()]
    except ValueError:
        p.error("--counts and --fixed: comma-separated numbers")
    if not counts or min(counts) < 1:
        p.error("--counts: each at least 1")
    if any(not 0.0 <= x <= 1.0 for x in fixed):
        p.error("--fixed: each weight in [0, 1]")
    if a.seeds < 1 or a.clips < 1:
        p.error("--seeds and --clips: at least 1")
    model = E.load_model(bundle=a.bundle, threads=a.threads)
    model.self_check = False  # the model's own motion: this script is the check, done here
    log = (lambda s: None) if a.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    res = score(run(model, a.data, list(range(a.seeds)), a.clips, a.placement, counts, log), fixed)
    print(render(res))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
