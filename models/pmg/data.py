"""Datasets in the HumanML3D / KIT-ML layout, PMG's 267-dim normalization, and a small
procedural dataset for tests and smoke runs.

Layout of a dataset root::

    new_joint_vecs/<id>.npy   float [T, 263] HumanML3D features
    new_joints/<id>.npy       float [T, 22, 3] joints (optional for training)
    texts/<id>.txt            lines "caption#tokens#from#to" (from/to seconds; 0#0 = whole clip)
    <split>.txt               one id per line (train, val, test, ...)
    pmg_mean.npy, pmg_std.npy float32 [267] (compute_mean_std)

See docs/motion.md for the rules and every choice made here.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from . import motion as M

FPS = M.FPS
MAX_CLIP_FRAMES = 200  # clips / sub-segments are kept when min_frames <= len < 200
MEAN_FILE = "pmg_mean.npy"
STD_FILE = "pmg_std.npy"
STD_EPS = 1e-6  # a std below this (a constant dim or group) is replaced by 1.0

# Groups whose std is replaced by the group mean, in 267 coordinates. The 263 part is
# HumanML3D's recipe (shifted by 4); of the 4 PMG dims, root x and z share one std
# (the floor plane has no preferred axis), yaw and root y keep their own.
STD_GROUPS_267: tuple[tuple[int, ...], ...] = (
    (0,), (1, 3), (2,),
    tuple(range(4, 5)), tuple(range(5, 7)), tuple(range(7, 8)), tuple(range(8, 71)),
    tuple(range(71, 197)), tuple(range(197, 263)), tuple(range(263, 267)),
)


class DatasetError(ValueError):
    """Bad dataset content; the message names the offending file."""


# ---------------------------------------------------------------------------
# Reading files
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Caption:
    text: str
    tokens: tuple[str, ...]
    start: float  # seconds; 0 and 0 = the whole clip
    end: float


def read_split(root: str | Path, split: str) -> list[str]:
    """Ids of ``root/<split>.txt`` (blank lines skipped, order kept)."""
    path = Path(root) / f"{split}.txt"
    if not path.is_file():
        raise DatasetError(f"{path}: split file not found")
    ids = [ln.strip() for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
    if not ids:
        raise DatasetError(f"{path}: split file lists no ids")
    return ids


def _parse_time(value: str, path: Path, lineno: int, what: str) -> float:
    try:
        t = float(value)
    except ValueError:
        raise DatasetError(f"{path}:{lineno}: malformed caption line: {what} {value!r} is not a number") from None
    if math.isnan(t):  # HumanML3D writes nan for "whole clip" in a few files
        return 0.0
    if math.isinf(t) or t < 0:
        raise DatasetError(f"{path}:{lineno}: malformed caption line: {what} {value!r} must be a finite time >= 0")
    return t


def read_captions(path: str | Path) -> list[Caption]:
    """Captions of one ``texts/<id>.txt`` file (``caption#tokens#from#to`` per line)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: caption file not found")
    caps: list[Caption] = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        parts = line.strip().split("#")
        if len(parts) != 4:
            raise DatasetError(
                f"{path}:{lineno}: malformed caption line (want 'caption#tokens#from#to', got {len(parts)} fields): {line!r}"
            )
        text = parts[0].strip()
        if not text:
            raise DatasetError(f"{path}:{lineno}: malformed caption line: empty caption")
        start = _parse_time(parts[2], path, lineno, "from")
        end = _parse_time(parts[3], path, lineno, "to")
        caps.append(Caption(text, tuple(parts[1].split()), start, end))
    if not caps:
        raise DatasetError(f"{path}: caption file is empty")
    return caps


def load_features(path: str | Path, dim: int = M.HML_DIM) -> np.ndarray:
    """A feature file [T, dim] as float32, checked (exists, 2-D, dim, finite, T >= 1)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: feature file not found")
    try:
        x = np.load(path, allow_pickle=False)
    except Exception as e:  # noqa: BLE001 - any unreadable file is a data error
        raise DatasetError(f"{path}: cannot read feature file ({e})") from None
    if x.ndim != 2 or x.shape[1] != dim or x.shape[0] < 1:
        raise DatasetError(f"{path}: wrong feature shape {x.shape}, expected [T, {dim}]")
    if not np.issubdtype(x.dtype, np.floating):
        raise DatasetError(f"{path}: feature dtype {x.dtype} is not floating point")
    if not np.all(np.isfinite(x)):
        bad = np.argwhere(~np.isfinite(x))[0]
        raise DatasetError(f"{path}: feature file has NaN/inf (first at frame {bad[0]}, dim {bad[1]})")
    return x.astype(np.float32)


# ---------------------------------------------------------------------------
# Samples
# ---------------------------------------------------------------------------


@dataclass
class Sample:
    name: str  # clip id, or "<id>_<caption line index>" for a caption's sub-segment
    clip: str
    start: int  # frame range of the clip (features) this sample covers
    end: int
    captions: list[str] = field(default_factory=list)

    @property
    def length(self) -> int:
        return self.end - self.start


def build_samples(
    root: str | Path,
    split: str,
    min_frames: int = 40,
    max_clip_frames: int = MAX_CLIP_FRAMES,
) -> tuple[list[Sample], dict[str, np.ndarray], dict[str, int]]:
    """(samples, clip features by id, counts) of a split, with the paper's rules:

    a clip is kept when ``min_frames <= len < max_clip_frames`` (otherwise it is skipped
    whole, sub-segments included, as the reference loader does); its captions with
    from = to = 0 describe the whole clip (one sample, all those captions); a caption
    with another range is its own sample ``clip[int(from*20):int(to*20)]``, kept under
    the same length rule. Every file is validated; bad data raises DatasetError.
    """
    root = Path(root)
    ids = read_split(root, split)
    samples: list[Sample] = []
    clips: dict[str, np.ndarray] = {}
    counts = {"ids": len(ids), "clips_kept": 0, "clips_skipped_length": 0, "segments": 0, "segments_skipped_length": 0}
    for cid in ids:
        feats = load_features(root / "new_joint_vecs" / f"{cid}.npy")
        caps = read_captions(root / "texts" / f"{cid}.txt")
        n = len(feats)
        if not (min_frames <= n < max_clip_frames):
            counts["clips_skipped_length"] += 1
            continue
        whole: list[str] = []
        used = False
        for i, c in enumerate(caps):
            if c.start == 0.0 and c.end == 0.0:
                whole.append(c.text)
                continue
            a, b = int(c.start * FPS), int(c.end * FPS)
            a, b = min(a, n), min(max(b, 0), n)
            if not (min_frames <= b - a < max_clip_frames):
                counts["segments_skipped_length"] += 1
                continue
            samples.append(Sample(f"{cid}_{i}", cid, a, b, [c.text]))
            counts["segments"] += 1
            used = True
        if whole:
            samples.append(Sample(cid, cid, 0, n, whole))
            used = True
        if used:
            clips[cid] = feats
            counts["clips_kept"] += 1
    return samples, clips, counts


def sample_raw267(sample: Sample, clips: dict[str, np.ndarray]) -> np.ndarray:
    """Raw 267 features of a whole sample: hml_to_pmg of its clip range (yaw and root
    relative to the sample's first frame)."""
    return M.hml_to_pmg(clips[sample.clip][sample.start:sample.end])


# ---------------------------------------------------------------------------
# Normalization
# ---------------------------------------------------------------------------


def _check_mean_std(mean, std, where: str) -> tuple[np.ndarray, np.ndarray]:
    mean = np.asarray(mean, dtype=np.float32).reshape(-1)
    std = np.asarray(std, dtype=np.float32).reshape(-1)
    if mean.shape != (M.PMG_DIM,) or std.shape != (M.PMG_DIM,):
        raise DatasetError(f"{where}: mean/std must have {M.PMG_DIM} values, got {mean.shape} and {std.shape}")
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std))):
        raise DatasetError(f"{where}: mean/std contain NaN/inf")
    if np.any(std <= 0):
        raise DatasetError(f"{where}: std has values <= 0")
    return mean, std


