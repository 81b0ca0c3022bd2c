"""Text-only walks: how far the root travels against how far the legs step.

    python models/scripts/walk_stance.py --bundle models/bundles/default \
        --data models/data/bandai [--seeds 4] [--frames 120] [--variant FILE.py] [--json OUT]

For each walk prompt (``pmg.evaluate.walk_prompts`` of the data's captions, as pmg-eval's
travel rows take them, or ``--prompt`` given once or more) and seed 0..N-1, one text-only
generation (the bundle's defaults), then:

- of the motion the service returns (``pmg.output.canonical_joints``, after ``--variant``
  has patched the output stages): its travel (root XZ, first to last frame), pmg-eval's
  planted-foot slide, root and all-joint acceleration;
- before the foot lock (``foot_lock=False``): over each ankle's contact spans (contact
  channel > 0.5, at least MIN_SPAN frames), the ankle's XZ travel along the root's as a
  share of the root's (``stance_share``). 0: the foot stays where it was planted while the
  body passes over it; 1: it slides along with the body. And the highest point of the ball
  of the foot in each swing of its contact channel (``pmg.footlock.swings``), the median
  over the prompt's swings (``swing_peak_m``);
- with ``--real-prefix TEXT``, the same swing peaks of the data's clips whose first
  caption starts with TEXT (their own contact channels), to compare with.

A share far above 0 says the model's legs step short of the pace its root goes: the foot
lock then either drags the foot or, out of the leg's reach, lets it go (docs/default-model.md,
"Not yet good"). ``--variant FILE.py`` runs FILE first (a patch of pmg.footlock, say), as
replay_eval.py does; the samples are the same for every variant (same seeds).
"""

from __future__ import annotations

import argparse
import json
import runpy
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pmg import evaluate as E  # noqa: E402
from pmg import footlock  # noqa: E402
from pmg import output as O  # noqa: E402
from pmg.decode import runs  # noqa: E402
from pmg.motion import HML_GROUPS, PMG_CONTACT  # noqa: E402

#: Contact spans shorter than this (frames) are a flicker of the channel, not a stance.
MIN_SPAN = 4


def stance_share(joints: np.ndarray, contact: np.ndarray) -> float:
    """The ankles' XZ travel along the root's over their contact spans, as a share of the
    root's travel there (NaN when no span is long enough or the root does not move).
    ``joints`` [N, 22, 3] before the foot lock, ``contact`` [N, 4] the raw channels."""
    root_m = foot_m = 0.0
    for _, _, j, _, col, _ in footlock.LEGS:  # the ankles and their contact columns
        for lo, hi in runs(np.asarray(contact)[:, col] > footlock.CONTACT_ON):
            if hi - lo < MIN_SPAN:
                continue
            r = joints[hi - 1, 0, [0, 2]] - joints[lo, 0, [0, 2]]
            nr = float(np.linalg.norm(r))
            if nr < 1e-9:
                continue
            root_m += nr
            foot_m += float((joints[hi - 1, j, [0, 2]] - joints[lo, j, [0, 2]]) @ r) / nr
    return foot_m / root_m if root_m > 0 else float("nan")


def swing_peaks(joints: np.ndarray, channels: np.ndarray) -> list[float]:
    """The ball of the foot's highest y in each swing of its contact channel (joints
    [N, 22, 3], channels [N, 4] the raw contact channels)."""
    return [float(np.asarray(joints)[lo:hi, j, 1].max())
            for _, _, _, j, _, col in footlock.LEGS for lo, hi in footlock.swings(np.asarray(channels)[:, col])]


