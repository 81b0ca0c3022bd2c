"""Writes an evaluation folder (pmg.data layout) of two more HumanML3D clips the project
never trained on, from public repositories fetched as git mirrors (the tool's ``fetch``):
motion of the kind a user of HumanML3D brings, beside clip 012314
(models/scripts/golden_clip_folder.py).

- ``000000``: a high kick with the left leg (AMASS KIT ``kick_high_left02``), features,
  joints and HumanML3D's own four captions from ``EricGuoICT/HumanML3D`` at commit
  46853f4 (an early copy by HumanML3D's author; HumanML3D is MIT).
- ``000612``: a walk pushing something (AMASS Eyes Japan ``walk-16-push by hand``), the
  features from ``EricGuo5513/momask-codes``' example_data (MIT), cut from 199 to 196
  frames (the model's longest), joints from them. No snapshot holds its HumanML3D
  captions: the caption written here is ours, from the take's name.

The motions are AMASS's (non-commercial research terms): for evaluation only.

    python models/scripts/hml_mirror_folder.py --mirrors /work/.mirror --out /tmp/hml_more
    pmg-eval --bundle models/bundles/default --data /tmp/hml_more --seed S
"""

from __future__ import annotations

import argparse
import io
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pmg import motion as M  # noqa: E402

KIT_COMMIT = "46853f48a8dc00e0c98e57a3ccd6f9128c9124d0"
PUSH_CAPTION = ("a person walks forward while pushing something by hand#a/DET person/NOUN walk/VERB forward/ADV "
                "while/SCONJ push/VERB something/PRON by/ADP hand/NOUN#0.0#0.0")


def show(mirrors: Path, repo: str, rev: str, path: str) -> bytes:
    """A file of a mirrored repository at ``rev``."""
    git_dir = mirrors / repo / "repo"
    if not git_dir.is_dir():
        raise SystemExit(f"{git_dir}: not found; fetch github:{repo.replace('+', '/')} first")
    r = subprocess.run(["git", f"--git-dir={git_dir}", "show", f"{rev}:{path}"], capture_output=True)
    if r.returncode != 0:
        raise SystemExit(f"{repo} {rev}:{path}: {r.stderr.decode().strip()}")
    return r.stdout


def npy(data: bytes) -> np.ndarray:
    return np.load(io.BytesIO(data)).astype(np.float32)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mirrors", required=True, type=Path, help="folder of the fetched mirrors (owner+name/repo)")
    ap.add_argument("--out", required=True, type=Path)
    a = ap.parse_args(argv)
    kit = "EricGuoICT+HumanML3D"
    clips = {
        "000000": (npy(show(a.mirrors, kit, KIT_COMMIT, "HumanML3D/new_joint_vecs/000000.npy")),
                   npy(show(a.mirrors, kit, KIT_COMMIT, "HumanML3D/new_joints/000000.npy")),
                   show(a.mirrors, kit, KIT_COMMIT, "HumanML3D/texts/000000.txt").decode("utf-8")),
    }
    push = npy(show(a.mirrors, "EricGuo5513+momask-codes", "HEAD", "example_data/000612.npy"))[:196]
    clips["000612"] = (push, M.hml_to_joints(push).astype(np.float32), PUSH_CAPTION + "\n")
    for sub in ("new_joint_vecs", "new_joints", "texts"):
        (a.out / sub).mkdir(parents=True, exist_ok=True)
    for cid, (feats, joints, text) in clips.items():
        if feats.shape != (len(joints), M.HML_DIM) or joints.shape[1:] != (M.NUM_JOINTS, 3):
            raise SystemExit(f"{cid}: features {feats.shape} and joints {joints.shape} do not match")
        np.save(a.out / "new_joint_vecs" / f"{cid}.npy", feats)
        np.save(a.out / "new_joints" / f"{cid}.npy", joints)
        (a.out / "texts" / f"{cid}.txt").write_text(text, encoding="utf-8")
    (a.out / "test.txt").write_text("".join(f"{c}\n" for c in clips), encoding="utf-8")
    (a.out / "train.txt").write_text("", encoding="utf-8")
    print(f"{a.out}: {', '.join(f'{c} ({len(v[1])} frames)' for c, v in clips.items())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
