"""Writes a training folder (pmg.data layout): a dataset's train clips plus body-part
mixes, an experiment toward a model that knows more combinations of motion than its
data shows (issue 9: on motion it never saw, the default model does about what
interpolation does).

A mix takes the root, legs, spine, neck and head of train clip A and the arms (collars,
shoulders, elbows, wrists) of train clip B of another kind (the id's content word, e.g.
``walk`` or ``wave-both-hands``): the local joint rotations of both (``pmg.skeleton``'s
IK), B's for the arms, FK on A's skeleton (its frame 0), cut to the shorter clip, then
HumanML3D features (``pmg.motion.joints_to_hml``). Its caption is one of A's and one of
B's joined by "and". The train clips are linked, not copied; the normalization
(pmg_mean.npy, pmg_std.npy) is the source's, so a model trained on the source continues
on this folder with the same statistics:

    python models/scripts/mix_parts_folder.py --src models/data/bandai --out DIR --mixes 2000
    pmg-train --data DIR --out RUN --resume --state COPY_OF_STATE --steps S --threads 1

Measured (docs/training.md, "Body-part mixes"): 2,000 mixes beside the 4,928 Bandai train
samples, 3,000 steps from the default model's step 20,000, against a control run on the
Bandai folder alone: joint error on the CMU windows at 2 / 4 given frames 38.02 / 22.43 cm
against 38.73 / 23.66, on the Bandai test takes 13.32 / 8.60 against 14.23 / 9.13, clip
012314 unchanged. A hint, not yet a result: the control moves by as much between its own
checkpoints. Taken on to step 26,000, it is level with the default model: ahead in 3 of
the 6 cells (the CMU windows, 012314 and the Bandai takes at 2 and 4 given frames) and
behind in the other 3.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pmg import data as pdata  # noqa: E402
from pmg import motion as M  # noqa: E402
from pmg import skeleton as S  # noqa: E402

#: The arm joints (collars 13/14, shoulders 16/17, elbows 18/19, wrists 20/21), whose
#: local rotations come from clip B.
ARMS = (13, 14, 16, 17, 18, 19, 20, 21)
#: Shortest mix (frames of joints; the training data's shortest clips are 24 features).
MIN_FRAMES = 30


def kind(clip_id: str) -> str:
    """The content word of a Bandai id (``[M]dataset-N_<content>_<style>_<nnn>``), else
    the whole id (every clip its own kind)."""
    parts = clip_id.removeprefix("M").split("_")
    return parts[1] if len(parts) >= 4 else clip_id


def mix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Joints [n, 22, 3], n = the shorter length: A's root, legs, spine and head, B's arms
    (local rotations), on A's frame-0 skeleton."""
    n = min(len(a), len(b))
    a, b = np.asarray(a[:n], np.float64), np.asarray(b[:n], np.float64)
    q = S.inverse_kinematics(a)
    q[:, list(ARMS)] = S.inverse_kinematics(b)[:, list(ARMS)]
    return S.forward_kinematics(q, a[:, 0], S.skeleton_offsets(a[0]))


def _link(src: Path, dst: Path) -> None:
    if not dst.exists():
        os.symlink(src.resolve(), dst)


def write_folder(src: Path, out: Path, mixes: int, seed: int = 0) -> list[str]:
    """The mixes' ids, after writing ``out`` (see the module doc)."""
    train = pdata.read_split(src, "train")
    if len({kind(i) for i in train}) < 2:
        raise SystemExit(f"{src}: the train split has fewer than two kinds of clip to mix")
    for d in ("new_joint_vecs", "new_joints", "texts"):
        (out / d).mkdir(parents=True, exist_ok=True)
    for f in ("pmg_mean.npy", "pmg_std.npy"):
        shutil.copy(src / f, out / f)
    for i in train:
        _link(src / "new_joint_vecs" / f"{i}.npy", out / "new_joint_vecs" / f"{i}.npy")
        _link(src / "new_joints" / f"{i}.npy", out / "new_joints" / f"{i}.npy")
        _link(src / "texts" / f"{i}.txt", out / "texts" / f"{i}.txt")
    rng = np.random.default_rng(seed)
    ids: list[str] = []
    tries = 0
    while len(ids) < mixes:
        tries += 1
        if tries > 100 * max(mixes, 1):
            raise SystemExit(f"{src}: only {len(ids)} of {mixes} mixes after {tries} draws (clips too short?)")
        ia, ib = rng.choice(train, 2, replace=False)
        if kind(ia) == kind(ib):
            continue
        ja, jb = np.load(src / "new_joints" / f"{ia}.npy"), np.load(src / "new_joints" / f"{ib}.npy")
        if min(len(ja), len(jb)) < MIN_FRAMES:
            continue
        joints = mix(ja, jb)
        feats = M.joints_to_hml(joints)
        ca = pdata.read_captions(src / "texts" / f"{ia}.txt")
        cb = pdata.read_captions(src / "texts" / f"{ib}.txt")
        text = f"{ca[rng.integers(len(ca))].text} and {cb[rng.integers(len(cb))].text}"
        name = f"mix_{len(ids):05d}"
        np.save(out / "new_joint_vecs" / f"{name}.npy", feats.astype(np.float32))
        np.save(out / "new_joints" / f"{name}.npy", joints.astype(np.float32))
        (out / "texts" / f"{name}.txt").write_text(f"{text}#{text}#0.0#0.0\n", encoding="utf-8")
        ids.append(name)
    (out / "train.txt").write_text("".join(f"{x}\n" for x in [*train, *ids]), encoding="utf-8")
    return ids


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mix_parts_folder.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--src", required=True, help="dataset folder (pmg.data layout, with new_joints)")
    p.add_argument("--out", required=True)
    p.add_argument("--mixes", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    if a.mixes < 0:
        p.error("--mixes: at least 0")
    ids = write_folder(Path(a.src), Path(a.out), a.mixes, a.seed)
    print(f"{a.out}: {len(pdata.read_split(a.src, 'train'))} train clips linked, {len(ids)} mixes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
