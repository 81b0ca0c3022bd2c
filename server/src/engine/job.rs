//! One request inside the engine: a small state machine
//! `Text -> Fsd(k) -> Step(k) ... -> Fsd(k+1) -> ... -> Finish`.
//!
//! A job never calls a graph itself. The batcher asks each job how many rows it
//! needs in the next call, lets it write them at its row offset, runs one padded call
//! for all jobs, and hands each job its rows back. So the per-job math (slots, CFG,
//! UniPC, stage output) is the same whether the job runs alone or in a batch, which
//! is what makes a batched result equal its solo one.
//!
//! Samples of a job share the text, the keyframes and the partition, so they move in
//! lockstep; each sample is an independent row (its own noise stream, cond values and
//! sampler state).
//!
//! Joints leave a job through [`output`](crate::output) only: each stage event carries
//! what the output stages make of the frames obtained so far (stages <= k), the result
//! what they make of the whole motion. The last stage's run is the result's, so it is
//! kept rather than computed twice.

use std::sync::Arc;
use std::time::Instant;

use tokio::sync::mpsc;

use crate::backend::{copy_into, DenoiseBatch, FsdBatch, StageMemory};
use crate::bundle::Bundle;
use crate::metrics::METRICS;
use crate::motion::{self, EncodedKeyframes, FEATURE_DIM};
use crate::noise::{self, NoiseSource, SampleNoise};
use crate::output::{self, Output};
use crate::partition::Partition;
use crate::request::{
    GenerateRequest, GenerateResult, JobEvent, KeyframeReport, SampleResult, StageUpdate, Timings,
};
use crate::unipc;

/// cond_kind values (docs/contract.md section 2).
pub const KIND_PAD: i64 = 0;
pub const KIND_GIVEN: i64 = 1;
pub const KIND_EARLIER: i64 = 2;
pub const KIND_NONE: i64 = 3;

/// Where a job's events go.
pub(crate) enum Sink {
    Channel(mpsc::Sender<JobEvent>),
    Collect(Vec<JobEvent>),
}

impl Sink {
    /// False when the receiver is gone.
    fn send(&mut self, ev: JobEvent) -> bool {
        match self {
            // capacity covers every event of the job, so try_send is never Full
            Sink::Channel(tx) => tx.try_send(ev).is_ok(),
            Sink::Collect(v) => {
                v.push(ev);
                true
            }
        }
    }

    pub(crate) fn is_closed(&self) -> bool {
        match self {
            Sink::Channel(tx) => tx.is_closed(),
            Sink::Collect(_) => false,
        }
    }
}

/// What the engine recorded of a job beyond its result (parity tests).
#[derive(Debug, Clone, Default)]
pub struct Trace {
    /// Normalized, masked given frames `[frames * 267]`, zero rows where not given.
    pub given: Vec<f32>,
    pub stage_of_frame: Vec<usize>,
    /// The cond text's token features `[text_len * text_dim]` (empty if no stage ran).
    pub text_features: Vec<f32>,
    pub text_len: usize,
    /// `stage_x0[sample][k - 1]`: the normalized `[G_k * 267]` stage k produced.
    pub stage_x0: Vec<Vec<Vec<f32>>>,
    /// `features[sample]`: the normalized final motion `[frames * 267]`.
    pub features: Vec<Vec<f32>>,
    /// The integer timesteps of a stage.
    pub timesteps: Vec<i64>,
}

/// The cached features of the empty text (the unconditional branch).
#[derive(Debug, Clone)]
pub(crate) struct UncondText {
    pub feats: Vec<f32>,
    pub len: usize,
}

/// How a job left the engine.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum End {
    Done,
    Failed,
    /// Its client went away.
    Cancelled,
    /// Its deadline passed.
    Expired,
}

