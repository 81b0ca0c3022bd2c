"""PMG training (paper Algorithm 1, with the official code's choices; docs/training.md).

    pmg-train --config models/configs/small.toml --data DATA_DIR --out RUN_DIR [--steps N]
              [--device cpu|cuda] [--resume] [--state PATH] [--batch-size N] [--quiet]
    torchrun --nproc_per_node 2 -m pmg.train --config ... (DDP)

Per sample of a batch: n_f ~ U{1..N_f} given frames at random positions (none with
probability zeta), the stage partition, a stage k ~ U{1..n_stages}; the caption
replaced by "" with probability eta; given frames masked to their 71 given dims;
with probability tau (k > 1) the frames of stages 1..k-1 are replaced by the EMA
model's x0 predictions from lightly noised inputs (pseudo-frame replacement); then the
stage-k frames are noised at t ~ U{0..999} and the model regresses x0 (MSE on the
stage-k frames only).

RUN_DIR gets: checkpoint.pt (latest; the final one at the end), config.json, log.jsonl.
checkpoint.pt = {"format": "pmg-checkpoint/1", "config": full config dict, "model",
"ema" (state dicts), "optimizer", "scaler", "step", "epoch", "batch_in_epoch", "rng",
"counters", "normalization": {"mean", "std"}, "provenance"}; load it with
load_checkpoint(path) -> (config, model with the EMA weights).

--state PATH: with every checkpoint also one compact resume state (compact_state,
"pmg-state/1": the checkpoint with fp16 AdamW moments, plus the log), overwritten in
place; `--resume --state PATH` continues from it where RUN_DIR does not exist.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import math
import os
import random
import subprocess
import sys
import time
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from pmg.config import Config, load_config
from pmg.diffusion import NUM_TRAIN_TIMESTEPS, q_sample, x0_loss
from pmg.losses import foot_contact_loss
from pmg.model import PMGModel, count_parameters, load_checkpoint  # noqa: F401 (re-exported)
from pmg.partition import stages_torch
from pmg.slots import build_cond, build_targets, cond_slots, gather_slots, scatter_slots

CHECKPOINT = "checkpoint.pt"
LOG = "log.jsonl"
STATE_FORMAT = "pmg-state/1"
STATE_MAX_BYTES = 60_000_000  # a --state file is meant to live in the repository


# ---------------------------------------------------------------------------------------------
# data: a resumable order, and per-item seeds so a sample's random crop does not depend on
# worker count or on where a run was resumed
# ---------------------------------------------------------------------------------------------


def _item_seed(seed: int, epoch: int, idx: int) -> int:
    h = hashlib.blake2b(f"{seed}:{epoch}:{idx}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") & 0x7FFF_FFFF


class SeededItems(Dataset):
    """Wraps a dataset: item (idx, epoch) is drawn with python/numpy/torch global RNGs seeded
    from (seed, epoch, idx); the caller's RNG states are restored afterwards."""

    def __init__(self, ds, seed: int):
        self.ds, self.seed = ds, int(seed)

    def __len__(self):
        return len(self.ds)

    def __getitem__(self, key):
        idx, epoch = key
        s = _item_seed(self.seed, epoch, idx)
        saved = random.getstate(), np.random.get_state(), torch.get_rng_state()
        random.seed(s)
        np.random.seed(s)
        torch.default_generator.manual_seed(s)  # the CPU generator only: CUDA streams untouched
        try:
            return self.ds[idx]
        finally:
            random.setstate(saved[0])
            np.random.set_state(saved[1])
            torch.set_rng_state(saved[2])


class ResumableSampler(DistributedSampler):
    """DistributedSampler (shuffled by seed + epoch, sharded by rank) that yields
    (index, epoch) and can skip the items of batches already trained on in this epoch."""

    def __init__(self, dataset, num_replicas: int, rank: int, seed: int):
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=True, seed=seed, drop_last=True)
        self.skip = 0

    def set_position(self, epoch: int, skip: int) -> None:
        self.set_epoch(epoch)
        self.skip = skip

    def __iter__(self):
        for i in list(super().__iter__())[self.skip :]:
            yield (i, self.epoch)

    def __len__(self):
        return self.num_samples - self.skip


# ---------------------------------------------------------------------------------------------
# text features (frozen encoder): cached per caption
# ---------------------------------------------------------------------------------------------


