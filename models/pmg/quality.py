"""The paper's distribution metrics (issue 12), with the T2M definitions (Guo et al. 2022)
and the paper's AVE, as plain numpy on embeddings (pmg.evaluator) and joints.

- FID: Frechet distance between Gaussians fitted to two sets of motion embeddings.
- R-precision top-1/2/3: the texts and motions are shuffled into pools of 32 matched
  pairs; for each text, is its own motion among the k nearest of the 32 (Euclidean)?
- MM-Dist: mean Euclidean distance between each text and its own motion.
- Diversity: mean distance between two random sets of ``pairs`` motions (T2M: 300).
- Multimodality: for each text (with its frames), mean distance between random pairs of
  the motions generated for it (T2M: 10 pairs over 100 texts).
- AVE (the paper's, from [54]): per joint, the variance over time of each coordinate; the
  distance between the generated and the real motion's variance vectors, averaged over
  joints (AVE_joints) or for the root alone (AVE_root), then over motions.
- ``mean_ci``: mean and half-width of its 95% confidence interval over replications.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

POOL = 32  # R-precision pool: 1 matched motion + 31 others (the T2M protocol)


def _psd_sqrt(a: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh((a + a.T) / 2)
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T


def fid(a: np.ndarray, b: np.ndarray) -> float:
    """Frechet distance between N(mu_a, S_a) and N(mu_b, S_b) fitted to [N, E] embeddings:
    |mu_a - mu_b|^2 + tr(S_a + S_b - 2 (S_a^1/2 S_b S_a^1/2)^1/2)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or len(a) < 2 or len(b) < 2:
        raise ValueError(f"fid needs two [N >= 2, E] sets of one width, got {a.shape} and {b.shape}")
    mu = a.mean(0) - b.mean(0)
    sa, sb = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    r = _psd_sqrt(sa)
    cross = np.sqrt(np.clip(np.linalg.eigvalsh(r @ sb @ r), 0.0, None)).sum()
    return float(mu @ mu + np.trace(sa) + np.trace(sb) - 2.0 * cross)


def retrieval_scores(motions: np.ndarray, texts: np.ndarray, rng: np.random.Generator,
                     pool: int = POOL) -> dict:
    """R-precision top-1/2/3 (text to motion, pools of ``pool``) and MM-Dist of matched rows.
    Rows that do not fill a last pool are left out of R-precision (as T2M drops them)."""
    m, t = np.asarray(motions, np.float64), np.asarray(texts, np.float64)
    if m.shape != t.shape:
        raise ValueError(f"motions {m.shape} and texts {t.shape} must be matched rows")
    order = rng.permutation(len(m))
    hits = np.zeros(3)
    n = 0
    for i in range(0, len(order) - pool + 1, pool):
        idx = order[i:i + pool]
        d = np.linalg.norm(t[idx][:, None, :] - m[idx][None, :, :], axis=-1)  # [text, motion]
        rank = (d < d.diagonal()[:, None]).sum(1)  # motions nearer than its own
        hits += [(rank < k).sum() for k in (1, 2, 3)]
        n += pool
    return {"r_precision": [float(h / n) if n else None for h in hits],
            "mm_dist": float(np.linalg.norm(m - t, axis=-1).mean()) if len(m) else None,
            "r_precision_rows": n}


def diversity(motions: np.ndarray, rng: np.random.Generator, pairs: int = 300) -> float:
    m = np.asarray(motions, np.float64)
    if len(m) < 2:
        raise ValueError("diversity needs at least 2 motions")
    k = min(pairs, len(m))
    a, b = rng.choice(len(m), k, replace=False), rng.choice(len(m), k, replace=False)
    return float(np.linalg.norm(m[a] - m[b], axis=-1).mean())


def multimodality(groups: Sequence[np.ndarray], rng: np.random.Generator, pairs: int = 10) -> float:
    """``groups``: per text, the [n >= 2, E] embeddings of the motions generated for it."""
    d = []
    for g in groups:
        g = np.asarray(g, np.float64)
        if len(g) < 2:
            raise ValueError("multimodality needs at least 2 motions per text")
        a, b = rng.choice(len(g), pairs), rng.choice(len(g), pairs)
        keep = a != b
        d.append(np.linalg.norm(g[a[keep]] - g[b[keep]], axis=-1))
    return float(np.concatenate(d).mean())


def _variance_error(gen: np.ndarray, real: np.ndarray) -> np.ndarray:
    """Per joint: |var_t(gen) - var_t(real)| over x, y, z (L2) -> [J]."""
    g, r = np.asarray(gen, np.float64), np.asarray(real, np.float64)
    if g.shape[1:] != r.shape[1:] or g.ndim != 3:
        raise ValueError(f"AVE needs joints [N, J, 3] of one skeleton, got {g.shape} and {r.shape}")
    return np.linalg.norm(g.var(axis=0) - r.var(axis=0), axis=-1)


def ave(gen: Sequence[np.ndarray], real: Sequence[np.ndarray]) -> dict:
    """AVE_root and AVE_joints (m^2) of matched generated / real joint sequences."""
    e = np.stack([_variance_error(g, r) for g, r in zip(gen, real)])
    return {"ave_root": float(e[:, 0].mean()), "ave_joints": float(e.mean())}


def mean_ci(values: Sequence[float]) -> dict:
    """Mean and the half-width of its 95% confidence interval (normal, 1.96 std / sqrt(n);
    the T2M convention), over replications."""
    v = np.asarray([x for x in values if x is not None], np.float64)
    if len(v) == 0:
        return {"mean": None, "ci95": None, "n": 0}
    half = 1.96 * v.std(ddof=0) / math.sqrt(len(v)) if len(v) > 1 else None
    return {"mean": float(v.mean()), "ci95": None if half is None else float(half), "n": int(len(v))}