/// What a job costs in a denoiser call: its rows (`samples x branches`) and the
/// target slots of its largest stage. A call's cost is `sum(rows) x max(slots)`
/// (every row is padded to the call's largest stage).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub(crate) struct Footprint {
    pub rows: usize,
    pub slots: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Phase {
    /// Needs its text encoded.
    Text,
    /// Stage k set up, needs its FSD call.
    Fsd(usize),
    /// Stepping stage k.
    Step(usize),
    /// Every stage done (or none to do): the result can be built.
    Finish,
    /// Result sent, failed or cancelled: remove.
    Gone,
}

struct SampleState {
    /// Normalized frames obtained so far `[frames * 267]` (given frames masked).
    final_x: Vec<f32>,
    noise: SampleNoise,
    /// The current sample of this stage `[G_k * 267]`.
    x: Vec<f32>,
    unipc: Option<unipc::State>,
    /// Cond slot values of this stage `[C_k * 267]`.
    cond: Vec<f32>,
    /// What this stage's denoiser calls share, cond branch then uncond branch.
    memory: [BranchMemory; 2],
    /// The output of the whole motion, once the last stage is done.
    output: Option<Output>,
}

/// One branch's share of a stage ([`StageMemory`]): the semantics `[len * d]`, or the
/// stage graphs' keys and values `frame_kv [C_k * width]`, `text_kv [len * width]`.
#[derive(Default)]
struct BranchMemory {
    semantics: Vec<f32>,
    frame_kv: Vec<f32>,
    text_kv: Vec<f32>,
}

/// One FSD call's outputs (and `prepare`'s, with the stage graphs), for the jobs to
/// take their rows from.
pub(crate) struct FsdOutputs<'a> {
    pub l: usize,
    pub c: usize,
    pub memory: StageMemory,
    /// `[b, l, d]`; read with [`StageMemory::Semantics`].
    pub semantics: &'a [f32],
    /// `[b, c, width]` and `[b, l, width]`; read with [`StageMemory::KeysValues`].
    pub frame_kv: &'a [f32],
    pub text_kv: &'a [f32],
}

pub(crate) struct Job {
    pub id: u64,
    pub req: GenerateRequest,
    bundle: Arc<Bundle>,
    enc: EncodedKeyframes,
    part: Partition,
    schedule: Arc<unipc::Schedule>,
    /// False when guidance is exactly 1 (x0 = c): the uncond branch is skipped.
    use_uncond: bool,
    pub phase: Phase,
    /// Cond token features `[lc * text_dim]`.
    text: Vec<f32>,
    lc: usize,
    samples: Vec<SampleState>,
    cond_pos: Vec<i64>,
    cond_kind: Vec<i64>,
    targets: Vec<i64>,
    pub sink: Sink,
    submitted: Instant,
    admitted: Option<Instant>,
    text_ms: f64,
    stage_started: Instant,
    stage_ms: Vec<f64>,
    trace: Option<Trace>,
    x0: Vec<f32>,
    /// When the request gives up; the engine drops the job at its next step after it.
    pub deadline: Option<Instant>,
    /// Set when the job leaves (phase `Gone`).
    pub end: Option<End>,
}

/// Engine-side checks of a request (the front ends validate first; these keep a bad
/// request from reaching the graphs whatever the caller).
pub(crate) fn check_request(req: &GenerateRequest, bundle: &Bundle) -> Result<(), String> {
    let m = &bundle.manifest;
    if req.frames < 1 || req.frames > m.motion.max_frames {
        return Err(format!(
            "frames must be in 1..={}, got {}",
            m.motion.max_frames, req.frames
        ));
    }
    if req.stages < 1 {
        return Err("stages must be >= 1".into());
    }
    if req.steps < 1 || req.steps > m.diffusion.num_train_timesteps {
        return Err(format!(
            "steps must be in 1..={}, got {}",
            m.diffusion.num_train_timesteps, req.steps
        ));
    }
    if !req.guidance.is_finite() {
        return Err("guidance must be finite".into());
    }
    if req.samples < 1 {
        return Err("samples must be >= 1".into());
    }
    if req.token_ids.is_empty() || req.token_ids.len() > m.text_encoder.max_tokens {
        return Err(format!(
            "token_ids must have 1..={} tokens, got {}",
            m.text_encoder.max_tokens,
            req.token_ids.len()
        ));
    }
    let mut seen = std::collections::BTreeSet::new();
    for k in &req.keyframes {
        if k.frame >= req.frames {
            return Err(format!(
                "keyframe frame {} is not < frames {}",
                k.frame, req.frames
            ));
        }
        if !seen.insert(k.frame) {
            return Err(format!("duplicate keyframe frame {}", k.frame));
        }
        if k.joints.iter().flatten().any(|v| !v.is_finite()) {
            return Err(format!(
                "keyframe {} has a non-finite joint coordinate",
                k.frame
            ));
        }
    }
    Ok(())
}

