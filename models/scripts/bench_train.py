"""Training speed: the real loop (pmg.train.Trainer.train_step on real batches of the
real DataLoader) for fp32 and bf16 in one run, with a breakdown per part of a step.

    cd models
    .venv/bin/python scripts/bench_train.py --data data/bandai --config configs/bandai.toml \
        --threads 2 --batch-size 64 --warmup 2 --steps 8

For each precision: a fresh model and trainer (same seed) with its own loader, in the
order pmg-train would run (batches 1, 2, ... of epoch 0). The captions of those batches
and every sample's keyframe encoding are computed first (pmg-train does both before
step 1). Then --warmup untimed and --steps timed rounds, each one step of every precision
(interleaved, so that load from other processes on a shared machine hits them alike).
data = next(loader) (items + collate); prepare = Trainer.prepare (random draws, text
features, canonicalization, the pseudo-frame EMA pass, cond/targets and noise);
fwd+bwd+optim = the rest of train_step (with the EMA update). Wall seconds per step, and
the process's CPU seconds per step (less sensitive to other processes' load).
--pseudo-start 0 (the default) makes the pseudo-frame pass run, as it does after
train.pseudo_start. --model KEY=VALUE changes the model (e.g. d_model=256). Prints a
markdown table.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time

import torch
from torch.utils.data import DataLoader

from pmg import data as pdata
from pmg.config import load_config
from pmg.model import PMGModel, count_parameters
from pmg.text import load_text_encoder
from pmg.train import ResumableSampler, SeededItems, TextFeatures, Trainer

PREPARE = ("draws", "text", "canonicalize", "pseudo_ema_pass", "cond_targets")
COMPUTE = ("forward", "backward", "optimizer", "ema_update")


class Run:
    """One precision: a fresh model and trainer (same seed) and its own real loader."""

    def __init__(self, cfg, precision: str, ds, mean, std, encoder, shared: TextFeatures):
        cfg = copy.deepcopy(cfg)
        cfg.train.precision = precision
        torch.manual_seed(cfg.train.seed)
        text = TextFeatures(encoder, "cpu", cache=cfg.train.cache_text)
        text.cache, text.fitted = shared.cache, shared.fitted  # encoded once, shared
        self.precision = precision
        self.tr = Trainer(cfg, PMGModel(cfg.model), text, "cpu", mean=mean, std=std)
        self.loader = make_loader(cfg, ds)
        self.parts: dict[str, float] = {}
        self.total, self.cpu, self.steps, self.pseudo = 0.0, 0.0, 0, 0

    def step(self, timed: bool) -> None:
        self.tr.timer = {} if timed else None
        c0 = time.process_time()
        t0 = time.perf_counter()
        batch = next(self.loader)
        t1 = time.perf_counter()
        r = self.tr.train_step(batch)
        t2 = time.perf_counter()
        c2 = time.process_time()
        if timed:
            self.cpu += c2 - c0
            self.parts["data"] = self.parts.get("data", 0.0) + t1 - t0
            for k, v in self.tr.timer.items():
                self.parts[k] = self.parts.get(k, 0.0) + v
            self.total += t2 - t0
            self.steps += 1
            self.pseudo += r["pseudo"]

    def part(self, *names) -> float:
        return sum(self.parts.get(k, 0.0) for k in names) / self.steps


def make_loader(cfg, ds):
    sampler = ResumableSampler(ds, 1, 0, cfg.train.seed)
    sampler.set_position(0, 0)
    return iter(DataLoader(
        SeededItems(ds, cfg.train.seed), batch_size=cfg.train.batch_size, sampler=sampler, drop_last=True,
        collate_fn=pdata.collate, num_workers=cfg.train.num_workers,
        generator=torch.Generator().manual_seed(cfg.train.seed),
    ))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--config", required=True)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps", type=int, default=10, help="timed steps per precision")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps first")
    p.add_argument("--batch-size", type=int, help="overrides train.batch_size")
    p.add_argument("--pseudo-start", type=int, default=0, help="overrides train.pseudo_start (0: the pass runs)")
    p.add_argument("--precisions", default="fp32,bf16")
    p.add_argument("--model", action="append", default=[], metavar="KEY=VALUE",
                   help="override a [model] key, e.g. --model d_model=256 (repeatable)")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    cfg = load_config(a.config)
    if a.batch_size:
        cfg.train.batch_size = a.batch_size
    cfg.train.pseudo_start = a.pseudo_start
    for kv in a.model:
        k, v = kv.split("=", 1)
        setattr(cfg.model, k, type(getattr(cfg.model, k))(v))
    encoder = load_text_encoder(cfg.text.kind, **cfg.text.encoder_kwargs())
    cfg.model.text_dim = encoder.dim
    mean, std = pdata.load_mean_std(a.data)
    ds = pdata.MotionDataset(a.data, cfg.data.split, mean, std, train=True, **cfg.data.options)
    ds.warm()  # as pmg-train does before step 1
    shared = TextFeatures(encoder, "cpu", cache=cfg.train.cache_text)
    # the captions of the batches to be run (the loader's real order), encoded first as
    # pmg-train encodes every caption before step 1: the timed steps only look them up
    t0 = time.perf_counter()
    pre = make_loader(cfg, ds)
    texts = [t for _ in range(a.warmup + a.steps) for t in next(pre)["text"]]
    n = shared.warm(texts + [""])
    print(f"{cfg.name}: {count_parameters(PMGModel(cfg.model)) / 1e6:.2f}M parameters, {len(ds)} samples, "
          f"batch {cfg.train.batch_size}, threads {a.threads}, {n} captions encoded in {time.perf_counter() - t0:.1f} s",
          file=sys.stderr)
    runs = [Run(cfg, prec, ds, mean, std, encoder, shared) for prec in a.precisions.split(",")]
    load0 = os.getloadavg()[0]
    # interleaved (one step of each precision per round), so that load from other
    # processes on a shared machine hits every precision alike
    for i in range(a.warmup + a.steps):
        for r in runs:
            r.step(timed=i >= a.warmup)
    load1 = os.getloadavg()[0]

    print(f"\n{cfg.name}: d {cfg.model.d_model}, {cfg.model.fsd_layers}+{cfg.model.tgb_layers} layers, "
          f"{count_parameters(runs[0].tr.model) / 1e6:.2f}M parameters, batch {cfg.train.batch_size}, "
          f"--threads {a.threads}, {a.steps} timed steps after {a.warmup}, pseudo_start {a.pseudo_start}, "
          f"load average {load0:.1f} -> {load1:.1f} (s/step)\n")
    print("| precision | steps/s | s/step | CPU s/step | data | prepare | fwd+bwd+optim | forward / backward / optim+EMA | (pseudo pass) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in runs:
        s_step = r.total / r.steps
        print(f"| {r.precision} | {1 / s_step:.3f} | {s_step:.3f} | {r.cpu / r.steps:.3f} | {r.part('data'):.3f} | {r.part(*PREPARE):.3f} | "
              f"{r.part(*COMPUTE):.3f} | {r.part('forward'):.3f} / {r.part('backward'):.3f} / "
              f"{r.part('optimizer', 'ema_update'):.3f} | {r.part('pseudo_ema_pass'):.3f} |")
    if len(runs) == 2:
        ratio = (runs[0].total / runs[0].steps) / (runs[1].total / runs[1].steps)
        cpu_ratio = runs[0].cpu / runs[1].cpu
        print(f"\n{runs[1].precision} vs {runs[0].precision}: {ratio:.2f}x the steps/s "
              f"({cpu_ratio:.2f}x in CPU time per step)")
    for r in runs:
        print(f"{r.precision} prepare: " + ", ".join(f"{k} {r.part(k):.4f}" for k in PREPARE)
              + f"; pseudo rows/step {r.pseudo / r.steps:.1f}")


if __name__ == "__main__":
    main()
