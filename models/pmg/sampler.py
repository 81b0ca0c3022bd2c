"""The reference progressive sampler (docs/contract.md sections 2 and 3).

One request: text, number of frames N, given frames (any number, zero included) and K.
Frames are partitioned into stages (pmg.partition); stage after stage a fresh diffusers
UniPC run (the contract's exact configuration, ``set_timesteps(steps)`` anew) generates
that stage's frames, conditioned on the text and every frame obtained so far:

- text: one text-encoder call on ``[text, ""]`` (cond, uncond), padded to the longer;
- per stage: cond slots = frames of earlier stages in frame order (kind 1 given, masked;
  kind 2 generated, full x0), or the single kind-3 slot; FSD once per branch;
- per step: the denoiser on the batch [cond, uncond], ``x0 = u + s (c - u)``, UniPC step;
- the stage's frames are the ``prev_sample`` of the last step.

The loop is written once, over a :class:`GraphRunner` with the three graph calls of the
bundle. :class:`TorchRunner` runs the PyTorch modules, :class:`OrtRunner` the exported
ONNX files of a bundle with ONNX Runtime (no torch modules); both give the same numbers
(1e-4). Noise is either passed in (per-stage arrays ``[G_k, 267]``) or drawn from a
``torch.Generator`` stage after stage. The Rust engine does the same loop.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch
from diffusers import UniPCMultistepScheduler

from pmg import selfcheck
from pmg.motion import DEFAULT_CONTACT_HEIGHT, PMG_DIM, encode_keyframes, mask_given
from pmg.output import output
from pmg.partition import stage_of_frames
from pmg.slots import build_cond

__all__ = [
    "SCHEDULER_CONFIG",
    "make_scheduler",
    "GraphRunner",
    "TorchRunner",
    "OrtRunner",
    "SampleResult",
    "GenerateResult",
    "sample",
    "sample_with",
    "generate",
    "generate_with",
    "generate_bundle",
]

# docs/contract.md section 3, verbatim.
SCHEDULER_CONFIG = {
    "num_train_timesteps": 1000,
    "beta_start": 1e-4,
    "beta_end": 0.02,
    "beta_schedule": "linear",
    "solver_order": 2,
    "prediction_type": "sample",
    "predict_x0": True,
    "solver_type": "bh2",
    "lower_order_final": True,
    "timestep_spacing": "linspace",
    "final_sigmas_type": "zero",
    "thresholding": False,
    "disable_corrector": [],
}


def make_scheduler(steps: int | None = None) -> UniPCMultistepScheduler:
    """A fresh UniPC scheduler with the contract's configuration (and its timesteps set
    when ``steps`` is given)."""
    cfg = dict(SCHEDULER_CONFIG)
    cfg["disable_corrector"] = list(cfg["disable_corrector"])
    sched = UniPCMultistepScheduler(**cfg)
    if steps is not None:
        with warnings.catch_warnings():  # numpy 2 __array__(copy=) notice inside diffusers
            warnings.simplefilter("ignore", DeprecationWarning)
            sched.set_timesteps(int(steps))
    return sched


# --------------------------------------------------------------------------------------------
# graph runners: numpy in, numpy out, the names and dtypes of the bundle graphs
# --------------------------------------------------------------------------------------------


class GraphRunner:
    """The three graphs and the tokenizer. Arrays are numpy with the contract's dtypes."""

    def tokenize(self, texts: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def text_encoder(self, input_ids: np.ndarray, attention_mask: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def fsd(self, text, text_valid, cond, cond_pos, cond_kind) -> np.ndarray:
        raise NotImplementedError

    def denoiser(self, x, x_pos, x_valid, t, cond, cond_pos, cond_kind, semantics, text_valid) -> np.ndarray:
        raise NotImplementedError


class TorchRunner(GraphRunner):
    """PyTorch modules: a pmg.model.PMGModel and a pmg.text.TextEncoder."""

    def __init__(self, model: torch.nn.Module, text_encoder: torch.nn.Module):
        self.model = model.eval()
        self.text = text_encoder.eval()

    def tokenize(self, texts):
        ids, mask = self.text.tokenize(list(texts))
        return ids.numpy(), mask.numpy()

    @torch.no_grad()
    def text_encoder(self, input_ids, attention_mask):
        out = self.text(torch.from_numpy(input_ids), torch.from_numpy(attention_mask))
        return out.float().numpy()

    @torch.no_grad()
    def fsd(self, text, text_valid, cond, cond_pos, cond_kind):
        t = [torch.from_numpy(np.ascontiguousarray(a)) for a in (text, text_valid, cond, cond_pos, cond_kind)]
        return self.model.semantics(*t).float().numpy()

    @torch.no_grad()
    def denoiser(self, x, x_pos, x_valid, t, cond, cond_pos, cond_kind, semantics, text_valid):
        a = [torch.from_numpy(np.ascontiguousarray(v)) for v in
             (x, x_pos, x_valid, t, cond, cond_pos, cond_kind, semantics, text_valid)]
        return self.model.denoise(*a).float().numpy()


class OrtRunner(GraphRunner):
    """ONNX Runtime sessions on a bundle's graphs (fp32, or the int8 variants)."""

    def __init__(self, bundle, int8: bool | Sequence[str] = False, threads: int | None = None):
        import onnxruntime as ort
        from tokenizers import Tokenizer

        from pmg.bundle import GRAPHS, Bundle, load_bundle

        if not isinstance(bundle, Bundle):
            bundle = load_bundle(bundle)
        self.bundle = bundle
        opts = ort.SessionOptions()
        opts.log_severity_level = 3
        if threads:
            opts.intra_op_num_threads = int(threads)
            opts.inter_op_num_threads = 1
        use8 = set(GRAPHS if int8 is True else (int8 or ()))
        self.sessions = {}
        for g in GRAPHS:
            path = bundle.graph_path(g, int8=g in use8)
            self.sessions[g] = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        self.tokenizer = Tokenizer.from_file(str(bundle.paths["tokenizer"]))
        te = bundle.text_encoder
        self.max_tokens = int(te["max_tokens"])
        self.kind = te["kind"]
        self.pad_id = int(te.get("pad_id", 0))

    def tokenize(self, texts):
        from pmg.text import tokenize_texts

        return tokenize_texts(self.tokenizer, list(texts), self.max_tokens, self.kind, self.pad_id)

    def _run(self, graph: str, feeds: dict) -> np.ndarray:
        return self.sessions[graph].run(None, feeds)[0]

    def text_encoder(self, input_ids, attention_mask):
        return self._run("text_encoder", {"input_ids": input_ids.astype(np.int64),
                                          "attention_mask": attention_mask.astype(np.int64)})

    def fsd(self, text, text_valid, cond, cond_pos, cond_kind):
        return self._run("fsd", {
            "text": text.astype(np.float32), "text_valid": text_valid.astype(bool),
            "cond": cond.astype(np.float32), "cond_pos": cond_pos.astype(np.int64),
            "cond_kind": cond_kind.astype(np.int64)})

    def denoiser(self, x, x_pos, x_valid, t, cond, cond_pos, cond_kind, semantics, text_valid):
        return self._run("denoiser", {
            "x": x.astype(np.float32), "x_pos": x_pos.astype(np.int64), "x_valid": x_valid.astype(bool),
            "t": t.astype(np.int64), "cond": cond.astype(np.float32), "cond_pos": cond_pos.astype(np.int64),
            "cond_kind": cond_kind.astype(np.int64), "semantics": semantics.astype(np.float32),
            "text_valid": text_valid.astype(bool)})


# --------------------------------------------------------------------------------------------
# the loop
# --------------------------------------------------------------------------------------------


@dataclass
class SampleResult:
    features: np.ndarray  # f32 [N, 267] normalized; given frames = their masked values
    stage_of_frame: np.ndarray  # i64 [N], 0 = given
    given: np.ndarray  # f32 [N, 267] normalized masked given frames, 0 elsewhere
    noise: list = field(default_factory=list)  # per stage f32 [G_k, 267]
    stage_x0: list = field(default_factory=list)  # per stage f32 [G_k, 267]
    stage_frames: list = field(default_factory=list)  # per stage i64 [G_k]
    input_ids: np.ndarray | None = None  # i64 [2, L]: cond, uncond
    attention_mask: np.ndarray | None = None  # i64 [2, L]
    token_features: np.ndarray | None = None  # f32 [2, L, Dt]
    timesteps: list = field(default_factory=list)  # the integer timesteps of each stage

    @property
    def n_stages(self) -> int:
        return len(self.stage_x0)


def _check_request(n_frames, given_frames, given_values, stages, steps, guidance):
    if int(n_frames) < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    if int(stages) < 1:
        raise ValueError(f"stages must be >= 1, got {stages}")
    if int(steps) < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if not np.isfinite(float(guidance)):
        raise ValueError(f"guidance must be finite, got {guidance}")
    frames = [int(f) for f in given_frames]
    if len(set(frames)) != len(frames):
        raise ValueError(f"duplicate given frames: {frames}")
    bad = [f for f in frames if not 0 <= f < n_frames]
    if bad:
        raise ValueError(f"given frames {bad} out of range [0, {n_frames})")
    vals = np.zeros((0, PMG_DIM), np.float32) if given_values is None else np.asarray(given_values, np.float32)
    if vals.ndim != 2 or vals.shape != (len(frames), PMG_DIM):
        raise ValueError(f"given_values must be [{len(frames)}, {PMG_DIM}], got {list(vals.shape)}")
    if not np.isfinite(vals).all():
        raise ValueError("given_values contain NaN or inf")
    return frames, vals


def sample_with(
    runner: GraphRunner,
    text: str,
    n_frames: int,
    given_frames: Sequence[int] = (),
    given_values: np.ndarray | None = None,
    stages: int = 3,
    steps: int = 10,
    guidance: float = 3.0,
    noise: Sequence[np.ndarray] | None = None,
    generator: torch.Generator | None = None,
) -> SampleResult:
    """The progressive loop on any GraphRunner. See the module docstring."""
    frames, vals = _check_request(n_frames, given_frames, given_values, stages, steps, guidance)
    n = int(n_frames)
    stage = stage_of_frames(n, frames, int(stages)).astype(np.int64)
    n_stages = int(stage.max())  # 0 when every frame is given

    given = np.zeros((n, PMG_DIM), np.float32)
    if frames:
        given[frames] = mask_given(vals)
    final = given.copy()

    if noise is not None:
        noise = [np.asarray(z, np.float32) for z in noise]
        if len(noise) != n_stages:
            raise ValueError(f"noise has {len(noise)} arrays, the request has {n_stages} stages")
        for k, z in enumerate(noise, start=1):
            g_k = int((stage == k).sum())
            if z.shape != (g_k, PMG_DIM):
                raise ValueError(f"noise for stage {k} must be [{g_k}, {PMG_DIM}], got {list(z.shape)}")

    ids, mask = runner.tokenize([text, ""])
    feats = np.asarray(runner.text_encoder(ids, mask), np.float32)
    text_valid = mask != 0
    res = SampleResult(features=final, stage_of_frame=stage, given=given,
                       input_ids=ids, attention_mask=mask, token_features=feats)
    stage_t = torch.from_numpy(stage)[None]
    s = float(guidance)
    for k in range(1, n_stages + 1):
        c = build_cond(torch.from_numpy(final)[None], stage_t, k)
        cond = np.repeat(c.cond.numpy(), 2, axis=0)
        cond_pos = np.repeat(c.cond_pos.numpy(), 2, axis=0)
        cond_kind = np.repeat(c.cond_kind.numpy(), 2, axis=0)
        tgt = np.nonzero(stage == k)[0].astype(np.int64)
        g_k = len(tgt)
        x_pos = np.repeat(tgt[None], 2, axis=0)
        x_valid = np.ones((2, g_k), dtype=bool)
        sem = np.asarray(runner.fsd(feats, text_valid, cond, cond_pos, cond_kind), np.float32)

        if noise is not None:
            x_t = noise[k - 1].copy()
        else:
            x_t = torch.randn((g_k, PMG_DIM), generator=generator, dtype=torch.float32).numpy()
        sched = make_scheduler(int(steps))  # state reset per stage
        x = torch.from_numpy(x_t.copy())
        ts = []
        for t in sched.timesteps:
            ti = int(t)
            ts.append(ti)
            xb = np.repeat(x.numpy()[None], 2, axis=0)
            out = np.asarray(runner.denoiser(xb, x_pos, x_valid, np.full((2,), ti, np.int64),
                                             cond, cond_pos, cond_kind, sem, text_valid), np.float32)
            x0 = out[1] + s * (out[0] - out[1])
            x = sched.step(torch.from_numpy(x0), t, x).prev_sample
        x_k = x.numpy().astype(np.float32)
        final[tgt] = x_k
        res.noise.append(x_t)
        res.stage_x0.append(x_k)
        res.stage_frames.append(tgt)
        res.timesteps.append(ts)
    res.features = final
    return res


def sample(model: torch.nn.Module, text_encoder: torch.nn.Module, *args, **kwargs) -> SampleResult:
    """The progressive loop on PyTorch modules (pmg.model.PMGModel, pmg.text.TextEncoder).
    The other arguments are sample_with's after the runner (passed on, so that its defaults
    and checks are the only ones)."""
    return sample_with(TorchRunner(model, text_encoder), *args, **kwargs)


# --------------------------------------------------------------------------------------------
# world-space keyframes in, world-space joints out
# --------------------------------------------------------------------------------------------


@dataclass
class GenerateResult:
    joints: np.ndarray  # f32 [N, 22, 3] world space
    raw: np.ndarray  # f32 [N, 267] de-normalized canonical features
    sample: SampleResult
    transform: object  # pmg.motion.CanonicalTransform: joints = transform.invert(canonical joints)
    rotations: np.ndarray | None = None  # f32 [N, 22, 4] local quaternions (pmg.skeleton)
    stage_joints: list = field(default_factory=list)  # per stage f32 [G_k, 22, 3]: its event's joints
    trust: float = 1.0  # the self-check's weight (pmg.selfcheck); 1 without it

    @property
    def features(self) -> np.ndarray:
        return self.sample.features


def _keyframe_list(keyframes) -> list:
    out = []
    for kf in keyframes or ():
        if isinstance(kf, dict):
            out.append((int(kf["frame"]), np.asarray(kf["joints"], np.float64)))
        else:
            f, j = kf
            out.append((int(f), np.asarray(j, np.float64)))
    return out


def generate_with(
    runner: GraphRunner,
    text: str,
    n_frames: int,
    keyframes=(),
    mean: np.ndarray | None = None,
    std: np.ndarray | None = None,
    contact_height: Sequence[float] = DEFAULT_CONTACT_HEIGHT,
    stages: int = 3,
    steps: int = 10,
    guidance: float = 3.0,
    noise: Sequence[np.ndarray] | None = None,
    generator: torch.Generator | None = None,
    foot_lock: bool = True,
    self_check: bool = False,
    stage_events: bool = True,
) -> GenerateResult:
    """Keyframes ``[(frame, joints [22, 3]), ...]`` (or dicts with "frame"/"joints") in the
    user's world -> world joints [N, 22, 3]: encode_keyframes, the loop, de-normalize, then
    the output stages of pmg.output (root decoded from the velocity channels and anchored
    to the keyframes, a rigid skeleton, feet locked unless ``foot_lock`` is false, the
    placement in the user's world). ``self_check``: from 3 keyframes on, generate once more
    per keyframe without it, and move the motion toward the keyframes' interpolation as far
    as the model missed the hidden ones (pmg.selfcheck; its trust is ``result.trust``,
    and the stage events carry the moved motion too). ``stage_events``: false leaves
    ``result.stage_joints`` empty (the self-check's hidden runs: nobody reads theirs, and
    each costs a pass of the output stages)."""
    if mean is None or std is None:
        raise ValueError("generate needs the 267-dim mean and std")
    mean = np.asarray(mean, np.float32).reshape(-1)
    std = np.asarray(std, np.float32).reshape(-1)
    kfs = _keyframe_list(keyframes)
    bad = [f for f, _ in kfs if not 0 <= f < int(n_frames)]
    if bad:
        raise ValueError(f"keyframe frames {bad} out of range [0, {n_frames})")
    transform, frames, values = encode_keyframes(kfs, mean, std, contact_height)
    res = sample_with(runner, text, n_frames, frames, values, stages, steps, guidance, noise, generator)
    raw = (res.features * std + mean).astype(np.float32)
    given = res.stage_of_frame == 0
    trust = 1.0
    hidden = selfcheck.hidden_requests(kfs) if self_check else []
    if hidden:  # after the request's own sampling, so that its noise is the same either way
        # (the service runs them first: its noise is seeded per job)
        predicted = {f: generate_with(runner, text, n_frames, rest, mean, std, contact_height, stages, steps,
                                      guidance, None, generator, foot_lock, stage_events=False).joints[f]
                     for f, rest in hidden}
        trust = selfcheck.trust_of(int(n_frames), kfs, predicted)
    out = output(raw, given, transform, foot_lock=foot_lock, contact_height=contact_height, trust_weight=trust)
    # what each stage event carries: the same output stages on the frames obtained so far
    # (the last stage knows every frame: its event carries the final joints, not run again)
    stage_joints = [
        (out if k == res.n_stages else
         output(raw, given, transform, known=res.stage_of_frame <= k, foot_lock=foot_lock,
                contact_height=contact_height, placement=out.placement, trust_weight=trust)
         ).joints[res.stage_of_frame == k]
        for k in range(1, res.n_stages + 1) if stage_events
    ]
    return GenerateResult(joints=out.joints, raw=raw, sample=res, transform=out.placement, rotations=out.rotations,
                          stage_joints=stage_joints, trust=trust)


def generate(model: torch.nn.Module, text_encoder: torch.nn.Module, *args, **kwargs) -> GenerateResult:
    """generate_with on PyTorch modules; the other arguments are generate_with's after the
    runner."""
    return generate_with(TorchRunner(model, text_encoder), *args, **kwargs)


def generate_bundle(bundle, text, n_frames, keyframes=(), int8=False, **kw) -> GenerateResult:
    """generate_with on a bundle's ONNX graphs (mean/std/contact heights from its manifest)."""
    runner = bundle if isinstance(bundle, OrtRunner) else OrtRunner(bundle, int8=int8)
    b = runner.bundle
    d = b.manifest["defaults"]
    for k in ("stages", "steps", "guidance"):
        kw.setdefault(k, d[k])
    return generate_with(runner, text, n_frames, keyframes, b.mean, b.std, b.contact_height, **kw)