/// How many events a job can send: one per sample and stage, then the final one.
pub(crate) fn event_capacity(req: &GenerateRequest) -> usize {
    let given: Vec<usize> = req.keyframes.iter().map(|k| k.frame).collect();
    let n = Partition::new(req.frames, &given, req.stages).n_stages();
    req.samples * n + 1
}

impl Job {
    pub(crate) fn new(
        id: u64,
        req: GenerateRequest,
        bundle: Arc<Bundle>,
        schedule: Arc<unipc::Schedule>,
        noise_src: NoiseSource,
        sink: Sink,
        trace: bool,
    ) -> Result<Job, String> {
        let submitted = Instant::now();
        check_request(&req, &bundle)?;
        let enc = motion::encode_keyframes(
            &req.keyframes,
            req.frames,
            &bundle.normalizer,
            &bundle.manifest.keyframe.contact_height,
        );
        let part = Partition::new(req.frames, &enc.frames, req.stages);
        let given_arc = match &noise_src {
            NoiseSource::Given(v) => {
                let sizes: Vec<usize> = part.stages.iter().map(Vec::len).collect();
                noise::check_given(v, &sizes).map_err(|e| e.to_string())?;
                Some(Arc::new(v.clone()))
            }
            NoiseSource::Seeded(_) => None,
        };
        let samples = (0..req.samples)
            .map(|s| SampleState {
                final_x: enc.given.clone(),
                noise: match (&noise_src, &given_arc) {
                    (NoiseSource::Seeded(seed), _) => SampleNoise::seeded(*seed, s),
                    (NoiseSource::Given(_), Some(a)) => SampleNoise::given(a.clone()),
                    (NoiseSource::Given(_), None) => unreachable!("given noise checked above"),
                },
                x: Vec::new(),
                unipc: None,
                cond: Vec::new(),
                memory: Default::default(),
                output: None,
            })
            .collect();
        let trace = trace.then(|| Trace {
            given: enc.given.clone(),
            stage_of_frame: part.stage_of_frame.clone(),
            stage_x0: vec![Vec::new(); req.samples],
            timesteps: schedule.timesteps.clone(),
            ..Trace::default()
        });
        let phase = if part.n_stages() == 0 {
            Phase::Finish
        } else {
            Phase::Text
        };
        Ok(Job {
            id,
            use_uncond: req.guidance != 1.0,
            req,
            bundle,
            enc,
            part,
            schedule,
            phase,
            text: Vec::new(),
            lc: 0,
            samples,
            cond_pos: Vec::new(),
            cond_kind: Vec::new(),
            targets: Vec::new(),
            sink,
            submitted,
            admitted: None,
            text_ms: 0.0,
            stage_started: submitted,
            stage_ms: Vec::new(),
            trace,
            x0: Vec::new(),
            deadline: None,
            end: None,
        })
    }

    pub(crate) fn submitted(&self) -> Instant {
        self.submitted
    }

    pub(crate) fn footprint(&self) -> Footprint {
        Footprint {
            rows: self.rows(),
            slots: self.part.stages.iter().map(Vec::len).max().unwrap_or(0),
        }
    }

