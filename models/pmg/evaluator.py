"""A text-motion evaluator trained on our own data (issue 12): the embedding space in which
FID, R-precision, MM-Dist, diversity and multimodality are measured (pmg.quality).

The paper measures with two evaluators trained on HumanML3D (its MotionCLIP and the T2M
evaluator of Guo et al.), which we do not have. This is the same kind of model, trained
here with the same protocol, read top to bottom:

- motion encoder: a small transformer over the 263 HumanML3D dims (no absolute root
  channels: the T2M evaluator reads motions without them, paper section IV-A), normalized
  with the dataset's mean and std, embedded 4 frames at a time (a strided convolution, as
  the T2M evaluator's movement encoder downsamples by 4), a learned summary token, masked
  padding;
- text encoder: the frozen MiniLM token features (the bundle's text encoder) mean-pooled,
  then a trained two-layer projection;
- both L2-normalized into one space; trained contrastively (symmetric InfoNCE, as TMR),
  where pairs whose captions say the same thing (MiniLM cosine >= ``same_text``) are not
  counted as negatives of each other.

    pmg-train-evaluator --data models/data/bandai --out models/evaluator/bandai

writes ``checkpoint.pt`` (weights fp16, a few MB), ``log.jsonl`` and ``scores.json``: the
test split's text-to-motion R-precision (top-1/2/3 among 32: the T2M protocol), MM-Dist,
and the FID between the two halves of the test set (real vs real), so a reader can judge
how strong it is.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from pmg import motion as M
from pmg.model import dataclass_from_dict, sinusoid_table

FORMAT = "pmg-evaluator/1"


@dataclass
class EvaluatorConfig:
    motion_dim: int = M.HML_DIM
    text_dim: int = 384
    d_model: int = 128
    layers: int = 3
    heads: int = 4
    ffn: int = 256
    embed_dim: int = 128
    patch: int = 4  # frames per token
    max_frames: int = 200
    dropout: float = 0.1
    temperature: float = 0.1  # InfoNCE (TMR's value)
    same_text: float = 0.9  # caption cosine at or above which two pairs are not negatives

    @classmethod
    def from_dict(cls, d: dict) -> "EvaluatorConfig":
        return dataclass_from_dict(cls, d, "evaluator")


class MotionEncoder(nn.Module):
    """[B, T, 263] normalized features, [B, T] valid -> [B, E] unit vectors."""

    def __init__(self, c: EvaluatorConfig):
        super().__init__()
        self.patch = c.patch
        self.inp = nn.Conv1d(c.motion_dim, c.d_model, kernel_size=c.patch, stride=c.patch)
        self.summary = nn.Parameter(torch.zeros(c.d_model))
        self.register_buffer("pos", sinusoid_table(-(-c.max_frames // c.patch) + 1, c.d_model), persistent=False)
        layer = nn.TransformerEncoderLayer(c.d_model, c.heads, c.ffn, c.dropout, batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, c.layers, enable_nested_tensor=False)
        self.out = nn.Sequential(nn.LayerNorm(c.d_model), nn.Linear(c.d_model, c.embed_dim))

    def forward(self, x, valid):
        """x is zero at padded frames; a token is valid when its first frame is."""
        B, T, _ = x.shape
        pad = -T % self.patch
        x = F.pad(x, (0, 0, 0, pad))
        valid = F.pad(valid, (0, pad))[:, :: self.patch]
        h = self.inp(x.transpose(1, 2)).transpose(1, 2)  # [B, T / patch, d]
        h = h + self.pos[1:h.shape[1] + 1]
        h = torch.cat([(self.summary + self.pos[0]).expand(B, 1, -1), h], dim=1)
        keep = torch.cat([torch.ones(B, 1, dtype=torch.bool, device=x.device), valid], dim=1)
        h = self.blocks(h, src_key_padding_mask=~keep)
        return F.normalize(self.out(h[:, 0]), dim=-1)


class TextHead(nn.Module):
    """Mean-pooled frozen token features [B, Dt] -> [B, E] unit vectors."""

    def __init__(self, c: EvaluatorConfig):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(c.text_dim, 2 * c.embed_dim), nn.GELU(), nn.Dropout(c.dropout),
                                 nn.Linear(2 * c.embed_dim, c.embed_dim))

    def forward(self, pooled):
        return F.normalize(self.net(pooled), dim=-1)


class Evaluator(nn.Module):
    def __init__(self, config: EvaluatorConfig, mean263: np.ndarray, std263: np.ndarray):
        super().__init__()
        self.config = config
        self.motion = MotionEncoder(config)
        self.text = TextHead(config)
        self.register_buffer("mean", torch.as_tensor(mean263, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(std263, dtype=torch.float32))

    def loss(self, m, t, pooled):
        """Symmetric InfoNCE over a batch of matched (motion, text) embeddings; pairs whose
        captions are near-identical are masked out of each other's negatives."""
        c = self.config
        logits = m @ t.T / c.temperature
        with torch.no_grad():
            p = F.normalize(pooled, dim=-1)
            same = (p @ p.T) >= c.same_text
            same.fill_diagonal_(False)
        logits = logits.masked_fill(same, float("-inf"))
        target = torch.arange(len(m), device=m.device)
        return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))

    # -- what pmg.quality calls -------------------------------------------------------
    @torch.no_grad()
    def embed_motions(self, feats: Sequence[np.ndarray], batch: int = 64) -> np.ndarray:
        """Raw HumanML3D features (each [T, 263]) -> [N, E] float64."""
        self.eval()
        out = []
        for i in range(0, len(feats), batch):
            chunk = [np.asarray(f, np.float32)[: self.config.max_frames] for f in feats[i:i + batch]]
            x, valid = pad_motions(chunk)
            x = (torch.from_numpy(x) - self.mean) / self.std
            out.append(self.motion(x * torch.from_numpy(valid)[..., None], torch.from_numpy(valid)).double().numpy())
        return np.concatenate(out) if out else np.zeros((0, self.config.embed_dim))

    @torch.no_grad()
    def embed_texts(self, pooled: np.ndarray) -> np.ndarray:
        """Mean-pooled token features [N, Dt] -> [N, E] float64."""
        self.eval()
        return self.text(torch.as_tensor(pooled, dtype=torch.float32)).double().numpy()