class TextFeatures:
    """Features of captions from a frozen encoder.

    With the cache on, each caption is encoded once, alone (so its features do not depend on
    which batch it first came in: resumed runs stay bit-exact), and kept on the CPU; a batch
    is assembled by padding. Captions longer than the encoder's max_tokens lose words from
    the end until they fit (counted in `truncated`; at inference long text is an error).
    """

    def __init__(self, encoder, device, cache: bool = True):
        self.encoder, self.device, self.use_cache = encoder, device, cache
        self.cache: dict[str, torch.Tensor] = {}
        self.fitted: dict[str, str] = {}
        self.truncated = 0

    def _fit(self, text: str) -> str:
        if text in self.fitted:
            return self.fitted[text]
        out = text
        tok, m = self.encoder.tokenizer, self.encoder.max_tokens
        if len(tok.encode(out).ids) > m:
            words = out.split()
            while words and len(tok.encode(" ".join(words)).ids) > m:
                words.pop()
            out = " ".join(words)
            self.truncated += 1
        self.fitted[text] = out
        return out

    def _encode(self, texts):
        f, v = self.encoder.encode(texts)
        return f.float(), v

    def warm(self, texts) -> int:
        """Encode (and cache) every caption of `texts` now, each alone as __call__ would,
        so that the steps of the first epochs do not pay for the encoder. Returns the
        number of captions newly encoded. No-op without the cache."""
        if not self.use_cache:
            return 0
        n = 0
        for t in dict.fromkeys(self._fit(t) for t in texts):
            if t not in self.cache:
                f, v = self._encode([t])
                self.cache[t] = f[0, : int(v[0].sum())].cpu()
                n += 1
        return n

    def __call__(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        texts = [self._fit(t) for t in texts]
        if not self.use_cache:
            f, v = self._encode(texts)
            return f.to(self.device), v.to(self.device)
        for t in dict.fromkeys(texts):
            if t not in self.cache:
                f, v = self._encode([t])
                self.cache[t] = f[0, : int(v[0].sum())].cpu()
        rows = [self.cache[t] for t in texts]
        L = max(r.shape[0] for r in rows)
        feats = torch.zeros(len(rows), L, rows[0].shape[1])
        valid = torch.zeros(len(rows), L, dtype=torch.bool)
        for i, r in enumerate(rows):
            feats[i, : r.shape[0]] = r
            valid[i, : r.shape[0]] = True
        return feats.to(self.device), valid.to(self.device)


# ---------------------------------------------------------------------------------------------
# EMA
# ---------------------------------------------------------------------------------------------


@torch.no_grad()
def ema_update(ema: torch.nn.Module, model: torch.nn.Module, decay: float, copy_only: bool) -> None:
    """w_ema <- decay w_ema + (1 - decay) w over the whole state dict (a copy if copy_only)."""
    src = model.state_dict()
    for k, e in ema.state_dict().items():
        m = src[k]
        if copy_only or not e.dtype.is_floating_point:
            e.copy_(m)
        else:
            e.mul_(decay).add_(m.to(e.dtype), alpha=1.0 - decay)


# ---------------------------------------------------------------------------------------------
# one batch of Algorithm 1
# ---------------------------------------------------------------------------------------------


def given_dim_mask(device) -> torch.Tensor:
    from pmg.motion import given_mask

    return torch.as_tensor(given_mask(), device=device).float()


def draw_given(lengths: torch.Tensor, T: int, max_given: int, zeta: float, g: torch.Generator) -> torch.Tensor:
    """[B, T] bool: n_f ~ U{1..N_f} distinct random frames per row (0 with probability zeta)."""
    B = lengths.shape[0]
    n_f = torch.randint(1, max_given + 1, (B,), generator=g)
    none = torch.rand(B, generator=g) < zeta
    n_f = torch.where(none, torch.zeros_like(n_f), torch.minimum(n_f, lengths))
    scores = torch.rand(B, T, generator=g)
    scores = scores.masked_fill(torch.arange(T)[None, :] >= lengths[:, None], 2.0)
    rank = scores.argsort(dim=1).argsort(dim=1)
    return rank < n_f[:, None]


def canonicalize_to_first_given(motion: torch.Tensor, given_values: torch.Tensor, given: torch.Tensor,
                                mean: torch.Tensor, std: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Apply to each row the service's keyframe transform (docs/contract.md section 1):
    a Y rotation plus an XZ shift that puts the row's earliest given frame at the XZ
    origin facing +Z (its keyframe yaw becomes 0). A row without a given frame is
    anchored on its frame 0 instead: the service starts such a motion at the origin
    facing +Z. Only yaw and root (dims 0:4) change; the 263 HumanML3D dims are
    root-relative and facing-relative, so invariant. `motion` and `given_values` are
    normalized [B, T, 267] (`given_values` holds every frame's keyframe encoding);
    `given` is [B, T] bool."""
    first = given.float().argmax(dim=1)  # index of the first True; 0 when none
    rows = torch.arange(given.shape[0], device=given.device)
    key = given_values[rows, first] * std + mean  # the keyframe encoding of the anchor
    beta = -key[:, 0]  # rotate by -phi_key so the anchor faces +Z
    sx, sz = key[:, 1], key[:, 3]
    c, s = torch.cos(beta)[:, None], torch.sin(beta)[:, None]

    m4, s4 = mean[:4], std[:4]

    def move(norm: torch.Tensor) -> torch.Tensor:
        # only dims 0:4 are de-normalized and moved; the 263 dims pass through untouched
        raw = norm[..., :4] * s4 + m4
        dx, dz = raw[..., 1] - sx[:, None], raw[..., 3] - sz[:, None]
        # row vector (dx, 0, dz) @ R_y(beta), R_y(b) = [[c,0,s],[0,1,0],[-s,0,c]]
        moved = torch.stack([raw[..., 0] + beta[:, None], dx * c - dz * s, raw[..., 2], dx * s + dz * c], dim=-1)
        return torch.cat([(moved - m4) / s4, norm[..., 4:]], dim=-1)

    return move(motion), move(given_values)


class Trainer:
    def __init__(self, cfg: Config, model: PMGModel, text: TextFeatures, device, rank: int = 0, world: int = 1,
                 mean=None, std=None):
        self.cfg, self.t = cfg, cfg.train
        # normalization, for canonicalize_given
        self.mean = None if mean is None else torch.as_tensor(np.asarray(mean, np.float32), device=device)
        self.std = None if std is None else torch.as_tensor(np.asarray(std, np.float32), device=device)
        if self.t.foot_loss > 0 and self.mean is None:
            raise ValueError("train.foot_loss needs the data's mean and std (it de-normalizes the prediction)")
        self.device, self.rank, self.world = torch.device(device), rank, world
        self.model = model.to(self.device)
        self.ema = copy.deepcopy(model).eval().requires_grad_(False)
        self.net = self.model
        if world > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP

            self.net = DDP(self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        self.opt = torch.optim.AdamW(
            self.model.parameters(), lr=self.t.lr, betas=tuple(self.t.betas), weight_decay=self.t.weight_decay
        )
        cuda = self.device.type == "cuda"
        # CUDA: bf16 or fp16 autocast; CPU: bf16 autocast (fp16 runs fp32 there). The
        # master weights, the optimizer and the loss stay fp32.
        if cuda:
            self.amp_dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(self.t.precision)
        else:
            self.amp_dtype = torch.bfloat16 if self.t.precision == "bf16" else None
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp_dtype is torch.float16)
        self.text = text
        self.gen = torch.Generator().manual_seed(self.t.seed * 1_000_003 + rank)
        self.dim_mask = given_dim_mask(self.device)
        self.step = 0
        self.counters = {"pseudo_rows": 0, "pseudo_steps": 0, "ema_updates": 0, "ema_copies": 0, "no_given_rows": 0}
        # seconds per part of a step, summed over steps, when set to a dict (bench_train.py)
        self.timer: dict | None = None
        self._t_last = 0.0

    def autocast(self):
        if self.amp_dtype is None:
            return nullcontext()
        return torch.autocast(self.device.type, dtype=self.amp_dtype)

    def _tick(self, part: str) -> None:
        """Charge the time since the last tick to `part` (only with self.timer set)."""
        if self.timer is None:
            return
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        now = time.perf_counter()
        self.timer[part] = self.timer.get(part, 0.0) + now - self._t_last
        self._t_last = now

    def prepare(self, batch: dict) -> dict:
        """Model inputs and targets for one batch (all random draws from self.gen, on the CPU)."""
        t, g, dev = self.t, self.gen, self.device
        if self.timer is not None:
            self._t_last = time.perf_counter()
        motion = batch["motion"].float()
        B, T, _ = motion.shape
        lengths = torch.as_tensor(batch["length"], dtype=torch.int64).reshape(B)
        texts = list(batch["text"])
        drop = torch.rand(B, generator=g) < t.text_dropout
        texts = ["" if d else s for d, s in zip(drop.tolist(), texts)]
        given = draw_given(lengths, T, t.max_given, t.zeta, g)
        stage = stages_torch(given, lengths, t.stages)
        n_stages = stage.max(dim=1).values.clamp(min=1)
        k = (torch.rand(B, generator=g) * n_stages).long().clamp(max=n_stages - 1) + 1
        r_pseudo = torch.rand(B, generator=g)
        pseudo = (r_pseudo < t.tau) & (k > 1) & (self.step >= t.pseudo_start)
        t_step = torch.randint(0, NUM_TRAIN_TIMESTEPS, (B,), generator=g)

        motion = motion.to(dev)
        given_d, stage_d, k_d = given.to(dev), stage.to(dev), k.to(dev)
        self._tick("draws")
        feats, tvalid = self.text(texts)
        self._tick("text")
        # the frames conditions are read from: given frames as the keyframe encoder
        # makes them (pmg.data's "given": yaw/ric from the pose itself, contacts from
        # heights, masked), earlier ones full
        if "given" in batch:
            given_values = batch["given"].float().to(dev)
        else:
            given_values = motion * self.dim_mask
        if t.canonicalize_given and self.mean is not None:
            motion, given_values = canonicalize_to_first_given(motion, given_values, given_d, self.mean, self.std)
        frames = torch.where(given_d[..., None], given_values, motion)
        self._tick("canonicalize")

        n_pseudo = int(pseudo.sum())
        if n_pseudo:
            rows = pseudo.nonzero(as_tuple=True)[0].to(dev)
            st = stage_d[rows]
            earlier = (st > 0) & (st < k_d[rows, None])
            tgt = gather_slots(motion[rows], earlier)
            c = cond_slots(frames[rows], st == 0, torch.zeros_like(earlier))
            te = torch.randint(0, t.pseudo_step_range, (n_pseudo,), generator=g)
            noise = torch.randn(tgt.values.shape, generator=g).to(dev)
            xt = q_sample(tgt.values, te.to(dev), noise)
            with torch.no_grad(), self.autocast():
                pred = self.ema(xt, tgt.pos, tgt.valid, te.to(dev), *c, feats[rows], tvalid[rows])
            frames = frames.clone()
            frames[rows] = scatter_slots(frames[rows], pred.float(), tgt.pos, tgt.valid)
            self._tick("pseudo_ema_pass")

        cond = build_cond(frames, stage_d, k_d)
        tgt = build_targets(motion, stage_d, k_d)
        noise = torch.randn(tgt.values.shape, generator=g).to(dev)
        t_d = t_step.to(dev)
        xt = torch.where(tgt.valid[..., None], q_sample(tgt.values, t_d, noise), torch.zeros_like(noise))
        self._tick("cond_targets")
        return dict(
            x=xt, x_pos=tgt.pos, x_valid=tgt.valid, t=t_d, cond=cond.cond, cond_pos=cond.cond_pos,
            cond_kind=cond.cond_kind, text=feats, text_valid=tvalid, target=tgt.values,
            n_pseudo=n_pseudo, n_no_given=int((~given.any(dim=1)).sum()),
        )

    def length_chunks(self, inp: dict) -> list[dict]:
        """The batch's rows sorted by their number of target slots and cut into
        `train.length_chunks` pieces, each trimmed to its own longest target, condition
        and text. A batch pads every row to its longest (a text-only row's whole clip), so
        about half its slots were padding; attention costs the square of that. Rows are
        independent (per-row masks), so the loss and gradient are the batch's."""
        B = inp["x"].shape[0]
        n = max(1, min(int(self.t.length_chunks), B))
        if n == 1:
            return [inp]
        order = torch.argsort(inp["x_valid"].sum(dim=1), stable=True)
        out = []
        for rows in torch.tensor_split(order, n):
            g = max(1, int(inp["x_valid"][rows].sum(dim=1).max()))
            c = max(1, int((inp["cond_kind"][rows] != 0).sum(dim=1).max()))
            L = max(1, int(inp["text_valid"][rows].sum(dim=1).max()))
            out.append({
                "x": inp["x"][rows, :g], "x_pos": inp["x_pos"][rows, :g], "x_valid": inp["x_valid"][rows, :g],
                "t": inp["t"][rows], "cond": inp["cond"][rows, :c], "cond_pos": inp["cond_pos"][rows, :c],
                "cond_kind": inp["cond_kind"][rows, :c], "text": inp["text"][rows, :L],
                "text_valid": inp["text_valid"][rows, :L], "target": inp["target"][rows, :g],
            })
        return out

    def train_step(self, batch: dict) -> dict:
        self.model.train()
        inp = self.prepare(batch)
        self.opt.zero_grad(set_to_none=True)
        chunks = self.length_chunks(inp)
        n_valid = inp["x_valid"].sum().clamp(min=1)
        loss, foot = torch.zeros(()), torch.zeros(())
        for i, ch in enumerate(chunks):
            # one backward per chunk (DDP syncs gradients on the last only)
            sync = nullcontext() if i == len(chunks) - 1 or not hasattr(self.net, "no_sync") else self.net.no_sync()
            with sync:
                with self.autocast():
                    pred = self.net(
                        ch["x"], ch["x_pos"], ch["x_valid"], ch["t"], ch["cond"], ch["cond_pos"], ch["cond_kind"],
                        ch["text"], ch["text_valid"],
                    )
                share = ch["x_valid"].sum() / n_valid
                part = x0_loss(pred, ch["target"], ch["x_valid"]) * share
                total = part
                if self.t.foot_loss > 0:
                    f = foot_contact_loss(pred, ch["target"], ch["x_pos"], ch["x_valid"], self.mean, self.std,
                                          rows=ch["t"] < self.t.foot_loss_max_t) * share
                    total = part + self.t.foot_loss * f
                    foot = foot + f.detach().float()
                self._tick("forward")
                self.scaler.scale(total).backward()
                self._tick("backward")
            loss = loss + part.detach().float()
        if self.t.grad_clip > 0:
            self.scaler.unscale_(self.opt)
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.t.grad_clip)
        self.scaler.step(self.opt)
        self.scaler.update()
        self._tick("optimizer")
        self.step += 1
        if self.step % self.t.ema_every == 0:
            copy_only = self.step <= self.t.ema_start
            ema_update(self.ema, self.model, self.t.ema_decay, copy_only)
            self.counters["ema_updates"] += 1
            self.counters["ema_copies"] += int(copy_only)
        self._tick("ema_update")
        self.counters["pseudo_rows"] += inp["n_pseudo"]
        self.counters["pseudo_steps"] += int(inp["n_pseudo"] > 0)
        self.counters["no_given_rows"] += inp["n_no_given"]
        return {"loss": float(loss.detach()), "foot": float(foot), "pseudo": inp["n_pseudo"]}

    # -- state ------------------------------------------------------------------------------
    def rng_state(self) -> dict:
        s = {
            "python": random.getstate(),
            "numpy": np.random.get_state(),
            "torch": torch.get_rng_state(),
            "train": self.gen.get_state(),
        }
        if torch.cuda.is_available():
            s["cuda"] = torch.cuda.get_rng_state_all()
        return s

    def set_rng_state(self, s: dict) -> None:
        random.setstate(s["python"])
        np.random.set_state(s["numpy"])
        torch.set_rng_state(s["torch"])
        self.gen.set_state(s["train"])
        if "cuda" in s and torch.cuda.is_available() and len(s["cuda"]) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(s["cuda"])

    def state(self) -> dict:
        return {
            "model": self.model.state_dict(),
            "ema": self.ema.state_dict(),
            "optimizer": self.opt.state_dict(),
            "scaler": self.scaler.state_dict(),
            "step": self.step,
            "counters": dict(self.counters),
        }

    def load_state(self, ck: dict) -> None:
        self.model.load_state_dict(ck["model"])
        self.ema.load_state_dict(ck["ema"])
        self.opt.load_state_dict(ck["optimizer"])
        self.scaler.load_state_dict(ck["scaler"])
        self.step = int(ck["step"])
        self.counters.update(ck.get("counters", {}))


# ---------------------------------------------------------------------------------------------
# the run
# ---------------------------------------------------------------------------------------------


def _git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True, text=True, timeout=5
        )
        return out.stdout.strip() or None
    except Exception:
        return None


def _atomic_save(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------
# the compact resume state (--state): one file, overwritten, small enough for a repository
# ---------------------------------------------------------------------------------------------


def _pack16(x: torch.Tensor) -> dict:
    """fp16 with a per-tensor scale: the largest |x| maps to 2^15, so values down to
    2^-29 of it keep fp16's 11-bit mantissa (relative error <= 2^-11) and only values
    below ~2^-39 of it flush to 0."""
    x = x.detach().float().cpu()
    amax = float(x.abs().max()) if x.numel() else 0.0
    scale = amax / 32768.0 if amax > 0 else 1.0
    return {"q": (x / scale).to(torch.float16), "scale": scale}


def _unpack16(p: dict) -> torch.Tensor:
    return p["q"].float() * p["scale"]


def compact_optimizer_state(sd: dict) -> dict:
    """AdamW state dict with exp_avg stored as _pack16(exp_avg) and exp_avg_sq as
    _pack16(sqrt(exp_avg_sq)) (the square root halves the dynamic range, and Adam divides
    by sqrt(v), so its relative error is what the update sees)."""
    state = {}
    for i, st in sd["state"].items():
        out = {}
        for k, v in st.items():
            if k == "exp_avg":
                out["exp_avg"] = _pack16(v)
            elif k in ("exp_avg_sq", "max_exp_avg_sq"):
                out["sqrt_" + k] = _pack16(v.float().sqrt())
            else:  # "step"
                out[k] = v
        state[i] = out
    return {"state": state, "param_groups": copy.deepcopy(sd["param_groups"])}


def expand_optimizer_state(c: dict) -> dict:
    """Inverse of compact_optimizer_state (fp32 moments, up to the fp16 rounding)."""
    state = {}
    for i, st in c["state"].items():
        out = {}
        for k, v in st.items():
            if k == "exp_avg":
                out[k] = _unpack16(v)
            elif k.startswith("sqrt_"):
                out[k[len("sqrt_"):]] = _unpack16(v).square()
            else:
                out[k] = v
        state[i] = out
    return {"state": state, "param_groups": copy.deepcopy(c["param_groups"])}


def compact_state(ck: dict, log_lines: list[str], rng_ranks: dict | None = None) -> dict:
    """The --state dict of a full checkpoint dict: everything of it (model and EMA fp32,
    step, epoch/batch position, RNG states, counters, config, normalization,
    provenance), the optimizer moments in fp16 (compact_optimizer_state), the training
    log's lines and, under DDP, the RNG states of ranks > 0."""
    st = {k: v for k, v in ck.items() if k not in ("format", "optimizer")}
    st["format"] = STATE_FORMAT
    st["optimizer"] = compact_optimizer_state(ck["optimizer"])
    st["log"] = list(log_lines)
    if rng_ranks:
        st["rng_ranks"] = rng_ranks
    return st


def checkpoint_from_state(st: dict) -> dict:
    """A full checkpoint dict (pmg-checkpoint/1) rebuilt from a --state dict."""
    if st.get("format") != STATE_FORMAT:
        raise ValueError(f"not a {STATE_FORMAT} file (format {st.get('format')!r})")
    ck = {k: v for k, v in st.items() if k not in ("format", "optimizer", "log", "rng_ranks")}
    ck["format"] = "pmg-checkpoint/1"
    ck["optimizer"] = expand_optimizer_state(st["optimizer"])
    return ck


def _log_lines(path: Path, upto_step: int | None = None) -> list[str]:
    """Lines of a log.jsonl (those with step <= upto_step when given)."""
    if not path.is_file():
        return []
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    if upto_step is not None:
        lines = [ln for ln in lines if int(json.loads(ln).get("step", 0)) <= upto_step]
    return lines


def _setup_distributed(device_arg: str | None):
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = device_arg or ("cuda" if torch.cuda.is_available() else "cpu")
    if dev == "cuda":
        if not torch.cuda.is_available():
            raise SystemExit("--device cuda: no CUDA device")
        torch.cuda.set_device(local)
        dev = f"cuda:{local}"
    if world > 1:
        dist.init_process_group("nccl" if dev.startswith("cuda") else "gloo")
    return rank, world, dev


def train(
    cfg: Config | None,
    data_root: str | Path,
    out_dir: str | Path,
    *,
    steps: int | None = None,
    device: str | None = None,
    resume: bool = False,
    batch_size: int | None = None,
    quiet: bool = False,
    argv: list[str] | None = None,
    state: str | Path | None = None,
    foot_loss: float | None = None,
    foot_loss_max_t: int | None = None,
) -> Path:
    """Train (or resume) a run; returns RUN_DIR/checkpoint.pt.

    With `state`, a compact resume state (compact_state) is also written there with
    every checkpoint; `resume` then continues from whichever of RUN_DIR/checkpoint.pt and
    `state` is further on (the checkpoint on a tie), so a fresh machine needs only the
    state file: RUN_DIR (checkpoint.pt, config.json, log.jsonl) is recreated from it."""
    from pmg import data as pdata
    from pmg.text import load_text_encoder

    rank, world, dev = _setup_distributed(device)
    out = Path(out_dir)
    ck_path = out / CHECKPOINT
    state_path = None if state is None else Path(state)
    ck, from_state = None, None
    if resume:
        if ck_path.is_file():
            ck = torch.load(ck_path, map_location="cpu", weights_only=False)
        if state_path is not None and state_path.is_file():
            st = torch.load(state_path, map_location="cpu", weights_only=False)
            if ck is None or int(st["step"]) > int(ck["step"]):
                from_state = st
                ck = checkpoint_from_state(st)
        if ck is None:
            if state_path is None:
                raise SystemExit(f"--resume: {ck_path} does not exist")
            raise SystemExit(f"--resume: neither {ck_path} nor {state_path} exists")
        saved = Config.from_dict(ck["config"])
        if cfg is not None and cfg.model.to_dict() | {"text_dim": 0} != saved.model.to_dict() | {"text_dim": 0}:
            raise SystemExit("--resume: the model section of --config differs from the checkpoint's")
        cfg = saved
    elif ck_path.exists():
        raise SystemExit(f"{ck_path} exists: pass --resume to continue that run, or choose another --out")
    elif state_path is not None and state_path.exists():
        raise SystemExit(f"{state_path} exists: pass --resume to continue that run, or choose another --state")
    if cfg is None:
        raise SystemExit("--config is required unless --resume")
    if steps is not None:
        cfg.train.steps = int(steps)
    if batch_size is not None:
        cfg.train.batch_size = int(batch_size)
    if foot_loss is not None:
        cfg.train.foot_loss = float(foot_loss)
    if foot_loss_max_t is not None:
        cfg.train.foot_loss_max_t = int(foot_loss_max_t)
    try:  # the overrides obey the config's own rules
        cfg.validate()
    except ValueError as e:
        raise SystemExit(f"pmg-train: {e}") from None
    tc = cfg.train
    if tc.batch_size % world:
        raise SystemExit(f"train.batch_size {tc.batch_size} is not divisible by {world} processes")
    per_rank = tc.batch_size // world
    is0 = rank == 0
    if is0:
        out.mkdir(parents=True, exist_ok=True)

    # seeds (model init identical on every rank; the run's own draws come from Trainer.gen)
    random.seed(tc.seed)
    np.random.seed(tc.seed)
    torch.manual_seed(tc.seed)

    encoder = load_text_encoder(cfg.text.kind, **cfg.text.encoder_kwargs()).to(dev)
    cfg.model.text_dim = encoder.dim
    model = PMGModel(cfg.model)
    text = TextFeatures(encoder, dev, cache=tc.cache_text)
    mean, std = pdata.load_mean_std(data_root)
    trainer = Trainer(cfg, model, text, dev, rank, world, mean=mean, std=std)

    ds = pdata.MotionDataset(data_root, cfg.data.split, mean, std, train=True, **cfg.data.options)
    sampler = ResumableSampler(ds, world, rank, tc.seed)
    steps_per_epoch = sampler.num_samples // per_rank
    if steps_per_epoch < 1:
        raise SystemExit(f"{len(ds)} samples are fewer than one batch of {per_rank} per process")
    epoch, batch_in_epoch = 0, 0
    if ck is not None:
        trainer.load_state(ck)
        epoch, batch_in_epoch = int(ck["epoch"]), int(ck["batch_in_epoch"])
        rng = ck["rng"]
        if rank > 0:
            side = out / "rng" / f"rank{rank}.pt"
            if from_state is not None:
                rng = from_state.get("rng_ranks", {}).get(rank)
            else:
                rng = torch.load(side, weights_only=False) if side.is_file() else None
        if rng is not None:
            trainer.set_rng_state(rng)

    # every caption now (each encoded alone, as a step would): steps cost the same from
    # the first one on, and the encoder is not needed again
    n_warm = text.warm([c for smp in ds.samples for c in smp.captions] + [""])
    ds.warm()

    config_dict = cfg.to_dict()
    if is0:
        if ck is not None:  # the log up to the resumed step (a state's, or RUN_DIR's own)
            lines = from_state["log"] if from_state is not None else _log_lines(out / LOG, trainer.step)
            (out / LOG).write_text("".join(ln + "\n" for ln in lines))
        (out / "config.json").write_text(json.dumps(config_dict, indent=2) + "\n")
        print(
            f"pmg-train: {cfg.name}: {count_parameters(model) / 1e6:.3f}M parameters, {len(ds)} samples, "
            f"{steps_per_epoch} steps/epoch, batch {tc.batch_size} ({world} x {per_rank}), device {dev}, "
            f"step {trainer.step} -> {tc.steps}" + (f" (resumed from {state_path})" if from_state is not None else "")
            + f", {n_warm} captions encoded",
            file=sys.stderr,
        )
    provenance = {
        "command": " ".join(argv if argv is not None else sys.argv),
        "git_commit": _git_commit(),
        "data": str(Path(data_root).resolve()),
        "world_size": world,
        "device": dev,
    }

    def save():
        if world > 1:  # every rank's RNG so a resume continues each stream
            (out / "rng").mkdir(exist_ok=True)
            if rank > 0:
                _atomic_save(trainer.rng_state(), out / "rng" / f"rank{rank}.pt")
            dist.barrier()
        if is0:
            full = {
                    "format": "pmg-checkpoint/1",
                    "config": config_dict,
                    **trainer.state(),
                    "epoch": epoch,
                    "batch_in_epoch": batch_in_epoch,
                    "rng": trainer.rng_state(),
                    "normalization": {"mean": np.asarray(mean, np.float32).tolist(), "std": np.asarray(std, np.float32).tolist()},
                    "provenance": {**provenance, "steps": trainer.step, "text_truncated": text.truncated},
            }
            _atomic_save(full, ck_path)
            if state_path is not None:
                if log_f is not None:
                    log_f.flush()
                ranks = {r: torch.load(out / "rng" / f"rank{r}.pt", weights_only=False) for r in range(1, world)}
                state_path.parent.mkdir(parents=True, exist_ok=True)
                _atomic_save(compact_state(full, _log_lines(out / LOG), ranks), state_path)
                size = state_path.stat().st_size
                if size > STATE_MAX_BYTES:
                    print(f"pmg-train: warning: {state_path} is {size / 1e6:.1f} MB (> {STATE_MAX_BYTES / 1e6:.0f} MB)",
                          file=sys.stderr)

    loader_gen = torch.Generator().manual_seed(tc.seed)  # keeps DataLoader off the global RNG

    def loader_at(ep: int, skip_batches: int):
        sampler.set_position(ep, skip_batches * per_rank)
        return iter(
            DataLoader(
                SeededItems(ds, tc.seed), batch_size=per_rank, sampler=sampler, drop_last=True,
                collate_fn=pdata.collate, num_workers=tc.num_workers, generator=loader_gen,
                persistent_workers=False, pin_memory=dev.startswith("cuda"),
            )
        )

    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        tqdm = None
    bar = None
    if is0 and not quiet and tqdm is not None:
        bar = tqdm(total=tc.steps, initial=trainer.step, desc=cfg.name, dynamic_ncols=True)

    log_f = open(out / LOG, "a") if is0 else None
    if from_state is not None:  # RUN_DIR/checkpoint.pt from the state right away
        save()
    it = loader_at(epoch, batch_in_epoch)
    t0 = time.time()
    last_t, last_step = t0, trainer.step
    acc_loss, acc_foot, acc_n, acc_pseudo = 0.0, 0.0, 0, 0
    try:
        while trainer.step < tc.steps:
            try:
                batch = next(it)
            except StopIteration:
                epoch, batch_in_epoch = epoch + 1, 0
                it = loader_at(epoch, 0)
                continue
            batch_in_epoch += 1
            r = trainer.train_step(batch)
            acc_loss, acc_n, acc_pseudo = acc_loss + r["loss"], acc_n + 1, acc_pseudo + r["pseudo"]
            acc_foot += r["foot"]
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{r['loss']:.4f}")
            if trainer.step % tc.log_every == 0 or trainer.step == tc.steps:
                mean_loss, mean_foot = acc_loss / acc_n, acc_foot / acc_n
                if world > 1:
                    v = torch.tensor([mean_loss, float(acc_pseudo), mean_foot], device=dev)
                    dist.all_reduce(v)
                    mean_loss, acc_pseudo, mean_foot = float(v[0]) / world, int(v[1]), float(v[2]) / world
                now = time.time()
                if is0:
                    rec = {
                        "step": trainer.step,
                        "epoch": epoch,
                        "loss": mean_loss,
                        **({"foot_loss": mean_foot} if tc.foot_loss > 0 else {}),
                        "lr": trainer.opt.param_groups[0]["lr"],
                        "pseudo": acc_pseudo,
                        **trainer.counters,
                        "text_cached": len(text.cache),
                        "time": round(now - t0, 3),
                        "steps_per_s": round((trainer.step - last_step) / max(now - last_t, 1e-9), 3),
                    }
                    log_f.write(json.dumps(rec) + "\n")
                    log_f.flush()
                last_t, last_step = now, trainer.step
                acc_loss, acc_foot, acc_n, acc_pseudo = 0.0, 0.0, 0, 0
            if trainer.step % tc.ckpt_every == 0 and trainer.step < tc.steps:
                save()
        save()
    finally:
        if bar is not None:
            bar.close()
        if log_f is not None:
            log_f.close()
        if world > 1:
            dist.barrier()
            dist.destroy_process_group()
    return ck_path


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="pmg-train", description="Train PMG (Algorithm 1 of arXiv 2503.13300).")
    p.add_argument("--config", help="TOML config (models/configs/*.toml); optional with --resume")
    p.add_argument("--data", required=True, help="dataset directory (pmg.data layout)")
    p.add_argument("--out", required=True, help="run directory: checkpoint.pt, config.json, log.jsonl")
    p.add_argument("--steps", type=int, help="total optimizer steps (overrides train.steps)")
    p.add_argument("--batch-size", type=int, help="global batch size (overrides train.batch_size)")
    p.add_argument("--foot-loss", type=float, help="weight of the foot-contact loss (pmg.losses; overrides "
                   "train.foot_loss), e.g. to fine-tune a resumed run with it")
    p.add_argument("--foot-loss-max-t", type=int,
                   help="the foot-contact loss only below this noise step (overrides train.foot_loss_max_t)")
    p.add_argument("--device", choices=["cpu", "cuda"], help="default: cuda when available")
    p.add_argument("--resume", action="store_true",
                   help="continue RUN_DIR/checkpoint.pt exactly (or --state, when RUN_DIR is missing or behind it)")
    p.add_argument("--state", help="also keep a compact resume state in this one file (e.g. models/state/bandai/state.pt), "
                   "rewritten with every checkpoint; with --resume, continue from it on a fresh machine")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    cfg = load_config(a.config) if a.config else None
    train(
        cfg, a.data, a.out, steps=a.steps, device=a.device, resume=a.resume, batch_size=a.batch_size,
        quiet=a.quiet, argv=["pmg-train"] + list(argv if argv is not None else sys.argv[1:]), state=a.state,
        foot_loss=a.foot_loss, foot_loss_max_t=a.foot_loss_max_t,
    )


if __name__ == "__main__":
    main()