    /// Drops the job (phase `Gone`) when its deadline has passed or its client
    /// went away; true when it did.
    pub(crate) fn drop_if_left(&mut self, now: Instant) -> bool {
        if self.phase == Phase::Gone {
            return false;
        }
        if self.deadline.is_some_and(|d| now >= d) {
            self.expire();
            true
        } else if self.sink.is_closed() {
            self.cancel();
            true
        } else {
            false
        }
    }

    pub(crate) fn mark_admitted(&mut self, now: Instant) {
        self.admitted = Some(now);
        METRICS
            .queue_seconds
            .observe((now - self.submitted).as_secs_f64());
    }

    pub(crate) fn token_ids(&self) -> &[i64] {
        &self.req.token_ids
    }

    /// Store the cond text features (row of a text-encoder call, `lc` valid positions).
    pub(crate) fn set_text(&mut self, feats: &[f32], text_ms: f64) -> Result<(), String> {
        self.lc = self.req.token_ids.len();
        self.text = feats.to_vec();
        self.text_ms = text_ms;
        if let Some(t) = &mut self.trace {
            t.text_features = self.text.clone();
            t.text_len = self.lc;
        }
        self.begin_stage(1)
    }

    /// Build stage k: cond slots, targets, noise, a fresh sampler.
    fn begin_stage(&mut self, k: usize) -> Result<(), String> {
        let sof = &self.part.stage_of_frame;
        self.cond_pos.clear();
        self.cond_kind.clear();
        for (f, &s) in sof.iter().enumerate() {
            if s < k {
                self.cond_pos.push(f as i64);
                self.cond_kind
                    .push(if s == 0 { KIND_GIVEN } else { KIND_EARLIER });
            }
        }
        let none = self.cond_pos.is_empty();
        if none {
            self.cond_pos.push(0);
            self.cond_kind.push(KIND_NONE);
        }
        self.targets.clear();
        self.targets
            .extend(self.part.stages[k - 1].iter().map(|&f| f as i64));
        let g = self.targets.len();
        let c = self.cond_pos.len();
        for s in &mut self.samples {
            s.cond.clear();
            s.cond.resize(c * FEATURE_DIM, 0.0);
            if !none {
                for (slot, &f) in self.cond_pos.iter().enumerate() {
                    let f = f as usize;
                    s.cond[slot * FEATURE_DIM..(slot + 1) * FEATURE_DIM]
                        .copy_from_slice(&s.final_x[f * FEATURE_DIM..(f + 1) * FEATURE_DIM]);
                }
            }
            s.x.clear();
            s.x.resize(g * FEATURE_DIM, 0.0);
            s.noise.fill_stage(k, &mut s.x).map_err(|e| e.to_string())?;
            s.unipc = Some(unipc::State::new(&self.schedule, g * FEATURE_DIM));
        }
        self.stage_started = Instant::now();
        self.phase = Phase::Fsd(k);
        Ok(())
    }

    fn branches(&self) -> usize {
        if self.use_uncond {
            2
        } else {
            1
        }
    }

    /// Rows this job takes in an FSD or denoiser call.
    pub(crate) fn rows(&self) -> usize {
        self.samples.len() * self.branches()
    }

    /// Longest text of its rows (for the batch's padded L).
    pub(crate) fn max_text_len(&self, uncond: &UncondText) -> usize {
        if self.use_uncond {
            self.lc.max(uncond.len)
        } else {
            self.lc
        }
    }

    pub(crate) fn cond_slots(&self) -> usize {
        self.cond_pos.len()
    }

    pub(crate) fn target_slots(&self) -> usize {
        self.targets.len()
    }

