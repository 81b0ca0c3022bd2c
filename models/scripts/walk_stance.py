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
  body passes over it; 1: it slides along with the body.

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
from pmg import output as O  # noqa: E402
from pmg.decode import runs  # noqa: E402
from pmg.motion import PMG_CONTACT  # noqa: E402

#: Contact spans shorter than this (frames) are a flicker of the channel, not a stance.
MIN_SPAN = 4
ANKLES = ((7, 0), (8, 2))  # (joint, contact column) per leg


def stance_share(joints: np.ndarray, contact: np.ndarray) -> float:
    """The ankles' XZ travel along the root's over their contact spans, as a share of the
    root's travel there (NaN when no span is long enough or the root does not move).
    ``joints`` [N, 22, 3] before the foot lock, ``contact`` [N, 4] the raw channels."""
    root_m = foot_m = 0.0
    for j, col in ANKLES:
        for lo, hi in runs(np.asarray(contact)[:, col] > 0.5):
            if hi - lo < MIN_SPAN:
                continue
            r = joints[hi - 1, 0, [0, 2]] - joints[lo, 0, [0, 2]]
            nr = float(np.linalg.norm(r))
            if nr < 1e-9:
                continue
            root_m += nr
            foot_m += float((joints[hi - 1, j, [0, 2]] - joints[lo, j, [0, 2]]) @ r) / nr
    return foot_m / root_m if root_m > 0 else float("nan")


def measure(raw: np.ndarray, contact_height) -> dict:
    """The figures of one text-only generation's raw features [N, 267]."""
    raw = np.asarray(raw, dtype=np.float64)
    given = np.zeros(len(raw), dtype=bool)
    out = O.canonical_joints(raw, given, contact_height=contact_height).astype(np.float32)
    unlocked = O.canonical_joints(raw, given, foot_lock=False, contact_height=contact_height)
    return {"travel_m": float(np.linalg.norm(out[-1, 0, [0, 2]] - out[0, 0, [0, 2]])),
            "slide_m_s": E.planted_foot_slide([out])["speed"],
            "root_acc": E.root_acceleration([out]), "joint_acc": E.joint_acceleration([out]),
            "stance_share": stance_share(unlocked, raw[:, PMG_CONTACT])}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", required=True)
    p.add_argument("--data", help="a data folder whose captions give the walk prompts")
    p.add_argument("--prompt", action="append", help="a prompt (repeatable); instead of --data's")
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--frames", type=int, default=120)
    p.add_argument("--variant", help="a Python file run first (patches the output stages)")
    p.add_argument("--threads", type=int, default=2)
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
    print("| prompt | travel (m) | slide (m/s) | root acc. (m/s^2) | all-joint acc. (m/s^2) | stance share |")
    print("|---|---|---|---|---|---|")
    for text in prompts:
        mine = [r for r in rows if r["prompt"] == text]
        print(f"| {text} | " + " | ".join(f"{np.nanmean([r[k] for r in mine]):.3f}" for k in keys) + " |")
    if a.json:
        Path(a.json).write_text(json.dumps({"bundle": a.bundle, "frames": a.frames, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
