//! The engine tick: one padded call per graph for every job that needs it.
//!
//! Each tick runs, in order, the text encoder for new jobs, the FSD for jobs starting
//! a stage (followed, with the bundle's stage graphs, by `prepare` on the same rows: the
//! keys and values every step of the stage reuses), and the denoiser (or `step`) for
//! every stepping job, so a job can join between any two steps and leave as soon as it
//! is done (continuous batching). Padding is exact:
//! padded text tokens are masked (`text_valid`), padded cond slots have kind 0 and
//! padded targets `x_valid = false`, so a row's numbers do not depend on its
//! neighbours. A failed call fails only the jobs that were in it.

use std::collections::HashMap;
use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;
use std::time::Instant;

use crate::backend::{Backend, DenoiseBatch, FsdBatch, StageMemory};
use crate::bundle::Bundle;
use crate::metrics::METRICS;
use crate::unipc;

use super::job::{End, Footprint, FsdOutputs, Job, Phase, UncondText};
use super::Counters;

pub(crate) struct Batcher {
    bundle: Arc<Bundle>,
    pub jobs: Vec<Job>,
    uncond: Option<UncondText>,
    schedules: HashMap<usize, Arc<unipc::Schedule>>,
    unipc_cfg: unipc::Config,
    fsd_in: FsdBatch,
    fsd_out: Vec<f32>,
    /// `prepare`'s outputs, with the stage graphs.
    frame_kv: Vec<f32>,
    text_kv: Vec<f32>,
    den_in: DenoiseBatch,
    den_out: Vec<f32>,
    /// Jobs finished or gone in the last tick (kept when `keep_done`, for run_single).
    pub done: Vec<Job>,
    keep_done: bool,
    stats: Arc<Counters>,
}

impl Batcher {
    pub(crate) fn new(bundle: Arc<Bundle>, keep_done: bool, stats: Arc<Counters>) -> Batcher {
        let unipc_cfg = bundle.manifest.unipc_config();
        Batcher {
            bundle,
            jobs: Vec::new(),
            uncond: None,
            schedules: HashMap::new(),
            unipc_cfg,
            fsd_in: FsdBatch::default(),
            fsd_out: Vec::new(),
            frame_kv: Vec::new(),
            text_kv: Vec::new(),
            den_in: DenoiseBatch::default(),
            den_out: Vec::new(),
            done: Vec::new(),
            keep_done,
            stats,
        }
    }

    /// The shared UniPC schedule for a step count.
    pub(crate) fn schedule(&mut self, steps: usize) -> Result<Arc<unipc::Schedule>, String> {
        if let Some(s) = self.schedules.get(&steps) {
            return Ok(s.clone());
        }
        let s = Arc::new(unipc::Schedule::new(&self.unipc_cfg, steps).map_err(|e| e.to_string())?);
        self.schedules.insert(steps, s.clone());
        Ok(s)
    }

    /// Encode the empty text once (the unconditional branch of every job).
    pub(crate) fn ensure_uncond(&mut self, backend: &mut Backend) -> Result<(), String> {
        if self.uncond.is_some() {
            return Ok(());
        }
        let ids = self
            .bundle
            .tokenize("")
            .map_err(|e| format!("the empty text: {e}"))?;
        let t0 = Instant::now();
        let (feats, l) = backend.encode_text(&[&ids]).map_err(|e| e.to_string())?;
        METRICS
            .text_encode_seconds
            .observe(t0.elapsed().as_secs_f64());
        debug_assert_eq!(l, ids.len());
        self.uncond = Some(UncondText {
            len: ids.len(),
            feats,
        });
        Ok(())
    }

    pub(crate) fn push(&mut self, mut job: Job) {
        job.mark_admitted(Instant::now());
        METRICS.engine_jobs.inc();
        self.stats.admitted.fetch_add(1, Relaxed);
        self.stats.running.fetch_add(1, Relaxed);
        self.jobs.push(job);
    }

    pub(crate) fn is_idle(&self) -> bool {
        self.jobs.is_empty()
    }