    /// Write this job's FSD rows at `row0` (the batch is already reset to zeros).
    pub(crate) fn write_fsd(&self, b: &mut FsdBatch, row0: usize, uncond: &UncondText, dt: usize) {
        let (l, c) = (b.l, b.c);
        let mut row = row0;
        for s in &self.samples {
            for branch in 0..self.branches() {
                let (feats, len) = if branch == 0 {
                    (&self.text[..], self.lc)
                } else {
                    (&uncond.feats[..], uncond.len)
                };
                b.text[row * l * dt..row * l * dt + len * dt].copy_from_slice(&feats[..len * dt]);
                b.text_valid[row * l..row * l + len].fill(true);
                let nc = self.cond_pos.len();
                b.cond[row * c * FEATURE_DIM..(row * c + nc) * FEATURE_DIM]
                    .copy_from_slice(&s.cond);
                b.cond_pos[row * c..row * c + nc].copy_from_slice(&self.cond_pos);
                b.cond_kind[row * c..row * c + nc].copy_from_slice(&self.cond_kind);
                row += 1;
            }
        }
    }

    /// Take this job's rows of an FSD call (its semantics, or `prepare`'s keys and
    /// values) and move to stepping.
    pub(crate) fn read_fsd(&mut self, out: &FsdOutputs, row0: usize, uncond: &UncondText) {
        let branches = self.branches();
        let (l, c) = (out.l, out.c);
        let nc = self.cond_pos.len();
        for (i, s) in self.samples.iter_mut().enumerate() {
            for branch in 0..branches {
                let row = row0 + i * branches + branch;
                let len = if branch == 0 { self.lc } else { uncond.len };
                let mem = &mut s.memory[branch];
                match out.memory {
                    StageMemory::Semantics { d_model: d } => {
                        let at = row * l * d;
                        copy_into(&mut mem.semantics, &out.semantics[at..at + len * d]);
                    }
                    StageMemory::KeysValues { width: w } => {
                        let at = row * c * w;
                        copy_into(&mut mem.frame_kv, &out.frame_kv[at..at + nc * w]);
                        let at = row * l * w;
                        copy_into(&mut mem.text_kv, &out.text_kv[at..at + len * w]);
                    }
                }
            }
        }
        if let Phase::Fsd(k) = self.phase {
            self.phase = Phase::Step(k);
        }
    }

    /// Write this job's denoiser rows at `row0` (the batch is already reset to zeros).
    pub(crate) fn write_denoise(&self, b: &mut DenoiseBatch, row0: usize, uncond: &UncondText) {
        let (g, c, l) = (b.g, b.c, b.l);
        let ng = self.targets.len();
        let nc = self.cond_pos.len();
        let mut row = row0;
        for s in &self.samples {
            let t = s
                .unipc
                .as_ref()
                .expect("sampler state set at stage start")
                .timestep(&self.schedule);
            for branch in 0..self.branches() {
                b.x[row * g * FEATURE_DIM..(row * g + ng) * FEATURE_DIM].copy_from_slice(&s.x);
                b.x_pos[row * g..row * g + ng].copy_from_slice(&self.targets);
                b.x_valid[row * g..row * g + ng].fill(true);
                b.t[row] = t;
                b.cond_kind[row * c..row * c + nc].copy_from_slice(&self.cond_kind);
                let len = if branch == 0 { self.lc } else { uncond.len };
                let mem = &s.memory[branch];
                match b.memory {
                    StageMemory::Semantics { d_model: d } => {
                        b.cond[row * c * FEATURE_DIM..(row * c + nc) * FEATURE_DIM]
                            .copy_from_slice(&s.cond);
                        b.cond_pos[row * c..row * c + nc].copy_from_slice(&self.cond_pos);
                        b.semantics[row * l * d..(row * l + len) * d]
                            .copy_from_slice(&mem.semantics);
                    }
                    StageMemory::KeysValues { width: w } => {
                        b.frame_kv[row * c * w..(row * c + nc) * w].copy_from_slice(&mem.frame_kv);
                        b.text_kv[row * l * w..(row * l + len) * w].copy_from_slice(&mem.text_kv);
                    }
                }
                b.text_valid[row * l..row * l + len].fill(true);
                row += 1;
            }
        }
    }