def mean_std_of(frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) [267] float32 of raw 267 frames [N, 267]: per-dim mean; per-dim std
    then replaced by its group mean (STD_GROUPS_267); std < STD_EPS -> 1.0."""
    x = np.asarray(frames, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != M.PMG_DIM or len(x) < 2:
        raise ValueError(f"need raw frames [N >= 2, {M.PMG_DIM}], got {x.shape}")
    mean = x.mean(axis=0)
    sd = x.std(axis=0)
    std = np.empty_like(sd)
    for g in STD_GROUPS_267:
        std[list(g)] = sd[list(g)].mean()
    std = np.where(std < STD_EPS, 1.0, std)
    return mean.astype(np.float32), std.astype(np.float32)


def compute_mean_std(
    root: str | Path, split: str = "train", min_frames: int = 40, write: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) [267] float32 over every frame of every sample of ``split`` (whole
    clips and caption sub-segments, as MotionDataset builds them, uncropped), written to
    ``root/pmg_mean.npy`` and ``root/pmg_std.npy`` unless ``write`` is False."""
    root = Path(root)
    samples, clips, _ = build_samples(root, split, min_frames=min_frames)
    if not samples:
        raise DatasetError(f"{root / (split + '.txt')}: no sample passes the length filter")
    frames = np.concatenate([sample_raw267(s, clips) for s in samples], axis=0)
    mean, std = mean_std_of(frames)
    if write:
        np.save(root / MEAN_FILE, mean)
        np.save(root / STD_FILE, std)
    return mean, std


