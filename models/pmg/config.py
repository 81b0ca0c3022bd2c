"""Run configuration: TOML files (models/configs/*.toml) -> a validated nested dict.

Sections: top-level `name`; [model] = pmg.model.ModelConfig (text_dim is filled in
from the text encoder); [text] the frozen text encoder; [data] dataset options;
[train] the recipe (Algorithm 1) and the loop. Unknown keys are errors. The full dict,
text_dim included, is what a checkpoint stores under "config".
"""

from __future__ import annotations

import copy
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from pmg.diffusion import NUM_TRAIN_TIMESTEPS
from pmg.model import ModelConfig


@dataclass
class TextConfig:
    kind: str = "minilm-l6-v2"  # minilm-l6-v2 | tiny-random | clip-vit-b32
    max_tokens: int | None = None  # None: the encoder's default
    seed: int = 0  # tiny-random only
    checkpoint: str | None = None  # clip-vit-b32 only: a local Hugging Face directory

    def encoder_kwargs(self) -> dict:
        kw: dict = {}
        if self.max_tokens is not None:
            kw["max_tokens"] = self.max_tokens
        if self.kind == "tiny-random":
            kw["seed"] = self.seed
        if self.kind == "clip-vit-b32":
            kw["checkpoint"] = self.checkpoint
        return kw


@dataclass
class DataConfig:
    split: str = "train"
    options: dict = field(default_factory=dict)  # extra keyword arguments for pmg.data.MotionDataset


@dataclass
class TrainConfig:
    steps: int = 1000  # optimizer steps in all
    batch_size: int = 64  # global: split evenly over DDP ranks
    lr: float = 1e-4
    weight_decay: float = 0.0
    betas: tuple = (0.9, 0.999)
    grad_clip: float = 0.0  # 0: none (as the official code)
    stages: int = 3  # K
    max_given: int = 2  # N_f: n_f ~ U{1..N_f}
    zeta: float = 0.001  # probability of no given frame
    # Move each sample by the rigid transform the service applies to keyframes (the
    # earliest given frame's root to the XZ origin, facing +Z), so training sees given
    # frames where serving puts them. False: the official code's clip coordinates.
    canonicalize_given: bool = True
    tau: float = 0.3  # pseudo-frame replacement probability (per sample, k > 1)
    text_dropout: float = 0.1  # eta: caption -> "" with this probability
    pseudo_start: int = 0  # pseudo-frame replacement only from this step on
    pseudo_step_range: int = 100  # EMA input noised at t ~ U{0..range-1}
    ema_decay: float = 0.99
    ema_every: int = 10  # EMA update every this many steps
    ema_start: int = 1000  # until this step the EMA is a copy
    seed: int = 1
    # fp32 | bf16 | fp16: autocast of the forward passes (training and the pseudo-frame EMA
    # pass); fp32 master weights, optimizer and loss. CUDA: bf16 or fp16 (fp16 with a
    # GradScaler); CPU: bf16 (torch.autocast("cpu")), fp16 runs fp32 there.
    precision: str = "bf16"
    num_workers: int = 0
    log_every: int = 10
    ckpt_every: int = 1000
    cache_text: bool = True  # cache frozen-encoder features per caption
    # Rows sorted by length and run in this many pieces, each padded to its own longest
    # (Trainer.length_chunks); the same loss and gradient, less padding. 1: one piece.
    length_chunks: int = 1
    # weight of pmg.losses.foot_contact_loss (planted-foot speed in the decoded channels,
    # (m/s)^2) added to the x0 loss; 0: the x0 loss alone (the paper)
    foot_loss: float = 0.0
    # ... on the samples noised at t < foot_loss_max_t only (the x0 prediction of a noisier
    # one blurs the steps); 1000: every sample
    foot_loss_max_t: int = 1000


@dataclass
class Config:
    name: str = "run"
    model: ModelConfig = field(default_factory=ModelConfig)
    text: TextConfig = field(default_factory=TextConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["train"]["betas"] = list(d["train"]["betas"])
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Config":
        d = copy.deepcopy(d)
        unknown = set(d) - {"name", "model", "text", "data", "train"}
        if unknown:
            raise ValueError(f"unknown config sections: {sorted(unknown)}")
        parts = {}
        for key, typ in (("model", ModelConfig), ("text", TextConfig), ("data", DataConfig), ("train", TrainConfig)):
            sec = d.get(key, {})
            names = {f.name for f in fields(typ)}
            bad = set(sec) - names
            if bad:
                raise ValueError(f"unknown keys in [{key}]: {sorted(bad)}")
            parts[key] = typ(**sec)
        parts["train"].betas = tuple(parts["train"].betas)
        cfg = cls(name=d.get("name", "run"), **parts)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        t = self.train
        if t.stages < 1 or t.max_given < 1:
            raise ValueError("train.stages and train.max_given must be >= 1")
        for k in ("zeta", "tau", "text_dropout", "ema_decay"):
            v = getattr(t, k)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"train.{k} must lie in [0, 1], got {v}")
        if t.precision not in ("fp32", "bf16", "fp16"):
            raise ValueError(f"train.precision must be fp32, bf16 or fp16, got {t.precision!r}")
        if t.ema_every < 1 or t.pseudo_step_range < 1 or t.batch_size < 1:
            raise ValueError("train.ema_every, train.pseudo_step_range and train.batch_size must be >= 1")
        if t.foot_loss < 0:
            raise ValueError(f"train.foot_loss must be >= 0, got {t.foot_loss}")
        if not 1 <= t.foot_loss_max_t <= NUM_TRAIN_TIMESTEPS:
            raise ValueError(f"train.foot_loss_max_t must lie in [1, {NUM_TRAIN_TIMESTEPS}], got {t.foot_loss_max_t}")
        if self.model.d_model % self.model.heads:
            raise ValueError("model.d_model must be divisible by model.heads")


def load_config(path: str | Path) -> Config:
    with open(path, "rb") as f:
        return Config.from_dict(tomllib.load(f))


def configs_dir() -> Path:
    """models/configs of a source checkout."""
    return Path(__file__).resolve().parent.parent / "configs"