    /// What the running jobs cost in a denoiser call (for admission).
    pub(crate) fn footprints(&self) -> Vec<Footprint> {
        self.jobs
            .iter()
            .filter(|j| j.phase != Phase::Gone)
            .map(Job::footprint)
            .collect()
    }

    /// Count a job that left the engine.
    fn left(&mut self, job: &Job) {
        METRICS.engine_jobs.dec();
        self.stats.running.fetch_sub(1, Relaxed);
        self.stats.record_end(job.end);
    }

    /// One tick. Returns the number of denoiser rows run.
    pub(crate) fn tick(&mut self, backend: &mut Backend) -> usize {
        // jobs whose client left or whose deadline passed go before any work
        // is spent on them
        let now = Instant::now();
        for j in &mut self.jobs {
            j.drop_if_left(now);
        }
        if self
            .jobs
            .iter()
            .any(|j| matches!(j.phase, Phase::Text | Phase::Fsd(_) | Phase::Step(_)))
        {
            if let Err(e) = self.ensure_uncond(backend) {
                for j in &mut self.jobs {
                    if matches!(j.phase, Phase::Text | Phase::Fsd(_) | Phase::Step(_)) {
                        j.fail(format!("text encoder: {e}"));
                    }
                }
            }
        }
        self.text_phase(backend);
        self.fsd_phase(backend);
        let rows = self.denoise_phase(backend);
        for j in &mut self.jobs {
            if j.phase == Phase::Finish {
                j.finish();
            }
        }
        let (gone, keep): (Vec<Job>, Vec<Job>) =
            self.jobs.drain(..).partition(|j| j.phase == Phase::Gone);
        self.jobs = keep;
        for j in &gone {
            self.left(j);
        }
        if self.keep_done {
            self.done.extend(gone);
        }
        rows
    }

    fn text_phase(&mut self, backend: &mut Backend) {
        let idx: Vec<usize> = (0..self.jobs.len())
            .filter(|&i| self.jobs[i].phase == Phase::Text)
            .collect();
        if idx.is_empty() {
            return;
        }
        let rows: Vec<&[i64]> = idx.iter().map(|&i| self.jobs[i].token_ids()).collect();
        let t0 = Instant::now();
        let res = backend.encode_text(&rows);
        let secs = t0.elapsed().as_secs_f64();
        METRICS.text_encode_seconds.observe(secs);
        let dt = backend.dims().text_dim;
        match res {
            Ok((feats, l)) => {
                for (r, &i) in idx.iter().enumerate() {
                    let j = &mut self.jobs[i];
                    let lc = j.token_ids().len();
                    let row = &feats[r * l * dt..r * l * dt + lc * dt];
                    if let Err(e) = j.set_text(row, secs * 1e3) {
                        j.fail(e);
                    }
                }
            }
            Err(e) => {
                for &i in &idx {
                    self.jobs[i].fail(e.to_string());
                }
            }
        }
    }