def pad_motions(feats: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Right-pad [T_i, D] arrays to [B, T_max, D] (zeros) and their valid mask [B, T_max]."""
    T = max(len(f) for f in feats)
    x = np.zeros((len(feats), T, feats[0].shape[1]), np.float32)
    valid = np.zeros((len(feats), T), bool)
    for i, f in enumerate(feats):
        x[i, : len(f)] = f
        valid[i, : len(f)] = True
    return x, valid


# --------------------------------------------------------------------------------------------
# text features (frozen MiniLM, mean-pooled), cached per distinct caption
# --------------------------------------------------------------------------------------------


class PooledText:
    """Mean-pooled token features of the frozen text encoder, computed once per caption."""

    def __init__(self, kind: str = "minilm-l6-v2"):
        from pmg.text import load_text_encoder

        self.encoder = load_text_encoder(kind).eval()
        self.cache: dict[str, np.ndarray] = {}

    def __call__(self, texts: Sequence[str], batch: int = 128) -> np.ndarray:
        from pmg.text import mean_pooled

        todo = sorted({t for t in texts if t not in self.cache})
        with torch.no_grad():
            for i in range(0, len(todo), batch):
                chunk = todo[i:i + batch]
                ids, mask = self.encoder.tokenize(chunk)
                pooled = mean_pooled(self.encoder(ids, mask), mask != 0).numpy()
                self.cache.update(zip(chunk, pooled))
        return np.stack([self.cache[t] for t in texts]) if texts else np.zeros((0, self.encoder.dim), np.float32)


# --------------------------------------------------------------------------------------------
# checkpoint
# --------------------------------------------------------------------------------------------


def save_evaluator(model: Evaluator, path: Path, extra: dict) -> None:
    state = {k: (v.half() if v.is_floating_point() and k not in ("mean", "std") else v)
             for k, v in model.state_dict().items()}
    torch.save({"format": FORMAT, "config": asdict(model.config), "state": state, **extra}, path)


def load_evaluator(path: str | Path) -> Evaluator:
    ck = torch.load(path, map_location="cpu", weights_only=False)
    if ck.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} checkpoint (format {ck.get('format')!r})")
    state = {k: v.float() if v.is_floating_point() else v for k, v in ck["state"].items()}
    model = Evaluator(EvaluatorConfig.from_dict(ck["config"]), state["mean"].numpy(), state["std"].numpy())
    model.load_state_dict(state)
    return model.eval()


# --------------------------------------------------------------------------------------------
# data: every sample of a split, its features window and captions
# --------------------------------------------------------------------------------------------


@dataclass
class Pair:
    name: str
    feats: np.ndarray  # raw HumanML3D features [T, 263]
    captions: list[str]


def load_pairs(root: str | Path, split: str, min_frames: int = 40) -> list[Pair]:
    from pmg.data import build_samples

    samples, clips, _ = build_samples(root, split, min_frames=min_frames)
    return [Pair(s.name, clips[s.clip][s.start:s.end].astype(np.float32), list(s.captions)) for s in samples]


def dataset_mean_std(root: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """The 263 part of the dataset's 267 normalization."""
    from pmg.data import load_mean_std

    mean, std = load_mean_std(root)
    return mean[4:], std[4:]


# --------------------------------------------------------------------------------------------
# training
# --------------------------------------------------------------------------------------------


def _crop(f: np.ndarray, rng: np.random.Generator, min_frames: int) -> np.ndarray:
    """A random window of at least ``min_frames`` (or all of it), multiple-of-4 length, as the
    T2M evaluator's data loader does, so the encoder does not key on exact clip lengths."""
    n = len(f)
    if n <= min_frames:
        return f
    length = int(rng.integers(min_frames, n + 1)) // 4 * 4 or n
    a = int(rng.integers(0, n - length + 1))
    return f[a:a + length]


def train(data: str | Path, out: str | Path, *, steps: int = 3000, batch: int = 64, lr: float = 3e-4,
          seed: int = 0, threads: int | None = None, config: EvaluatorConfig | None = None,
          quiet: bool = False, crop_min: int = 40) -> dict:
    """Train an evaluator on ``data``'s train split; write checkpoint, log and scores to ``out``."""
    if threads:
        torch.set_num_threads(int(threads))
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    mean, std = dataset_mean_std(data)
    train_pairs = load_pairs(data, "train")
    test_pairs = load_pairs(data, "test")
    text = PooledText()
    text([c for p in train_pairs + test_pairs for c in p.captions])
    cfg = config or EvaluatorConfig(text_dim=text.encoder.dim)
    model = Evaluator(cfg, mean, std)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=lr, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / 200) * 0.5 * (1 + math.cos(math.pi * min(s, steps) / steps)))
    log = open(out / "log.jsonl", "w")
    mean_t, std_t = torch.from_numpy(mean), torch.from_numpy(std)
    t0 = time.time()
    order = rng.permutation(len(train_pairs))
    at = 0
    for step in range(1, steps + 1):
        if at + batch > len(order):
            order, at = rng.permutation(len(train_pairs)), 0
        idx = order[at:at + batch]
        at += batch
        pairs = [train_pairs[i] for i in idx]
        feats = [_crop(p.feats, rng, crop_min) for p in pairs]
        caps = [p.captions[int(rng.integers(len(p.captions)))] for p in pairs]
        x, valid = pad_motions(feats)
        x = (torch.from_numpy(x) - mean_t) / std_t * torch.from_numpy(valid)[..., None]
        pooled = torch.from_numpy(text(caps))
        model.train()
        loss = model.loss(model.motion(x, torch.from_numpy(valid)), model.text(pooled), pooled)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        if step % 50 == 0 or step == steps:
            rec = {"step": step, "loss": round(loss.item(), 5), "lr": sched.get_last_lr()[0],
                   "time": round(time.time() - t0, 1)}
            log.write(json.dumps(rec) + "\n")
            log.flush()
            if not quiet:
                print(f"pmg-train-evaluator: {json.dumps(rec)}", file=sys.stderr)
    log.close()
    model.eval()
    scores = evaluator_scores(model, test_pairs, text, seed=seed)
    scores.update(steps=steps, batch=batch, lr=lr, seed=seed, train_pairs=len(train_pairs),
                  test_pairs=len(test_pairs), train_seconds=round(time.time() - t0, 1),
                  parameters=sum(p.numel() for p in model.parameters()))
    save_evaluator(model, out / "checkpoint.pt", {"scores": scores, "data": str(data)})
    (out / "scores.json").write_text(json.dumps(scores, indent=1) + "\n")
    return scores


def evaluator_scores(model: Evaluator, pairs: Sequence[Pair], text: PooledText, seed: int = 0) -> dict:
    """How strong the evaluator is on held-out pairs: text-to-motion R-precision (top 1/2/3
    among 32, the T2M protocol) and MM-Dist with each sample's first caption, and the FID
    between two random halves of the set (real vs real)."""
    from pmg.quality import fid, retrieval_scores

    rng = np.random.default_rng(seed)
    m = model.embed_motions([p.feats for p in pairs])
    t = model.embed_texts(text([p.captions[0] for p in pairs]))
    r = retrieval_scores(m, t, rng)
    half = rng.permutation(len(m))
    a, b = half[: len(m) // 2], half[len(m) // 2:]
    return {**r, "fid_real_halves": fid(m[a], m[b]), "pairs": len(pairs)}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="pmg-train-evaluator", description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="dataset root (HumanML3D layout, with train and test splits)")
    ap.add_argument("--out", required=True, help="directory for checkpoint.pt, log.jsonl, scores.json")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    scores = train(a.data, a.out, steps=a.steps, batch=a.batch, lr=a.lr, seed=a.seed, threads=a.threads, quiet=a.quiet)
    print(json.dumps(scores))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