    /// Take this job's x0 rows (`[rows, g, 267]` of the call): CFG, one UniPC step per
    /// sample; at the stage's last step, the stage is done (events sent, next stage set
    /// up or the job finished).
    pub(crate) fn read_denoise(
        &mut self,
        out: &[f32],
        row0: usize,
        g: usize,
    ) -> Result<(), String> {
        let Phase::Step(k) = self.phase else {
            return Ok(());
        };
        let branches = self.branches();
        let n = self.targets.len() * FEATURE_DIM;
        let s_guid = self.req.guidance;
        self.x0.resize(n, 0.0);
        let mut done = false;
        for (i, s) in self.samples.iter_mut().enumerate() {
            let rc = (row0 + i * branches) * g * FEATURE_DIM;
            let c = &out[rc..rc + n];
            if branches == 2 {
                let ru = rc + g * FEATURE_DIM;
                let u = &out[ru..ru + n];
                for ((x, &cv), &uv) in self.x0.iter_mut().zip(c).zip(u) {
                    *x = uv + s_guid * (cv - uv);
                }
            } else {
                self.x0.copy_from_slice(c);
            }
            let st = s.unipc.as_mut().expect("sampler state set at stage start");
            st.step(&self.schedule, &self.x0, &mut s.x);
            done = st.is_done(&self.schedule);
        }
        if done {
            self.finish_stage(k)?;
        }
        Ok(())
    }

    /// The output stages on the frames of stages `<= k` of sample `si`'s motion so far
    /// (`k = n_stages`: the whole motion), at the sample's trust. The placement is the
    /// keyframes' transform; with none there is one stage, so frame 0 is known and fixes it.
    fn output_of(&self, si: usize, k: usize) -> Output {
        let final_x = &self.samples[si].final_x;
        let mut raw = final_x.to_vec();
        self.bundle.normalizer.denormalize(&mut raw);
        let sof = &self.part.stage_of_frame;
        let given: Vec<bool> = sof.iter().map(|&s| s == 0).collect();
        let known: Vec<bool> = sof.iter().map(|&s| s <= k).collect();
        output::output(
            &raw,
            &given,
            &known,
            &self.enc.canonical,
            output::Stages {
                foot_lock: self.req.foot_lock,
                trust: self.trust(si),
            },
            &self.bundle.manifest.keyframe.contact_height,
            None,
        )
    }

    /// Sample `si`'s self-check trust (1 when the request carries none).
    fn trust(&self, si: usize) -> f64 {
        self.req.trust.get(si).copied().unwrap_or(1.0)
    }

    fn finish_stage(&mut self, k: usize) -> Result<(), String> {
        let n_stages = self.part.n_stages();
        let frames = self.part.stages[k - 1].clone();
        let mut alive = true;
        for si in 0..self.samples.len() {
            let s = &mut self.samples[si];
            for (slot, &f) in frames.iter().enumerate() {
                s.final_x[f * FEATURE_DIM..(f + 1) * FEATURE_DIM]
                    .copy_from_slice(&s.x[slot * FEATURE_DIM..(slot + 1) * FEATURE_DIM]);
            }
            if let Some(t) = &mut self.trace {
                t.stage_x0[si].push(s.x.clone());
            }
            if !self.req.stage_events {
                // no event to make: the output stages run once, for the result
                if k == n_stages {
                    self.samples[si].output = Some(self.output_of(si, k));
                }
                continue;
            }
            let out = self.output_of(si, k);
            let joints = frames.iter().map(|&f| out.joints[f]).collect();
            if k == n_stages {
                self.samples[si].output = Some(out);
            }
            alive &= self.sink.send(JobEvent::Stage(StageUpdate {
                sample: si,
                stage: k,
                stages: n_stages,
                window: 1,
                windows: 1,
                frames: frames.clone(),
                joints,
            }));
        }
        let secs = self.stage_started.elapsed().as_secs_f64();
        METRICS
            .stage_seconds
            .with_label_values(&[&k.to_string()])
            .observe(secs);
        self.stage_ms.push(secs * 1e3);
        if !alive {
            if self.deadline.is_some_and(|d| Instant::now() >= d) {
                self.expire();
            } else {
                self.cancel();
            }
            return Ok(());
        }
        if k < n_stages {
            self.begin_stage(k + 1)
        } else {
            self.phase = Phase::Finish;
            Ok(())
        }
    }