def real_swing_peaks(root: str, prefix: str) -> list[float]:
    """swing_peaks of every clip of ``root`` (pmg.data layout) whose first caption starts
    with ``prefix``: its joints and its features' contact channels."""
    from pmg.data import load_features, read_captions

    out = []
    for txt in sorted((Path(root) / "texts").glob("*.txt")):
        if not read_captions(txt)[0].text.startswith(prefix):
            continue
        feats = load_features(Path(root) / "new_joint_vecs" / f"{txt.stem}.npy")
        joints = np.load(Path(root) / "new_joints" / f"{txt.stem}.npy")
        n = min(len(feats), len(joints))
        out += swing_peaks(joints[:n], feats[:n, HML_GROUPS["foot_contact"]])
    return out


def measure(raw: np.ndarray, contact_height) -> dict:
    """The figures of one text-only generation's raw features [N, 267]."""
    raw = np.asarray(raw, dtype=np.float64)
    given = np.zeros(len(raw), dtype=bool)
    out = O.canonical_joints(raw, given, contact_height=contact_height).astype(np.float32)
    unlocked = O.canonical_joints(raw, given, foot_lock=False, contact_height=contact_height)
    return {"travel_m": E.root_travel(out),
            "slide_m_s": E.planted_foot_slide([out])["speed"],
            "root_acc": E.root_acceleration([out]), "joint_acc": E.joint_acceleration([out]),
            "stance_share": stance_share(unlocked, raw[:, PMG_CONTACT]),
            "swing_peaks_m": swing_peaks(unlocked, raw[:, PMG_CONTACT])}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", required=True)
    p.add_argument("--data", help="a data folder whose captions give the walk prompts")
    p.add_argument("--prompt", action="append", help="a prompt (repeatable); instead of --data's")
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--frames", type=int, default=120)
    p.add_argument("--variant", help="a Python file run first (patches the output stages)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--real-prefix", help="also the swing peaks of --data's clips whose caption starts so")
    p.add_argument("--json")
    a = p.parse_args(argv)
    if not a.prompt and not a.data:
        p.error("give --data or --prompt")
    if a.seeds < 1:
        p.error("--seeds: at least 1")
    import torch

    from pmg.bundle import load_bundle
    from pmg.sampler import OrtRunner, generate_bundle

    if a.variant:
        runpy.run_path(a.variant)
    b = load_bundle(a.bundle)
    runner = OrtRunner(b, threads=a.threads)
    d = b.manifest["defaults"]
    prompts = a.prompt or E.walk_prompts(a.data)
    rows = []
    for text in prompts:
        for s in range(a.seeds):
            res = generate_bundle(runner, text, a.frames, [], stages=int(d["stages"]), steps=int(d["steps"]),
                                  guidance=float(d["guidance"]), generator=torch.Generator().manual_seed(s))
            rows.append({"prompt": text, "seed": s, **measure(res.raw, b.contact_height)})
    keys = ("travel_m", "slide_m_s", "root_acc", "joint_acc", "stance_share")
    print("| prompt | travel (m) | slide (m/s) | root acc. (m/s^2) | all-joint acc. (m/s^2) | stance share "
          "| swing peak (m, median) | swings |")
    print("|---|---|---|---|---|---|---|---|")
    for text in prompts:
        mine = [r for r in rows if r["prompt"] == text]
        peaks = [x for r in mine for x in r["swing_peaks_m"]]
        peak = f"{np.median(peaks):.3f}" if peaks else "-"
        print(f"| {text} | " + " | ".join(f"{np.nanmean([r[k] for r in mine]):.3f}" for k in keys)
              + f" | {peak} | {len(peaks)} |")
    out = {"bundle": a.bundle, "frames": a.frames, "rows": rows}
    if a.real_prefix is not None:
        if not a.data:
            p.error("--real-prefix needs --data")
        real = real_swing_peaks(a.data, a.real_prefix)
        out["real_swing_peaks_m"] = real
        if real:
            print(f"real clips of {a.data} captioned '{a.real_prefix}...': {len(real)} swings, ball peak median "
                  f"{np.median(real):.3f} m, 10th percentile {np.percentile(real, 10):.3f} m")
        else:
            print(f"real clips of {a.data} captioned '{a.real_prefix}...': no swing")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
