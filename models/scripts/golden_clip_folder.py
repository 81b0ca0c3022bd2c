"""Writes a one-clip evaluation folder (pmg.data layout) from HumanML3D clip 012314 in
the shared data folder: motion from another source than the Bandai Namco training data
(a tennis serve from the Eyes Japan set, retargeted by HumanML3D), so that

    pmg-eval --bundle models/bundles/default --data DIR --seed S

measures the model on it. The clip ships without its HumanML3D captions; the caption
written here describes it ("a person serves a tennis ball overhead with the right hand").

    python models/scripts/golden_clip_folder.py --out /tmp/hml_other
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from shared_folder import SHARED  # noqa: E402

CLIP = "012314"
CAPTION = "a person serves a tennis ball overhead with the right hand#a/DET person/NOUN#0.0#0.0"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path)
    args = ap.parse_args()
    src = SHARED / "data" / "humanml3d" / "HumanML3D"
    for sub in ("new_joint_vecs", "new_joints"):
        f = src / sub / f"{CLIP}.npy"
        if not f.is_file():
            raise SystemExit(f"{f} not found (the shared data folder: {SHARED})")
        (args.out / sub).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(f, args.out / sub / f"{CLIP}.npy")
    (args.out / "texts").mkdir(parents=True, exist_ok=True)
    (args.out / "texts" / f"{CLIP}.txt").write_text(CAPTION + "\n")
    for split in ("train", "test"):
        (args.out / f"{split}.txt").write_text(CLIP + "\n")
    print(f"wrote {args.out}: clip {CLIP}, {SHARED}")


if __name__ == "__main__":
    main()