    /// Build and send the result.
    pub(crate) fn finish(&mut self) {
        let n_stages = self.part.n_stages();
        let kept: Vec<Option<Output>> = self.samples.iter_mut().map(|s| s.output.take()).collect();
        let norm = &self.bundle.normalizer;
        let mut results = Vec::with_capacity(self.samples.len());
        for (si, (s, out)) in self.samples.iter().zip(kept).enumerate() {
            let mut raw = s.final_x.clone();
            norm.denormalize(&mut raw);
            // every frame given (no stage ran): the output stages still make the result
            let out = out.unwrap_or_else(|| self.output_of(si, n_stages));
            let joints = out.joints;
            let keyframes = self
                .req
                .keyframes
                .iter()
                .map(|kf| KeyframeReport {
                    frame: kf.frame,
                    max_joint_error: motion::max_joint_error(&joints[kf.frame], &kf.joints),
                })
                .collect();
            let features = self
                .req
                .want_features
                .then(|| raw.chunks_exact(FEATURE_DIM).map(<[f32]>::to_vec).collect());
            results.push(SampleResult {
                joints,
                rotations: self.req.want_rotations.then_some(out.rotations),
                offsets: self.req.want_rotations.then_some(out.offsets),
                stage_frames: self.part.stages.clone(),
                keyframes,
                features,
                trust: self.trust(si),
            });
        }
        if let Some(t) = &mut self.trace {
            t.features = self.samples.iter().map(|s| s.final_x.clone()).collect();
        }
        let now = Instant::now();
        let timings = Timings {
            queue_ms: self
                .admitted
                .map(|a| (a - self.submitted).as_secs_f64() * 1e3)
                .unwrap_or(0.0),
            text_ms: self.text_ms,
            stage_ms: self.stage_ms.clone(),
            total_ms: (now - self.submitted).as_secs_f64() * 1e3,
        };
        let result = GenerateResult {
            samples: results,
            seed: self.req.seed,
            model_id: self.bundle.model_id().to_string(),
            timings,
        };
        tracing::debug!(
            job = self.id,
            total_ms = result.timings.total_ms,
            "job done"
        );
        self.sink.send(JobEvent::Done(result));
        self.phase = Phase::Gone;
        self.end = Some(End::Done);
    }

    pub(crate) fn fail(&mut self, message: String) {
        tracing::warn!(job = self.id, %message, "job failed");
        self.sink.send(JobEvent::Failed(message));
        self.phase = Phase::Gone;
        self.end = Some(End::Failed);
    }

    pub(crate) fn cancel(&mut self) {
        METRICS.cancelled.inc();
        tracing::debug!(job = self.id, "job cancelled: receiver gone");
        self.phase = Phase::Gone;
        self.end = Some(End::Cancelled);
    }

    /// Its deadline passed: dropped without an event (the front end answers
    /// the deadline itself).
    pub(crate) fn expire(&mut self) {
        METRICS.expired.inc();
        tracing::debug!(job = self.id, "job dropped: deadline passed");
        self.phase = Phase::Gone;
        self.end = Some(End::Expired);
    }

    pub(crate) fn take_trace(&mut self) -> Option<Trace> {
        self.trace.take()
    }

    pub(crate) fn take_events(&mut self) -> Vec<JobEvent> {
        match &mut self.sink {
            Sink::Collect(v) => std::mem::take(v),
            Sink::Channel(_) => Vec::new(),
        }
    }
}