    fn fsd_phase(&mut self, backend: &mut Backend) {
        let Some(uncond) = &self.uncond else { return };
        let idx: Vec<usize> = (0..self.jobs.len())
            .filter(|&i| matches!(self.jobs[i].phase, Phase::Fsd(_)))
            .collect();
        if idx.is_empty() {
            return;
        }
        let b: usize = idx.iter().map(|&i| self.jobs[i].rows()).sum();
        let l = idx
            .iter()
            .map(|&i| self.jobs[i].max_text_len(uncond))
            .max()
            .unwrap_or(1);
        let c = idx
            .iter()
            .map(|&i| self.jobs[i].cond_slots())
            .max()
            .unwrap_or(1);
        let dims = backend.dims();
        self.fsd_in.reset(b, l, c, dims.text_dim);
        let mut row = 0;
        let mut offsets = Vec::with_capacity(idx.len());
        for &i in &idx {
            offsets.push(row);
            self.jobs[i].write_fsd(&mut self.fsd_in, row, uncond, dims.text_dim);
            row += self.jobs[i].rows();
        }
        let _span = tracing::debug_span!("fsd", jobs = idx.len(), rows = b).entered();
        let t0 = Instant::now();
        let memory = backend.stage_memory();
        let mut res = backend.fsd(&self.fsd_in, &mut self.fsd_out);
        if res.is_ok() && matches!(memory, StageMemory::KeysValues { .. }) {
            // the stage's keys and values, from the same rows, once for all its steps
            res = backend.prepare(
                &self.fsd_in,
                &self.fsd_out,
                &mut self.frame_kv,
                &mut self.text_kv,
            );
        }
        METRICS.fsd_seconds.observe(t0.elapsed().as_secs_f64());
        match res {
            Ok(()) => {
                let out = FsdOutputs {
                    l,
                    c,
                    memory,
                    semantics: &self.fsd_out,
                    frame_kv: &self.frame_kv,
                    text_kv: &self.text_kv,
                };
                for (&i, &r0) in idx.iter().zip(&offsets) {
                    self.jobs[i].read_fsd(&out, r0, uncond);
                }
            }
            Err(e) => {
                for &i in &idx {
                    self.jobs[i].fail(e.to_string());
                }
            }
        }
    }

    fn denoise_phase(&mut self, backend: &mut Backend) -> usize {
        let Some(uncond) = &self.uncond else { return 0 };
        let idx: Vec<usize> = (0..self.jobs.len())
            .filter(|&i| matches!(self.jobs[i].phase, Phase::Step(_)))
            .collect();
        if idx.is_empty() {
            return 0;
        }
        let b: usize = idx.iter().map(|&i| self.jobs[i].rows()).sum();
        let g = idx
            .iter()
            .map(|&i| self.jobs[i].target_slots())
            .max()
            .unwrap_or(1);
        let c = idx
            .iter()
            .map(|&i| self.jobs[i].cond_slots())
            .max()
            .unwrap_or(1);
        let l = idx
            .iter()
            .map(|&i| self.jobs[i].max_text_len(uncond))
            .max()
            .unwrap_or(1);
        self.den_in.reset(b, g, c, l, backend.stage_memory());
        let mut row = 0;
        let mut offsets = Vec::with_capacity(idx.len());
        for &i in &idx {
            offsets.push(row);
            self.jobs[i].write_denoise(&mut self.den_in, row, uncond);
            row += self.jobs[i].rows();
        }
        let _span = tracing::debug_span!("denoise", jobs = idx.len(), rows = b, g, c, l).entered();
        let t0 = Instant::now();
        let res = backend.denoise(&self.den_in, &mut self.den_out);
        METRICS.step_seconds.observe(t0.elapsed().as_secs_f64());
        METRICS.batch_size.observe(idx.len() as f64);
        self.stats.record_call(idx.len(), b, b * g);
        match res {
            Ok(()) => {
                for (&i, &r0) in idx.iter().zip(&offsets) {
                    if let Err(e) = self.jobs[i].read_denoise(&self.den_out, r0, g) {
                        self.jobs[i].fail(e);
                    }
                }
            }
            Err(e) => {
                for &i in &idx {
                    self.jobs[i].fail(e.to_string());
                }
            }
        }
        b
    }

    /// Fail every job still here (after a panic in a tick).
    pub(crate) fn fail_all(&mut self, message: &str) {
        let mut jobs = std::mem::take(&mut self.jobs);
        for j in &mut jobs {
            if j.phase != Phase::Gone {
                j.fail(message.to_string());
            }
            self.left(j);
        }
    }

    /// Drop every job without an answer: their receivers see the channel close
    /// (the front ends report the shutdown).
    pub(crate) fn abort_all(&mut self) {
        let mut jobs = std::mem::take(&mut self.jobs);
        for j in &mut jobs {
            if j.phase != Phase::Gone {
                j.phase = Phase::Gone;
                j.end = Some(End::Failed);
            }
            self.left(j);
        }
    }
}