def load_mean_std(root: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) float32 [267] from ``root/pmg_mean.npy`` and ``root/pmg_std.npy``."""
    root = Path(root)
    out = []
    for name in (MEAN_FILE, STD_FILE):
        path = root / name
        if not path.is_file():
            raise DatasetError(f"{path}: not found (run pmg.data.compute_mean_std)")
        try:
            out.append(np.load(path, allow_pickle=False))
        except Exception as e:  # noqa: BLE001
            raise DatasetError(f"{path}: cannot read ({e})") from None
        if out[-1].shape != (M.PMG_DIM,):
            raise DatasetError(f"{path}: shape {out[-1].shape}, expected ({M.PMG_DIM},)")
    return _check_mean_std(out[0], out[1], str(root / STD_FILE))


# ---------------------------------------------------------------------------
# Dataset
# ---------------------------------------------------------------------------


def crop_length(length: int, coin: str, unit_length: int = 4, max_frames: int = 196) -> int:
    """Crop length of a sample of ``length`` frames: 'single' floor(len/u)*u, 'double'
    (floor(len/u)-1)*u (falls back to single below one unit), capped at max_frames."""
    units = length // unit_length
    if coin == "double" and units > 1:
        units -= 1
    elif coin not in ("single", "double"):
        raise ValueError(f"coin must be 'single' or 'double', got {coin!r}")
    m = max(units * unit_length, min(length, unit_length))
    return min(m, max_frames)


class MotionDataset(torch.utils.data.Dataset):
    """Text-motion samples of a HumanML3D-layout dataset, as PMG trains on them.

    Item: ``{"motion": FloatTensor [T, 267] normalized, "length": T, "text": str,
    "name": str}``. The 267 conversion is done on the whole sample (clip or caption
    sub-segment) before the crop. Crop: coin in {single, single, double}, length from
    ``crop_length``, random start in train, 0 otherwise. The caption is one of the
    sample's captions at random.

    Randomness: with ``seed=None`` (default) training draws from numpy's global RNG (so a
    caller that seeds it per item, like pmg.train's SeededItems, controls every draw);
    with an int seed it uses a private generator (one per DataLoader worker). Non-train
    items are deterministic per index: drawn from ``default_rng((seed or 0, index))``.
    """

    def __init__(
        self,
        root: str | Path,
        split: str,
        mean: np.ndarray | None = None,
        std: np.ndarray | None = None,
        train: bool = True,
        min_frames: int = 40,
        max_frames: int = 196,
        unit_length: int = 4,
        seed: int | None = None,
        contact_height: Sequence[float] = M.DEFAULT_CONTACT_HEIGHT,
    ):
        self.root = Path(root)
        self.contact_height = tuple(float(h) for h in contact_height)
        self.split = split
        if mean is None or std is None:
            mean, std = load_mean_std(self.root)
        self.mean, self.std = _check_mean_std(mean, std, "MotionDataset mean/std")
        self.train = bool(train)
        self.min_frames, self.max_frames, self.unit_length = int(min_frames), int(max_frames), int(unit_length)
        if self.unit_length < 1 or self.max_frames < self.unit_length:
            raise ValueError("need unit_length >= 1 and max_frames >= unit_length")
        self.seed = seed
        self.samples, self._clips, self.counts = build_samples(self.root, split, min_frames=self.min_frames)
        if not self.samples:
            raise DatasetError(f"{self.root / (split + '.txt')}: no sample passes the length filter")
        self._rng: np.random.Generator | None = None
        self._rng_key: object = None
        # per sample, its frames' normalized keyframe encoding in the given dims
        # (float32 [len, 71]), computed on first use: every step of it is per frame, so a
        # crop's rows equal the crop's own encoding bit for bit (tests/test_train_state.py)
        self._given_mask = M.given_mask()
        self._given_cache: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.samples)

    def _generator(self, index: int):
        if not self.train:
            return np.random.default_rng((0 if self.seed is None else int(self.seed), int(index)))
        if self.seed is None:
            return np.random  # the global RNG (module functions mirror Generator's used here)
        info = torch.utils.data.get_worker_info()
        key = None if info is None else (info.id, info.seed)
        if self._rng is None or key != self._rng_key:
            extra = () if info is None else (info.id, info.seed % 2**63)
            self._rng = np.random.default_rng((int(self.seed), *extra))
            self._rng_key = key
        return self._rng

    def raw267(self, index: int) -> np.ndarray:
        """Raw (not normalized) 267 features of a whole sample, uncropped."""
        return sample_raw267(self.samples[index], self._clips)

    def _given_dims(self, index: int) -> np.ndarray:
        g = self._given_cache.get(index)
        if g is None:
            raw = self.raw267(index)
            enc = (M.keyframe_raw267(M.pmg_to_joints(raw), self.contact_height) - self.mean) / self.std
            g = self._given_cache[index] = np.ascontiguousarray(enc[:, self._given_mask], dtype=np.float32)
        return g

    def warm(self) -> None:
        """Compute every sample's cached keyframe encoding now (pmg-train does, before
        step 1, so that the steps of the first epoch cost what later ones do)."""
        for i in range(len(self.samples)):
            self._given_dims(i)

    def __getitem__(self, index: int) -> dict:
        s = self.samples[index]
        rng = self._generator(index)
        is_global = rng is np.random
        raw = self.raw267(index)
        coin = ("single", "single", "double")[int(rng.randint(3) if is_global else rng.integers(3))]
        m = crop_length(len(raw), coin, self.unit_length, self.max_frames)
        start = 0
        if self.train:
            hi = len(raw) - m + 1
            start = int(rng.randint(hi) if is_global else rng.integers(hi))
        k = int(rng.randint(len(s.captions)) if is_global else rng.integers(len(s.captions)))
        crop = raw[start:start + m]
        x = (crop - self.mean) / self.std
        # Every frame encoded as a keyframe would be (from its joints, as the service
        # encodes a user's pose), normalized and masked: training takes its given
        # frames from here so train and serve see the same given-frame values.
        # (= mask_given((keyframe_raw267(pmg_to_joints(crop)) - mean) / std), cached.)
        given = np.zeros((m, M.PMG_DIM), dtype=np.float32)
        given[:, self._given_mask] = self._given_dims(index)[start:start + m]
        return {
            "motion": torch.from_numpy(x.astype(np.float32)),
            "given": torch.from_numpy(given.astype(np.float32)),
            "length": int(m),
            "text": s.captions[k],
            "name": s.name,
        }


def collate(batch: Sequence[dict]) -> dict:
    """Pad items of MotionDataset to the longest: motion [B, Tmax, 267] (zeros after the
    end), valid [B, Tmax] bool, length LongTensor [B], text and name lists."""
    if not batch:
        raise ValueError("empty batch")
    lengths = [int(b["length"]) for b in batch]
    tmax = max(lengths)
    d = batch[0]["motion"].shape[-1]
    motion = torch.zeros(len(batch), tmax, d, dtype=torch.float32)
    given = torch.zeros(len(batch), tmax, d, dtype=torch.float32)
    valid = torch.zeros(len(batch), tmax, dtype=torch.bool)
    for i, (b, n) in enumerate(zip(batch, lengths)):
        motion[i, :n] = torch.as_tensor(b["motion"])[:n]
        if "given" in b:
            given[i, :n] = torch.as_tensor(b["given"])[:n]
        valid[i, :n] = True
    return {
        "motion": motion,
        "given": given,
        "valid": valid,
        "length": torch.tensor(lengths, dtype=torch.long),
        "text": [b["text"] for b in batch],
        "name": [b["name"] for b in batch],
    }


# ---------------------------------------------------------------------------
# Synthetic procedural dataset
# ---------------------------------------------------------------------------

# Rest pose (standing, arms down, facing +Z, left = +X): unit bone directions of my own
# design; bone lengths are the reference skeleton's.
_REST_DIRS = np.array(
    [
        [0, 0, 0], [0.9, -0.4, 0], [-0.9, -0.4, 0], [0, 1, -0.05], [0.03, -1, 0.0], [-0.03, -1, 0.0],
        [0, 1, 0.05], [0, -1, -0.06], [0, -1, -0.06], [0, 1, 0.08], [0, -0.45, 1], [0, -0.45, 1],
        [0, 1, 0.12], [0.55, 0.83, -0.05], [-0.55, 0.83, -0.05], [0, 1, 0.3], [1, -0.15, 0], [-1, -0.15, 0],
        [0.12, -1, 0.0], [-0.12, -1, 0.0], [0.05, -1, 0.12], [-0.05, -1, 0.12],
    ],
    dtype=np.float64,
)
_REST_DIRS[1:] /= np.linalg.norm(_REST_DIRS[1:], axis=-1, keepdims=True)
_REST_OFFSETS = _REST_DIRS * M.REFERENCE_BONE_LENGTHS[:, None]
_FOOT = [7, 8, 10, 11]


def _rx(a):
    a = np.asarray(a, dtype=np.float64)
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([o, z, z, z, c, -s, z, s, c], -1).reshape(a.shape + (3, 3))


def _ry(a):
    a = np.asarray(a, dtype=np.float64)
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([c, z, s, z, o, z, -s, z, c], -1).reshape(a.shape + (3, 3))


def _rz(a):
    a = np.asarray(a, dtype=np.float64)
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(a.shape + (3, 3))


def _pose_fk(local: dict[int, np.ndarray], heading: np.ndarray, n: int) -> np.ndarray:
    """Body joints [n, 22, 3] around a root at the origin. ``local[j]`` [n, 3, 3] rotates
    the bones below joint j (in its parent's frame); the root turns by ``heading`` about Y."""
    eye = np.broadcast_to(np.eye(3), (n, 3, 3))
    glob = [None] * M.NUM_JOINTS
    pos = np.zeros((n, M.NUM_JOINTS, 3))
    glob[0] = _ry(heading) @ local.get(0, eye)
    for j in range(1, M.NUM_JOINTS):
        p = M.PARENTS[j]
        pos[:, j] = pos[:, p] + np.einsum("nij,j->ni", glob[p], _REST_OFFSETS[j])
        glob[j] = glob[p] @ local.get(j, eye)
    return pos


def _place(body: np.ndarray, pin: str, lift: np.ndarray | None = None) -> np.ndarray:
    """Move body poses over the floor: the lowest foot joint at y = 0 (+ lift), and the
    root translated so that the pinned foot does not slide ('stance': the lower ankle,
    'both': the midpoint of the ankles)."""
    n = len(body)
    if pin == "stance":
        low = np.where(body[:, 7, 1] <= body[:, 8, 1], 7, 8)
        ref_now = body[np.arange(n), low]
        ref_next = body[np.minimum(np.arange(n) + 1, n - 1), low]  # same foot, next frame
        step = np.zeros((n, 3))
        step[1:] = -(ref_next[:-1] - ref_now[:-1])
    else:
        mid = 0.5 * (body[:, 7] + body[:, 8])
        step = np.zeros((n, 3))
        step[1:] = -(mid[1:] - mid[:-1])
    trans = np.cumsum(step, axis=0)
    trans[:, 1] = -body[:, _FOOT, 1].min(axis=1) + (0.0 if lift is None else lift)
    return body + trans[:, None, :]


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _locomotion(n, rng, speed_hz, hip_amp, knee_amp, arm_amp, lean, turn_rate, backward=False):
    t = np.arange(n) / FPS
    ph = 2 * np.pi * speed_hz * t + rng.uniform(0, 2 * np.pi)
    sgn = -1.0 if backward else 1.0
    hl, hr = sgn * hip_amp * np.sin(ph), -sgn * hip_amp * np.sin(ph)
    swing_l = np.maximum(0.0, sgn * np.cos(ph))
    swing_r = np.maximum(0.0, -sgn * np.cos(ph))
    local = {
        1: _rx(-hl - 0.05), 2: _rx(-hr - 0.05),
        4: _rx(knee_amp * swing_l + 0.05), 5: _rx(knee_amp * swing_r + 0.05),
        7: _rx(-0.3 * knee_amp * swing_l), 8: _rx(-0.3 * knee_amp * swing_r),
        3: _rx(np.full(n, lean)),
        16: _rx(arm_amp * np.sin(ph)) @ _rz(np.full(n, 0.1)),
        17: _rx(-arm_amp * np.sin(ph)) @ _rz(np.full(n, -0.1)),
        18: _rx(np.full(n, -0.35)), 19: _rx(np.full(n, -0.35)),
    }
    heading = rng.uniform(-np.pi, np.pi) + turn_rate * t
    return _place(_pose_fk(local, heading, n), "stance")


def _synth_walk(n, rng):
    return _locomotion(n, rng, rng.uniform(0.8, 1.0), rng.uniform(0.3, 0.4), 0.7, 0.35, 0.05, 0.0), [
        "a person walks forward", "someone walks straight ahead at a steady pace", "a man walks forward slowly"]


def _synth_turn_walk(n, rng):
    side = rng.choice(["left", "right"])
    rate = (1 if side == "left" else -1) * rng.uniform(0.5, 0.9)  # rad/s; + = towards +X (the left)
    return _locomotion(n, rng, 0.9, 0.32, 0.7, 0.3, 0.05, rate), [
        f"a person walks in a curve to the {side}", f"someone walks forward while turning {side}",
        f"a person walks and gradually turns to the {side}"]


def _synth_backward(n, rng):
    return _locomotion(n, rng, 0.7, 0.22, 0.5, 0.2, -0.02, 0.0, backward=True), [
        "a person walks backwards", "someone takes several steps backward", "a person walks back slowly"]


def _synth_run(n, rng):
    return _locomotion(n, rng, rng.uniform(1.3, 1.5), 0.5, 1.1, 0.8, 0.2, 0.0), [
        "a person runs forward", "someone jogs straight ahead", "a person is running quickly"]


def _still_local(n, rng, t):
    sway = 0.03 * np.sin(2 * np.pi * 0.3 * t + rng.uniform(0, 6.3))
    return {3: _rx(sway), 16: _rz(np.full(n, 0.1)), 17: _rz(np.full(n, -0.1)),
            18: _rx(np.full(n, -0.15)), 19: _rx(np.full(n, -0.15))}


def _synth_stand(n, rng):
    t = np.arange(n) / FPS
    local = _still_local(n, rng, t)
    local[12] = _ry(0.4 * np.sin(2 * np.pi * 0.15 * t))
    return _place(_pose_fk(local, np.full(n, rng.uniform(-np.pi, np.pi)), n), "both"), [
        "a person stands still and looks around", "someone stands in place", "a person is standing and turns the head"]


def _arm_raise_curve(n, rng):
    t = np.arange(n) / FPS
    dur = n / FPS
    up = _smoothstep((t - 0.15 * dur) / (0.2 * dur)) * (1 - _smoothstep((t - 0.7 * dur) / (0.2 * dur)))
    return t, up


def _synth_raise(n, rng):
    side = str(rng.choice(["left", "right"]))
    t, up = _arm_raise_curve(n, rng)
    local = _still_local(n, rng, t)
    j, s = (16, 1.0) if side == "left" else (17, -1.0)
    local[j] = _rz(s * (0.1 + 2.8 * up))  # abduct the arm up over the head
    return _place(_pose_fk(local, np.full(n, rng.uniform(-np.pi, np.pi)), n), "both"), [
        f"a person raises the {side} arm above the head and lowers it", f"someone lifts the {side} hand up",
        f"a person puts the {side} arm up in the air then down"]


def _synth_wave(n, rng):
    side = str(rng.choice(["left", "right"]))
    t, up = _arm_raise_curve(n, rng)
    local = _still_local(n, rng, t)
    j, e, s = (16, 18, 1.0) if side == "left" else (17, 19, -1.0)
    local[j] = _rz(s * (0.1 + 1.5 * up))  # upper arm out to the side
    wave = 0.5 * np.sin(2 * np.pi * 2.0 * t)
    local[e] = _rz(s * up * (1.3 + wave))  # forearm up, oscillating side to side
    return _place(_pose_fk(local, np.full(n, rng.uniform(-np.pi, np.pi)), n), "both"), [
        f"a person waves with the {side} hand", f"someone raises the {side} hand and waves hello",
        f"a person waves the {side} arm"]


def _crouch_local(n, depth, t, rng):
    local = _still_local(n, rng, t)
    local[1] = _rx(-1.2 * depth)
    local[2] = _rx(-1.2 * depth)
    local[4] = _rx(2.2 * depth)
    local[5] = _rx(2.2 * depth)
    local[7] = _rx(-1.0 * depth)
    local[8] = _rx(-1.0 * depth)
    local[3] = _rx(0.5 * depth)
    return local


def _synth_squat(n, rng):
    t = np.arange(n) / FPS
    dur = n / FPS
    depth = _smoothstep((t - 0.1 * dur) / (0.3 * dur)) * (1 - _smoothstep((t - 0.6 * dur) / (0.3 * dur)))
    local = _crouch_local(n, depth, t, rng)
    local[16] = _rx(-1.2 * depth) @ _rz(np.full(n, 0.1))  # arms forward for balance
    local[17] = _rx(-1.2 * depth) @ _rz(np.full(n, -0.1))
    return _place(_pose_fk(local, np.full(n, rng.uniform(-np.pi, np.pi)), n), "both"), [
        "a person squats down and stands back up", "someone bends the knees into a squat and rises",
        "a person does a squat"]


def _synth_jump(n, rng):
    t = np.arange(n) / FPS
    dur = n / FPS
    t0 = 0.3 * dur + rng.uniform(-0.05, 0.05) * dur  # take-off
    air = 0.45
    crouch = np.exp(-0.5 * ((t - (t0 - 0.2)) / 0.12) ** 2) + np.exp(-0.5 * ((t - (t0 + air + 0.15)) / 0.12) ** 2)
    depth = 0.45 * np.clip(crouch, 0, 1)
    local = _crouch_local(n, depth, t, rng)
    tau = np.clip(t - t0, 0, air)
    lift = np.where((t > t0) & (t < t0 + air), 0.5 * 9.81 * tau * (air - tau), 0.0)
    local[16] = _rz(0.1 + 2.5 * (lift > 0) * np.minimum(1, lift * 8))
    local[17] = _rz(-(0.1 + 2.5 * (lift > 0) * np.minimum(1, lift * 8)))
    return _place(_pose_fk(local, np.full(n, rng.uniform(-np.pi, np.pi)), n), "both", lift), [
        "a person jumps up in place", "someone jumps once with both feet", "a person crouches and jumps up"]


def _synth_turn(n, rng):
    t = np.arange(n) / FPS
    dur = n / FPS
    side = str(rng.choice(["left", "right"]))
    total = (1 if side == "left" else -1) * np.pi * rng.uniform(0.5, 1.0)
    frac = _smoothstep((t - 0.2 * dur) / (0.6 * dur))
    ph = 2 * np.pi * 1.0 * t
    stepping = (frac > 0) & (frac < 1)
    local = _still_local(n, rng, t)
    local[4] = _rx(0.6 * stepping * np.maximum(0, np.sin(ph)))
    local[5] = _rx(0.6 * stepping * np.maximum(0, -np.sin(ph)))
    local[1] = _rx(-0.3 * stepping * np.maximum(0, np.sin(ph)))
    local[2] = _rx(-0.3 * stepping * np.maximum(0, -np.sin(ph)))
    heading = rng.uniform(-np.pi, np.pi) + total * frac
    return _place(_pose_fk(local, heading, n), "both"), [
        f"a person turns around to the {side}", f"someone turns in place to their {side}",
        f"a person rotates the body to the {side} while standing"]


SYNTH_MOTIONS = {
    "walk": _synth_walk, "turn_walk": _synth_turn_walk, "walk_backward": _synth_backward, "run": _synth_run,
    "stand": _synth_stand, "raise_arm": _synth_raise, "wave": _synth_wave, "squat": _synth_squat,
    "jump": _synth_jump, "turn": _synth_turn,
}

_POS = {
    "a": "DET", "the": "DET", "person": "NOUN", "someone": "PRON", "man": "NOUN", "their": "DET",
    "and": "CCONJ", "then": "ADV", "while": "SCONJ", "to": "ADP", "in": "ADP", "with": "ADP", "at": "ADP",
    "above": "ADP", "into": "ADP", "for": "ADP", "of": "ADP", "up": "ADP", "down": "ADP", "back": "ADV",
    "forward": "ADV", "ahead": "ADV", "backward": "ADV", "backwards": "ADV", "around": "ADV", "once": "ADV",
    "slowly": "ADV", "quickly": "ADV", "gradually": "ADV", "straight": "ADV", "still": "ADV", "place": "NOUN",
    "left": "NOUN", "right": "NOUN", "arm": "NOUN", "hand": "NOUN", "head": "NOUN", "body": "NOUN",
    "feet": "NOUN", "knees": "NOUN", "squat": "NOUN", "curve": "NOUN", "pace": "NOUN", "air": "NOUN",
    "steps": "NOUN", "both": "DET", "several": "ADJ", "steady": "ADJ", "hello": "INTJ", "is": "AUX",
}


def _tokens(caption: str) -> str:
    """HumanML3D-style ``word/POS`` tokens (a crude tagger; unknown words are VERB)."""
    return " ".join(f"{w}/{_POS.get(w, 'VERB')}" for w in caption.lower().split())


def synth_clip(kind: str, n_frames: int, rng: np.random.Generator) -> tuple[np.ndarray, list[str]]:
    """World joints [n_frames + 1, 22, 3] of one procedural motion and its captions."""
    joints, caps = SYNTH_MOTIONS[kind](n_frames + 1, rng)
    shift = np.array([rng.uniform(-2, 2), 0.0, rng.uniform(-2, 2)])
    return (joints + shift).astype(np.float32), caps


def turning(joints: np.ndarray, degrees: float) -> np.ndarray:
    """World joints [N, 22, 3] turned about their first root position (vertical axis) by
    a yaw growing linearly from 0 to ``degrees`` over the frames: a turn, or with a
    reversed walk a turn while walking backwards (test motions for the file exporters)."""
    p = np.asarray(joints, np.float64)
    yaw = np.radians(np.linspace(0.0, degrees, len(p)))
    c = p[0, 0] * [1, 0, 1]
    return np.einsum("nij,nkj->nki", M.rot_y(yaw), p - c) + c


def write_synthetic_dataset(
    root: str | Path,
    n_clips: int = 40,
    seed: int = 0,
    min_frames: int = 48,
    max_frames: int = 196,
    val_fraction: float = 0.1,
    test_fraction: float = 0.1,
) -> dict:
    """Write a small procedural dataset in the HumanML3D layout and return a summary.

    Clips cycle through SYNTH_MOTIONS (walking, turning, running, standing, raising an
    arm, waving, squatting, jumping, turning in place) with randomized parameters,
    ``min_frames..max_frames`` feature frames each, converted with joints_to_hml;
    new_joints holds hml_to_joints of the features (as HumanML3D's new_joints). Three
    caption lines per clip (``caption#tokens#0.0#0.0``). Ids ``S00000``...; split files
    train/val/test (at least one id each), then pmg_mean/std of train. Deterministic for
    a seed.
    """
    if n_clips < 3:
        raise ValueError("n_clips must be >= 3 (one clip per split at least)")
    if not (40 <= min_frames <= max_frames < MAX_CLIP_FRAMES):
        raise ValueError(f"need 40 <= min_frames <= max_frames < {MAX_CLIP_FRAMES}")
    root = Path(root)
    for sub in ("new_joint_vecs", "new_joints", "texts"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    kinds = list(SYNTH_MOTIONS)
    ids = []
    kinds_used: dict[str, int] = {}
    for i in range(n_clips):
        kind = kinds[i % len(kinds)]
        n = int(rng.integers(min_frames, max_frames + 1))
        joints, caps = synth_clip(kind, n, rng)
        feats = M.joints_to_hml(joints)
        cid = f"S{i:05d}"
        np.save(root / "new_joint_vecs" / f"{cid}.npy", feats)
        np.save(root / "new_joints" / f"{cid}.npy", M.hml_to_joints(feats))
        (root / "texts" / f"{cid}.txt").write_text("".join(f"{c}#{_tokens(c)}#0.0#0.0\n" for c in caps), encoding="utf-8")
        ids.append(cid)
        kinds_used[kind] = kinds_used.get(kind, 0) + 1
    order = [ids[k] for k in rng.permutation(n_clips)]
    n_val = max(1, int(round(val_fraction * n_clips)))
    n_test = max(1, int(round(test_fraction * n_clips)))
    splits = {"val": order[:n_val], "test": order[n_val:n_val + n_test], "train": order[n_val + n_test:]}
    if not splits["train"]:
        raise ValueError("no clip left for train; use more clips or smaller fractions")
    for name, lst in splits.items():
        (root / f"{name}.txt").write_text("".join(f"{x}\n" for x in sorted(lst)), encoding="utf-8")
    (root / "all.txt").write_text("".join(f"{x}\n" for x in ids), encoding="utf-8")
    compute_mean_std(root, "train")
    summary = {
        "clips": n_clips, "seed": seed, "kinds": kinds_used,
        "splits": {k: len(v) for k, v in splits.items()},
        "license": "procedural, generated by pmg.data.write_synthetic_dataset (no external data)",
    }
    (root / "synthetic.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return summary


def synth_main(argv: Sequence[str] | None = None) -> int:
    """``pmg-synth-data ROOT --clips N --seed S``."""
    p = argparse.ArgumentParser(prog="pmg-synth-data", description="write a small procedural motion dataset (HumanML3D layout)")
    p.add_argument("root", help="output directory")
    p.add_argument("--clips", type=int, default=40, help="number of clips (>= 3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--min-frames", type=int, default=48)
    p.add_argument("--max-frames", type=int, default=196)
    a = p.parse_args(argv)
    try:
        s = write_synthetic_dataset(a.root, n_clips=a.clips, seed=a.seed, min_frames=a.min_frames, max_frames=a.max_frames)
    except ValueError as e:
        p.error(str(e))
    print(json.dumps(s))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(synth_main())
