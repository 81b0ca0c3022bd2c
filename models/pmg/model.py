"""The PMG generator: Frame-aware Semantics Decoder + Text-Frame Guided Blocks.

One file, read top to bottom: config, attention, the two block types, the model, and
checkpoint loading. Shapes: B batch, L text tokens, C condition slots, G generating
slots, d model width, D = 267 motion dims.

The model has two halves with the ONNX signatures of docs/contract.md section 4:

    semantics(text, text_valid, cond, cond_pos, cond_kind)                    -> [B, L, d]
    denoise(x, x_pos, x_valid, t, cond, cond_pos, cond_kind, semantics, text_valid) -> x0 [B, G, D]

The FSD does not see the diffusion step (DESIGN section 3), so `semantics` runs once
per stage; its memory is the embedded obtained frames alone. (The official code puts
the timestep token in the FSD memory too; we do not.)

`denoise` is itself two parts, exported also as the stage graphs: `prepare` (every TGB's
keys and values of the obtained frames and the semantics, fixed within a stage) and
`step` (one call per diffusion step from them), so an engine need not project the same
frames again at every step.

Where this follows the official code rather than the paper: the fusion weight comes
from FC(LeakyReLU(FC(p + q))) (a sum, not a concatenation) and the fused value is
halved, x = LN(x + (w p + (1 - w) q) / 2); the timestep token is prepended to both the
generating and the condition sequence of the TGBs; all blocks are post-norm.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import torch
import torch.nn as nn
import torch.nn.functional as F


def dataclass_from_dict(cls, d: dict, what: str):
    """``cls(**d)``, refusing keys that are not fields of the dataclass."""
    unknown = set(d) - {f.name for f in fields(cls)}
    if unknown:
        raise ValueError(f"unknown {what} config keys: {sorted(unknown)}")
    return cls(**d)


@dataclass
class ModelConfig:
    motion_dim: int = 267
    text_dim: int = 384
    d_model: int = 512
    fsd_layers: int = 4
    tgb_layers: int = 4
    heads: int = 8
    ffn: int = 2048
    dropout: float = 0.1
    # dropout on the attention probabilities (training only); None = `dropout`. Its masks
    # cost a quarter of a CPU training step (docs/training.md, "Speed").
    attn_dropout: float | None = None
    max_position: int = 256  # frames 0..max_position-1 (sinusoidal rows 1..max_position)
    fusion_reduction: int = 4  # fusion hidden width = d_model / fusion_reduction
    time_dim: int = 256  # sinusoidal width of the timestep before its MLP
    # Predict the given dims (yaw, root, ric, contacts) as a residual over the linear
    # interpolation of the obtained frames (see interpolate_cond); off = the paper's model.
    residual_lerp: bool = False

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        return dataclass_from_dict(cls, d, "model")

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def attention_dropout(self) -> float:
        return self.dropout if self.attn_dropout is None else float(self.attn_dropout)


def sinusoid_table(n: int, dim: int) -> torch.Tensor:
    """Fixed position table [n, dim]: even dims sin(p w_i), odd dims cos(p w_i), base 10000."""
    pos = torch.arange(n, dtype=torch.float64)[:, None]
    w = torch.exp(-math.log(10000.0) * torch.arange(0, dim, 2, dtype=torch.float64) / dim)
    table = torch.zeros(n, dim, dtype=torch.float64)
    table[:, 0::2] = torch.sin(pos * w)
    table[:, 1::2] = torch.cos(pos * w)[:, : dim // 2]
    return table.float()


def timestep_features(t: torch.Tensor, dim: int) -> torch.Tensor:
    """[B] integer steps -> [B, dim] = concat(cos(t w_i), sin(t w_i)), w_i = 10000^(-i/(dim/2))."""
    half = dim // 2
    w = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    a = t.to(torch.float32)[:, None] * w[None, :]
    return torch.cat([torch.cos(a), torch.sin(a)], dim=-1)


class Attention(nn.Module):
    """Multi-head attention with a key-valid mask [B, S] (true = attend). Every query row
    must have at least one valid key; the model guarantees it (time token, kind-3 slot,
    >= 1 text token). The memory's keys and values can be given precomputed (`kv`, from
    `project_kv`): the denoiser's step graph reuses them across a stage's steps."""

    def __init__(self, d: int, heads: int, dropout: float):
        super().__init__()
        assert d % heads == 0, "d_model must be divisible by heads"
        # dropout: on the attention probabilities, in training
        self.heads, self.dropout = heads, dropout
        self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))

    def project_kv(self, mem: torch.Tensor) -> torch.Tensor:
        """[B, S, d] -> keys and values side by side [B, S, 2d]."""
        return torch.cat([self.k(mem), self.v(mem)], dim=-1)

    def forward(self, x: torch.Tensor, mem: torch.Tensor | None, mem_valid: torch.Tensor,
                kv: torch.Tensor | None = None) -> torch.Tensor:
        B, Lq, d = x.shape
        h = self.heads

        def split(y):  # [B, S, d] -> [B, h, S, d/h]
            return y.reshape(B, y.shape[1], h, d // h).transpose(1, 2)

        if kv is None:
            kv = self.project_kv(mem)
        q, k, v = split(self.q(x)), split(kv[..., :d]), split(kv[..., d:])
        scores = q @ k.transpose(-1, -2) * (1.0 / math.sqrt(d // h))
        scores = scores.masked_fill(~mem_valid[:, None, None, :], float("-inf"))
        attn = torch.softmax(scores, dim=-1)
        if self.training and self.dropout > 0:
            attn = F.dropout(attn, self.dropout, True)
        y = (attn @ v).transpose(1, 2).reshape(B, Lq, d)
        return self.o(y)


def interpolate_cond(cond, cond_pos, cond_kind, x_pos):
    """[B, G, D]: at each target position, the linear interpolation of the obtained frames
    (cond kinds 1 and 2) on either side of it, in normalized space; the nearer one held
    beyond the first and last; 0 where there is none (text only). The base of
    ``residual_lerp``: the model then starts from interpolation, not from nothing."""
    real = ((cond_kind == 1) | (cond_kind == 2))[:, None, :]  # [B, 1, C]
    pc = cond_pos[:, None, :]  # [B, 1, C]
    pt = x_pos[:, :, None]  # [B, G, 1]
    big = torch.iinfo(torch.int64).max // 4
    left_ok, right_ok = real & (pc <= pt), real & (pc >= pt)
    left = torch.where(left_ok, pc, torch.full_like(pc, -big)).max(dim=-1)  # nearest before
    right = torch.where(right_ok, pc, torch.full_like(pc, big)).min(dim=-1)  # nearest after
    has_l, has_r = left_ok.any(dim=-1), right_ok.any(dim=-1)  # [B, G]
    D = cond.shape[-1]
    vl = torch.gather(cond, 1, left.indices[..., None].expand(-1, -1, D))
    vr = torch.gather(cond, 1, right.indices[..., None].expand(-1, -1, D))
    span = (right.values - left.values).clamp(min=1).to(cond.dtype)
    a = ((x_pos - left.values).to(cond.dtype) / span).clamp(0.0, 1.0)
    a = torch.where(has_l & has_r, a, torch.where(has_r, torch.ones_like(a), torch.zeros_like(a)))
    base = vl + a[..., None] * (vr - vl)
    return torch.where((has_l | has_r)[..., None], base, torch.zeros_like(base))


class FeedForward(nn.Module):
    def __init__(self, d: int, ffn: int, dropout: float):
        super().__init__()
        self.fc1, self.fc2, self.drop = nn.Linear(d, ffn), nn.Linear(ffn, d), nn.Dropout(dropout)

    def forward(self, x):
        return self.fc2(self.drop(F.gelu(self.fc1(x))))


class FSDBlock(nn.Module):
    """Post-norm transformer decoder block: text tokens attend to themselves, then to
    the embedded obtained frames."""

    def __init__(self, c: ModelConfig):
        super().__init__()
        d = c.d_model
        self.self_attn = Attention(d, c.heads, c.attention_dropout)
        self.frame_attn = Attention(d, c.heads, c.attention_dropout)
        self.ff = FeedForward(d, c.ffn, c.dropout)
        self.ln1, self.ln2, self.ln3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop = nn.Dropout(c.dropout)

    def forward(self, s, text_valid, mem, mem_valid):
        s = self.ln1(s + self.drop(self.self_attn(s, s, text_valid)))
        s = self.ln2(s + self.drop(self.frame_attn(s, mem, mem_valid)))
        return self.ln3(s + self.drop(self.ff(s)))


class TGBlock(nn.Module):
    """Text-Frame Guided Block (paper Eq. 13-15, with the official code's sum and /2)."""

    def __init__(self, c: ModelConfig):
        super().__init__()
        d = c.d_model
        self.self_attn = Attention(d, c.heads, c.attention_dropout)
        self.frame_attn = Attention(d, c.heads, c.attention_dropout)
        self.text_attn = Attention(d, c.heads, c.attention_dropout)
        self.fuse1 = nn.Linear(d, d // c.fusion_reduction)
        self.fuse2 = nn.Linear(d // c.fusion_reduction, 1)
        self.ff = FeedForward(d, c.ffn, c.dropout)
        self.ln1, self.ln2, self.ln3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop = nn.Dropout(c.dropout)

    def forward(self, x, x_valid, g_kv, g_valid, sem_kv, text_valid):
        """g_kv, sem_kv: this block's keys and values of the obtained frames (time token
        first) and of the semantics (`frame_attn.project_kv`, `text_attn.project_kv`)."""
        p = self.drop(self.self_attn(x, x, x_valid))  # among generating frames
        q = self.drop(self.frame_attn(x, None, g_valid, kv=g_kv))  # to obtained frames
        w = torch.sigmoid(self.fuse2(F.leaky_relu(self.fuse1(p + q))))  # [B, G+1, 1]
        x = self.ln1(x + (w * p + (1.0 - w) * q) / 2)  # the official code's /2
        x = self.ln2(x + self.drop(self.text_attn(x, None, text_valid, kv=sem_kv)))
        return self.ln3(x + self.drop(self.ff(x)))


class PMGModel(nn.Module):
    def __init__(self, config: ModelConfig):
        super().__init__()
        c = self.config = config
        d, D = c.d_model, c.motion_dim
        # row 0: the timestep token; row p + 1: frame p
        self.register_buffer("pos_table", sinusoid_table(c.max_position + 1, d), persistent=False)
        self.x_proj = nn.Linear(D, d)  # frames being generated
        self.given_proj = nn.Linear(D, d)  # cond kind 1: original given frames
        self.earlier_proj = nn.Linear(D, d)  # cond kind 2 (earlier stages) and kind 3
        self.no_frames = nn.Parameter(torch.randn(D))  # the learned "no frames" token (kind 3)
        self.time_mlp = nn.Sequential(nn.Linear(c.time_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.x_norm, self.cond_norm = nn.LayerNorm(d), nn.LayerNorm(d)
        self.text_proj = nn.Linear(c.text_dim, d)
        self.fsd = nn.ModuleList(FSDBlock(c) for _ in range(c.fsd_layers))
        self.tgb = nn.ModuleList(TGBlock(c) for _ in range(c.tgb_layers))
        self.out_proj = nn.Linear(d, D)
        if c.residual_lerp:
            from pmg.motion import given_mask  # numpy; a constant of the graph

            self.register_buffer("given_dims", torch.as_tensor(given_mask(), dtype=torch.float32), persistent=False)

    # -- embeddings ---------------------------------------------------------------
    def embed_cond(self, cond, cond_pos, cond_kind):
        """Embedded obtained frames [B, C, d] and their valid mask (kind != 0)."""
        kind = cond_kind[:, :, None]
        v = torch.where(kind == 3, self.no_frames.to(cond.dtype), cond)
        v = torch.where(kind == 0, torch.zeros_like(v), v)
        e = torch.where(kind == 1, self.given_proj(v), self.earlier_proj(v))
        e = self.cond_norm(e + self.pos_table[cond_pos + 1])
        return e, cond_kind != 0

    def time_token(self, t):
        """[B] -> [B, 1, d] (before the per-sequence position row 0 and LayerNorm)."""
        return self.time_mlp(timestep_features(t, self.config.time_dim))[:, None, :]

    # -- the two graphs -----------------------------------------------------------
    def semantics(self, text, text_valid, cond, cond_pos, cond_kind):
        """Frame-aware Semantics Decoder: text tokens [B, L, Dt] -> [B, L, d]."""
        mem, mem_valid = self.embed_cond(cond, cond_pos, cond_kind)
        s = self.text_proj(text)
        for blk in self.fsd:
            s = blk(s, text_valid, mem, mem_valid)
        return s

    def denoise(self, x, x_pos, x_valid, t, cond, cond_pos, cond_kind, semantics, text_valid):
        """Text-Frame Guided Blocks: noisy stage frames [B, G, D] at step t -> x0 [B, G, D]."""
        frame_kv, text_kv = self.prepare(cond, cond_pos, cond_kind, semantics)
        out = self.step(x, x_pos, x_valid, t, cond_kind, frame_kv, text_kv, text_valid)
        if self.config.residual_lerp:
            base = interpolate_cond(cond, cond_pos, cond_kind, x_pos) * self.given_dims.to(out.dtype)
            out = torch.where(x_valid[:, :, None], out + base, out)
        return out

    # -- the denoiser split at the stage boundary (docs/contract.md section 4) -------
    def prepare(self, cond, cond_pos, cond_kind, semantics):
        """What the denoiser's steps of one stage share: every TGB's keys and values of the
        embedded obtained frames [B, C, 2 N d] and of the semantics [B, L, 2 N d] (N = TGB
        layers; block n's keys then values at [2 n d, 2 (n + 1) d))."""
        gc, _ = self.embed_cond(cond, cond_pos, cond_kind)
        frame_kv = torch.cat([blk.frame_attn.project_kv(gc) for blk in self.tgb], dim=-1)
        text_kv = torch.cat([blk.text_attn.project_kv(semantics) for blk in self.tgb], dim=-1)
        return frame_kv, text_kv

    def step(self, x, x_pos, x_valid, t, cond_kind, frame_kv, text_kv, text_valid):
        """One denoiser call from `prepare`'s keys and values: x0 [B, G, D] (without the
        residual-over-interpolation base, which `denoise` adds)."""
        B, d = x.shape[0], self.config.d_model
        row0 = self.pos_table[0]
        tau = self.time_token(t)
        x = torch.where(x_valid[:, :, None], x, torch.zeros_like(x))
        hx = torch.cat([tau + row0, self.x_proj(x) + self.pos_table[x_pos + 1]], dim=1)
        hx = self.x_norm(hx)
        tau_g = self.cond_norm(tau + row0)  # the time token leads the obtained frames too
        ones = torch.ones(B, 1, dtype=torch.bool, device=x.device)
        hx_valid = torch.cat([ones, x_valid], dim=1)
        g_valid = torch.cat([ones, cond_kind != 0], dim=1)
        for n, blk in enumerate(self.tgb):
            lo, hi = 2 * n * d, 2 * (n + 1) * d
            g_kv = torch.cat([blk.frame_attn.project_kv(tau_g), frame_kv[..., lo:hi]], dim=1)
            hx = blk(hx, hx_valid, g_kv, g_valid, text_kv[..., lo:hi], text_valid)
        out = self.out_proj(hx[:, 1:])
        return torch.where(x_valid[:, :, None], out, torch.zeros_like(out))

    def forward(self, x, x_pos, x_valid, t, cond, cond_pos, cond_kind, text, text_valid):
        sem = self.semantics(text, text_valid, cond, cond_pos, cond_kind)
        return self.denoise(x, x_pos, x_valid, t, cond, cond_pos, cond_kind, sem, text_valid)


def count_parameters(model: nn.Module, trainable_only: bool = True) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


def load_checkpoint(path, map_location="cpu", weights: str = "ema"):
    """Load RUN_DIR/checkpoint.pt -> (full config dict, PMGModel in eval mode).

    weights: "ema" (default; what sampling and export use) or "model" (raw weights).
    """
    ckpt = torch.load(path, map_location=map_location, weights_only=False)
    config = ckpt["config"]
    model = PMGModel(ModelConfig.from_dict(config["model"]))
    model.load_state_dict(ckpt[weights])
    model.eval()
    return config, model
