"""What each output stage costs in joint error: the stages of ``pmg.output`` run one at a
time on the same generations, at a fixed self-check trust. At trust 0 the motion before
the skeleton is the keyframes' smooth interpolation (the spline the self-check leans
toward, ``pmg.motion.interpolate_smooth``; the line with two keyframes), so the figures
say what the skeleton, the foot lock and the floor stage cost on it (docs/default-model.md,
"Self-check: the trust shrunk toward an even blend"; measured there before the spline,
on the line).

    python models/scripts/stage_costs.py --bundle models/bundles/default --data DIR \\
        [--seeds 4] [--placement centred] [--given 4] [--trust 0]

Placements and noise are pmg-eval's (``pmg.evaluate.given_frames``, ``_derive``); the
generations are the model's own (no self-check: the trust is the one given). Columns,
each on top of the one before unless said: ``blend`` (decoded, pose trust, the trust's
move), ``skeleton`` (IK/FK on the keyframes' bones), ``lock`` (feet pinned), ``swings``
(feet raised in their swings), ``floor`` (the floor stage on ``swings``: the shipped
stages), ``floor_only`` (the floor stage on ``skeleton``, no lock); and lerp. Prints the
mean joint error (cm) at the frames that were not given, pooled over the placements.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pmg import floor, output, skeleton  # noqa: E402
from pmg import evaluate as E  # noqa: E402
from pmg.motion import PMG_CONTACT  # noqa: E402


def stage_by_stage(raw: np.ndarray, given: np.ndarray, w: float, contact_height) -> dict[str, np.ndarray]:
    """Canonical joints [N, 22, 3] after each output stage (module doc), every frame
    known, given frames set to the decoded given poses as pmg.output does: its own stages
    (``pmg.output.decoded_joints``, ``run_stages``), with and without the foot lock."""
    raw = np.asarray(raw, np.float64)
    n = len(raw)
    dec = output.decoded_joints(raw, given, np.ones(n, bool), w)
    offsets = skeleton.frame_offsets(n, [(int(f), dec[f]) for f in np.nonzero(given)[0]])
    level = floor.floor_level(dec[given])
    shipped = output.run_stages(dec, raw[:, PMG_CONTACT], given, offsets, level, True, contact_height)
    unlocked = output.run_stages(dec, raw[:, PMG_CONTACT], given, offsets, level, False, contact_height)
    out = {"blend": dec, **shipped, "floor_only": unlocked["floor"]}
    for k in out:
        out[k] = np.array(out[k], np.float64)
        out[k][given] = dec[given]
    return out


def main(argv: list[str] | None = None) -> int:
    import torch

    from pmg.bundle import load_bundle
    from pmg.sampler import OrtRunner, generate_bundle

    p = argparse.ArgumentParser(prog="stage_costs.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", required=True)
    p.add_argument("--data", required=True, help="dataset folder (pmg.data layout); its test split is used")
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--clips", type=int, default=64)
    p.add_argument("--placement", default="random", choices=E.PLACEMENTS)
    p.add_argument("--given", type=int, default=4, help="given frames per placement (default 4)")
    p.add_argument("--trust", type=float, default=0.0, help="the self-check's trust to apply, in [0, 1] (default 0)")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    if not 0.0 <= a.trust <= 1.0:
        p.error("--trust: in [0, 1]")
    if a.seeds < 1 or a.clips < 1 or a.given < 1:
        p.error("--seeds, --clips and --given: at least 1")
    b = load_bundle(a.bundle)
    runner = OrtRunner(b, threads=a.threads)
    m = b.manifest["motion"]
    errors: dict[str, list[np.ndarray]] = {}
    for seed in range(a.seeds):
        clips, _ = E.load_clips(a.data, "test", a.clips, max(int(m["min_frames"]), a.given + 1), int(m["max_frames"]), seed)
        for ci, clip in enumerate(clips):
            n = len(clip.joints)
            frames = E.given_frames(n, a.given, seed, ci, a.placement)
            kfs = [(f, clip.joints[f]) for f in frames]
            g = torch.Generator().manual_seed(E._derive(seed, ci, a.given))
            res = generate_bundle(runner, clip.caption, n, kfs, generator=g)
            given = res.sample.stage_of_frame == 0
            cols = {k: res.transform.invert(v) for k, v in
                    stage_by_stage(res.raw, given, a.trust, b.contact_height).items()}
            cols["lerp"] = E.lerp_baseline(n, frames, clip.joints[frames])
            other = [t for t in range(n) if t not in set(frames)]
            for k, v in cols.items():
                errors.setdefault(k, []).append(E.joint_errors(v[other], clip.joints[other]).reshape(-1))
    print(f"{a.data}, {a.placement}, {a.given} given, trust {a.trust:g}, {a.seeds} seeds: joint error (cm)")
    for k, e in errors.items():
        print(f"  {k:>10}: {100 * float(np.concatenate(e).mean()):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
