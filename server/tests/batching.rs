//! The threaded engine under concurrent load, on the tiny bundle: a batched
//! job equals its solo run, batches really form, the batching knobs
//! (`max_batch`, `max_batch_frames`, `max_queue_delay`) do what they say,
//! admission is oldest first without starvation, deadlines drop jobs, an
//! abort drops everything, and the warmup runs a full batch. With several
//! workers: each job still equals its solo run bit for bit, concurrent jobs
//! spread over the workers, every worker warms up, and shutdown and abort
//! stop them all.

mod common;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use pmg_server::backend::{Backend, BackendConfig};
use pmg_server::bundle::Bundle;
use pmg_server::engine::{
    self, EngineConfig, EngineHandle, EngineStats, NoiseSource, SubmitError, SubmitOptions,
};
use pmg_server::metrics::METRICS;
use pmg_server::request::{GenerateRequest, GenerateResult, JobEvent, Keyframe, Pose};
use tokio::sync::mpsc::error::TryRecvError;
use tokio::sync::mpsc::Receiver;

fn poses() -> Vec<Pose> {
    common::golden_keyframes()
        .iter()
        .map(|k| {
            let mut pose = [[0.0f32; 3]; 22];
            for (j, xyz) in k["joints"].as_array().unwrap().iter().enumerate() {
                for (c, v) in xyz.as_array().unwrap().iter().enumerate() {
                    pose[j][c] = v.as_f64().unwrap() as f32;
                }
            }
            pose
        })
        .collect()
}

struct Spec {
    text: &'static str,
    frames: usize,
    keyframes: Vec<usize>,
    stages: usize,
    steps: usize,
    guidance: f32,
    seed: u64,
    samples: usize,
}

fn build(bundle: &Bundle, s: &Spec) -> GenerateRequest {
    let poses = poses();
    GenerateRequest {
        text: s.text.into(),
        token_ids: bundle.tokenize(s.text).unwrap(),
        frames: s.frames,
        keyframes: s
            .keyframes
            .iter()
            .enumerate()
            .map(|(i, &frame)| Keyframe {
                frame,
                joints: poses[i % poses.len()],
            })
            .collect(),
        stages: s.stages,
        steps: s.steps,
        guidance: s.guidance,
        seed: s.seed,
        samples: s.samples,
        want_features: false,
        want_rotations: false,
        foot_lock: true,
        stage_events: true,
        self_check: false,
        trust: Vec::new(),
    }
}

fn simple(bundle: &Bundle, frames: usize, steps: usize, seed: u64) -> GenerateRequest {
    build(
        bundle,
        &Spec {
            text: "a person walks forward",
            frames,
            keyframes: vec![],
            stages: 1,
            steps,
            guidance: 2.5,
            seed,
            samples: 1,
        },
    )
}

fn flat(r: &GenerateResult) -> Vec<f32> {
    r.samples
        .iter()
        .flat_map(|s| s.joints.iter().flatten().flatten().copied())
        .collect()
}

/// Joints and features, as bits (for comparisons that must be exact).
fn bits(r: &GenerateResult) -> Vec<u32> {
    let features = r
        .samples
        .iter()
        .flat_map(|s| s.features.iter().flatten().flatten().copied());
    flat(r)
        .into_iter()
        .chain(features)
        .map(f32::to_bits)
        .collect()
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn engine(config: EngineConfig) -> (Arc<Bundle>, EngineHandle) {
    let bundle = common::load_bundle();
    let handle = common::start_engine_with(bundle.clone(), config);
    (bundle, handle)
}

fn wait(rx: &mut Receiver<JobEvent>) -> GenerateResult {
    engine::wait_blocking(rx).expect("the job finishes")
}

/// Blocks until the job's first stage update (so it is running).
fn first_stage(rx: &mut Receiver<JobEvent>) {
    match rx.blocking_recv() {
        Some(JobEvent::Stage(_)) => {}
        other => panic!("expected a stage update, got {other:?}"),
    }
}

fn wait_until(secs: u64, what: &str, cond: impl Fn() -> bool) {
    let until = Instant::now() + Duration::from_secs(secs);
    while !cond() {
        assert!(Instant::now() < until, "not within {secs} s: {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// The engine's stats once it has no job left (a job's last event goes out
/// just before the engine counts it as gone).
fn settled(handle: &EngineHandle) -> EngineStats {
    wait_until(10, "the engine has no job left", || {
        let s = handle.stats();
        s.running == 0 && s.queued == 0
    });
    handle.stats()
}

/// Submits `n` small jobs (40 frames, 6 steps) at once, waits for them all
/// and returns the settled stats: how the engine grouped them.
fn run_small_jobs(bundle: &Bundle, handle: &EngineHandle, n: u64) -> EngineStats {
    let mut rxs: Vec<_> = (0..n)
        .map(|i| handle.submit(simple(bundle, 40, 6, i)).unwrap())
        .collect();
    for rx in &mut rxs {
        wait(rx);
    }
    settled(handle)
}

#[test]
fn batched_jobs_equal_their_solo_runs() {
    let (bundle, handle) = engine(EngineConfig::default());
    let specs = [
        Spec {
            text: "a person walks forward",
            frames: 40,
            keyframes: vec![],
            stages: 1,
            steps: 8,
            guidance: 2.5,
            seed: 11,
            samples: 1,
        },
        Spec {
            text: "someone jumps twice",
            frames: 60,
            keyframes: vec![10],
            stages: 3,
            steps: 6,
            guidance: 3.0,
            seed: 12,
            samples: 2,
        },
        Spec {
            text: "a person turns around",
            frames: 30,
            keyframes: vec![0, 29],
            stages: 2,
            steps: 4,
            guidance: 2.0,
            seed: 13,
            samples: 1,
        },
        Spec {
            // guidance 1: one row per sample, next to two-row jobs
            text: "a person runs in a circle and stops",
            frames: 196,
            keyframes: vec![0, 100],
            stages: 4,
            steps: 5,
            guidance: 1.0,
            seed: 14,
            samples: 1,
        },
        Spec {
            text: "waves",
            frames: 50,
            keyframes: vec![5, 25, 45],
            stages: 3,
            steps: 7,
            guidance: 4.0,
            seed: 15,
            samples: 3,
        },
    ];
    let reqs: Vec<GenerateRequest> = specs.iter().map(|s| build(&bundle, s)).collect();
    let batch_sum = METRICS.batch_size.get_sample_sum();
    let batch_count = METRICS.batch_size.get_sample_count();

    // The first job runs alone for a stage; the others join it mid-flight, at
    // different steps of its sampler, and leave as they finish.
    let mut first = handle.submit(reqs[0].clone()).unwrap();
    first_stage(&mut first);
    let mut rest: Vec<_> = reqs[1..]
        .iter()
        .map(|r| handle.submit(r.clone()).unwrap())
        .collect();
    let mut batched = vec![wait(&mut first)];
    batched.extend(rest.iter_mut().map(wait));

    let stats = settled(&handle);
    assert!(
        stats.batched_calls > 0 && stats.max_jobs_per_call > 1,
        "batches formed: {stats:?}"
    );
    assert_eq!(stats.finished, reqs.len() as u64, "{stats:?}");
    assert_eq!(stats.running, 0);
    let (sum, count) = (
        METRICS.batch_size.get_sample_sum() - batch_sum,
        METRICS.batch_size.get_sample_count() - batch_count,
    );
    assert!(
        sum > count as f64,
        "pmg_batch_size observed a call of more than one job ({sum} jobs over {count} calls)"
    );

    let mut backend = solo_backend(&bundle);
    let mut worst = 0.0f32;
    for (req, got) in reqs.iter().zip(&batched) {
        let solo =
            engine::run_single(&mut backend, &bundle, req, NoiseSource::Seeded(req.seed)).unwrap();
        assert_eq!(got.samples.len(), req.samples);
        let e = max_abs(&flat(&solo), &flat(got));
        worst = worst.max(e);
        assert!(e <= 1e-4, "{:?}: batched vs solo {e:e}", req.text);
        for s in &got.samples {
            assert_eq!(s.joints.len(), req.frames);
        }
    }
    println!("batched vs solo: max difference {worst:e}, {stats:?}");
}

#[test]
fn max_batch_caps_jobs_per_call() {
    let (bundle, handle) = engine(EngineConfig {
        max_batch: 2,
        ..EngineConfig::default()
    });
    let stats = run_small_jobs(&bundle, &handle, 5);
    assert_eq!(stats.max_jobs_per_call, 2, "{stats:?}");
    assert_eq!(stats.finished, 5);
}

#[test]
fn the_frame_budget_caps_each_call() {
    // A 40-frame job of one sample is 2 rows x 40 slots = 80 cells; a budget of
    // 200 takes two such jobs (160), not three (240).
    let (bundle, handle) = engine(EngineConfig {
        max_batch_frames: 200,
        ..EngineConfig::default()
    });
    let stats = run_small_jobs(&bundle, &handle, 6);
    assert_eq!(stats.max_jobs_per_call, 2, "{stats:?}");
    assert_eq!(stats.max_cells_per_call, 160, "{stats:?}");

    // A job over the budget by itself still runs, alone.
    let mut big = handle.submit(simple(&bundle, 196, 3, 9)).unwrap();
    let mut small = handle.submit(simple(&bundle, 40, 3, 10)).unwrap();
    wait(&mut big);
    wait(&mut small);
    let stats = settled(&handle);
    assert_eq!(stats.max_cells_per_call, 2 * 196, "{stats:?}");
    assert_eq!(stats.max_jobs_per_call, 2);
}

#[test]
fn a_long_job_is_not_overtaken_forever() {
    // Budget 400 cells: small jobs (80 cells) run five at a time, the big one
    // (392) only alone. A feeder keeps three small jobs of different lengths
    // outstanding at all times, so some small job is always running. Admission
    // that let small jobs pass a big one that does not fit would start small
    // jobs submitted after the big one before it (checked: with such a policy
    // this test fails, and the big job waits for seconds); oldest-first
    // admission starts none of them before it.
    let (bundle, handle) = engine(EngineConfig {
        max_batch_frames: 400,
        ..EngineConfig::default()
    });
    let stop = Arc::new(AtomicBool::new(false));
    // (submitted at, admitted at) of every small job that finished
    let smalls = Arc::new(std::sync::Mutex::new(Vec::<(Instant, Instant)>::new()));
    let feeder = {
        let (bundle, handle, stop, smalls) =
            (bundle.clone(), handle.clone(), stop.clone(), smalls.clone());
        std::thread::spawn(move || {
            let mut outstanding: Vec<(Instant, Receiver<JobEvent>)> = Vec::new();
            let mut seed = 100;
            while !stop.load(Ordering::SeqCst) {
                while outstanding.len() < 3 {
                    seed += 1;
                    // different lengths, so the small jobs never all end together
                    let steps = [7, 10, 13][seed as usize % 3];
                    let at = Instant::now();
                    let rx = handle.submit(simple(&bundle, 40, steps, seed)).unwrap();
                    outstanding.push((at, rx));
                }
                outstanding.retain_mut(|(at, rx)| loop {
                    match rx.try_recv() {
                        Ok(JobEvent::Stage(_)) => continue,
                        Ok(JobEvent::Done(r)) => {
                            let admitted = *at + Duration::from_secs_f64(r.timings.queue_ms / 1e3);
                            smalls.lock().unwrap().push((*at, admitted));
                            break false;
                        }
                        Ok(JobEvent::Failed(m)) => panic!("small job failed: {m}"),
                        Err(TryRecvError::Empty) => break true,
                        Err(TryRecvError::Disconnected) => panic!("small job dropped"),
                    }
                });
                std::thread::sleep(Duration::from_millis(1));
            }
        })
    };
    wait_until(10, "the feeder's jobs run", || handle.stats().finished >= 3);
    let big_submitted = Instant::now();
    let mut big = handle.submit(simple(&bundle, 196, 10, 1)).unwrap();
    // a small job the feeder submits while `submit` runs may be queued ahead of the big
    // one: only those submitted after it returned are surely behind it
    let big_queued = Instant::now();
    let until = big_submitted + Duration::from_secs(60);
    let done = loop {
        match big.try_recv() {
            Ok(JobEvent::Done(r)) => break r,
            Ok(JobEvent::Stage(_)) => continue,
            Ok(JobEvent::Failed(m)) => panic!("big job failed: {m}"),
            Err(TryRecvError::Disconnected) => panic!("big job dropped"),
            Err(TryRecvError::Empty) => {
                assert!(
                    Instant::now() < until,
                    "the big job never started while small jobs kept coming: {:?}",
                    handle.stats()
                );
                std::thread::sleep(Duration::from_millis(2));
            }
        }
    };
    let big_admitted = big_submitted + Duration::from_secs_f64(done.timings.queue_ms / 1e3);
    // let a few small jobs submitted after the big one finish too
    wait_until(30, "small jobs after the big one", || {
        smalls
            .lock()
            .unwrap()
            .iter()
            .filter(|(at, _)| *at > big_queued)
            .count()
            >= 3
    });
    stop.store(true, Ordering::SeqCst);
    feeder.join().unwrap();
    assert_eq!(done.samples[0].joints.len(), 196);
    let later: Vec<(Instant, Instant)> = smalls
        .lock()
        .unwrap()
        .iter()
        .copied()
        .filter(|(at, _)| *at > big_queued)
        .collect();
    for (at, admitted) in &later {
        assert!(
            *admitted > big_admitted,
            "a small job submitted {:?} after the big one was queued started {:?} before it",
            *at - big_queued,
            big_admitted - *admitted
        );
    }
    let stats = handle.stats();
    assert!(stats.max_cells_per_call <= 400, "{stats:?}");
    println!(
        "big job waited {:.1} ms; {} later small jobs all started after it; {stats:?}",
        done.timings.queue_ms,
        later.len()
    );
}

#[test]
fn the_queue_delay_lets_jobs_start_together() {
    // max_batch 2, delay 5 s: the first job waits for a second one, and both
    // start together once it arrives (the batch is full), long before 5 s.
    let (bundle, handle) = engine(EngineConfig {
        max_batch: 2,
        max_queue_delay: Duration::from_secs(5),
        ..EngineConfig::default()
    });
    let mut a = handle.submit(simple(&bundle, 40, 5, 1)).unwrap();
    std::thread::sleep(Duration::from_millis(150));
    assert_eq!(handle.running_jobs(), 0, "held back to fill the batch");
    let mut b = handle.submit(simple(&bundle, 40, 5, 2)).unwrap();
    let (ra, rb) = (wait(&mut a), wait(&mut b));
    assert!(
        ra.timings.queue_ms >= 140.0 && ra.timings.queue_ms < 4000.0,
        "queue_ms {}",
        ra.timings.queue_ms
    );
    assert!(rb.timings.queue_ms < 1000.0);
    let stats = handle.stats();
    assert_eq!(
        stats.batched_calls, stats.denoise_calls,
        "every call stepped both jobs: {stats:?}"
    );

    // A batch that never fills starts when its oldest job has waited the delay.
    let (bundle, handle) = engine(EngineConfig {
        max_batch: 4,
        max_queue_delay: Duration::from_millis(300),
        ..EngineConfig::default()
    });
    let r = wait(&mut handle.submit(simple(&bundle, 40, 3, 3)).unwrap());
    assert!(
        r.timings.queue_ms >= 290.0 && r.timings.queue_ms < 3000.0,
        "queue_ms {}",
        r.timings.queue_ms
    );

    // The default (0) starts a job at once.
    let (bundle, handle) = engine(EngineConfig::default());
    let r = wait(&mut handle.submit(simple(&bundle, 40, 3, 4)).unwrap());
    assert!(
        r.timings.queue_ms < 250.0,
        "queue_ms {}",
        r.timings.queue_ms
    );
}

fn long(bundle: &Bundle) -> GenerateRequest {
    build(
        bundle,
        &Spec {
            text: "a person walks forward",
            frames: 196,
            keyframes: vec![0, 195],
            stages: 8,
            steps: 50,
            guidance: 2.5,
            seed: 7,
            samples: 8,
        },
    )
}

#[test]
fn deadlines_drop_running_and_queued_jobs() {
    let (bundle, handle) = engine(EngineConfig {
        max_batch: 1,
        ..EngineConfig::default()
    });
    let expired = METRICS.expired.get();
    let soon = |ms| SubmitOptions {
        deadline: Some(Instant::now() + Duration::from_millis(ms)),
        ..SubmitOptions::default()
    };
    // running: dropped at the first step after its deadline
    let mut running = handle
        .submit_with_options(long(&bundle), soon(300))
        .unwrap();
    // queued behind it (max_batch 1): dropped without ever starting
    let mut queued = handle
        .submit_with_options(long(&bundle), soon(200))
        .unwrap();
    let t0 = Instant::now();
    for rx in [&mut running, &mut queued] {
        loop {
            match rx.blocking_recv() {
                Some(JobEvent::Stage(_)) => continue,
                None => break,
                Some(other) => panic!("expected the channel to close, got {other:?}"),
            }
        }
    }
    assert!(t0.elapsed() < Duration::from_secs(5), "{:?}", t0.elapsed());
    wait_until(5, "both jobs gone", || {
        let s = handle.stats();
        s.running == 0 && s.queued == 0
    });
    let stats = handle.stats();
    assert_eq!(stats.expired, 2, "{stats:?}");
    assert_eq!(stats.admitted, 1, "the queued job never started: {stats:?}");
    assert!(METRICS.expired.get() >= expired + 2);

    // the engine goes on serving
    wait(&mut handle.submit(simple(&bundle, 40, 3, 1)).unwrap());
}

/// A job without stage events (the self-check's hidden jobs) sends only its result,
/// and that result is the one the job with stage events gives, bit for bit.
#[test]
fn a_job_without_stage_events_sends_only_its_result() {
    let (bundle, handle) = engine(EngineConfig::default());
    let req = build(
        &bundle,
        &Spec {
            text: "a person walks forward",
            frames: 60,
            keyframes: vec![0, 25, 59],
            stages: 3,
            steps: 4,
            guidance: 2.5,
            seed: 11,
            samples: 2,
        },
    );
    let events = |req: GenerateRequest| {
        let mut rx = handle.submit(req).unwrap();
        let mut stages = 0;
        loop {
            match rx.blocking_recv() {
                Some(JobEvent::Stage(_)) => stages += 1,
                Some(JobEvent::Done(result)) => return (stages, result),
                other => panic!("expected a stage update or the result, got {other:?}"),
            }
        }
    };
    let (with, full) = events(req.clone());
    let (without, quiet) = events(GenerateRequest {
        stage_events: false,
        ..req
    });
    assert_eq!((with, without), (6, 0), "3 stages x 2 samples, then none");
    assert_eq!(bits(&full), bits(&quiet));
    assert_eq!(full.samples[0].stage_frames, quiet.samples[0].stage_frames);
}

#[test]
fn a_dropped_receiver_cancels_its_job() {
    let (bundle, handle) = engine(EngineConfig::default());
    let cancelled = METRICS.cancelled.get();
    let mut rx = handle.submit(long(&bundle)).unwrap();
    first_stage(&mut rx);
    assert_eq!(handle.running_jobs(), 1);
    drop(rx);
    wait_until(5, "the job is dropped", || handle.running_jobs() == 0);
    let stats = handle.stats();
    assert_eq!((stats.cancelled, stats.finished), (1, 0), "{stats:?}");
    assert!(METRICS.cancelled.get() > cancelled);
}

#[test]
fn abort_drops_queued_and_running_jobs() {
    let (bundle, handle) = engine(EngineConfig {
        max_batch: 1,
        ..EngineConfig::default()
    });
    let mut running = handle.submit(long(&bundle)).unwrap();
    let mut queued = handle.submit(long(&bundle)).unwrap();
    first_stage(&mut running);
    handle.abort();
    assert_eq!(
        handle.submit(simple(&bundle, 40, 2, 1)).unwrap_err(),
        SubmitError::ShuttingDown
    );
    for rx in [&mut running, &mut queued] {
        while let Some(ev) = rx.blocking_recv() {
            assert!(matches!(ev, JobEvent::Stage(_)), "no answer after an abort");
        }
    }
    handle.join();
    assert!(handle.is_finished());
    let stats = handle.stats();
    assert_eq!((stats.running, stats.queued, stats.finished), (0, 0, 0));
}

#[test]
fn warmup_runs_one_full_batch() {
    let (bundle, handle) = engine(EngineConfig {
        max_batch: 4,
        queue_capacity: 1, // the warmup is not refused by a small queue
        ..EngineConfig::default()
    });
    let report = handle.warmup().expect("warmup");
    assert_eq!(report.jobs, 4);
    assert_eq!(
        report.frames,
        120.clamp(bundle.manifest.motion.min_frames, 196)
    );
    let stats = handle.stats();
    assert_eq!(stats.max_jobs_per_call, 4, "{stats:?}");
    assert_eq!(report.rows, 8, "4 jobs x (cond, uncond)");
    assert_eq!((stats.finished, stats.running, stats.queued), (4, 0, 0));
    assert!(METRICS.warmup_seconds.get() > 0.0);
}

fn solo_backend(bundle: &Bundle) -> Backend {
    Backend::load(
        bundle,
        &BackendConfig {
            ort_dylib: Some(common::ort_dylib()),
            intra_threads: 1,
            ..BackendConfig::default()
        },
    )
    .unwrap()
}

#[test]
fn two_workers_give_each_job_its_solo_result_bit_for_bit() {
    let (bundle, handle) = engine(EngineConfig {
        workers: 2,
        ..EngineConfig::default()
    });
    let specs = [
        ("a person walks forward", 40, vec![], 1, 8, 2.5, 21, 1),
        ("someone jumps twice", 60, vec![10], 3, 6, 3.0, 22, 2),
        ("a person turns around", 30, vec![0, 29], 2, 4, 2.0, 23, 1),
        (
            "a person runs in a circle and stops",
            196,
            vec![0, 100],
            4,
            5,
            1.0,
            24,
            1,
        ),
        ("waves", 50, vec![5, 25, 45], 3, 7, 4.0, 25, 3),
        ("a person sits down", 120, vec![], 2, 6, 2.5, 26, 1),
        ("kicks with the left leg", 80, vec![79], 1, 9, 3.5, 27, 2),
    ];
    let reqs: Vec<GenerateRequest> = specs
        .into_iter()
        .map(
            |(text, frames, keyframes, stages, steps, guidance, seed, samples)| {
                let mut r = build(
                    &bundle,
                    &Spec {
                        text,
                        frames,
                        keyframes,
                        stages,
                        steps,
                        guidance,
                        seed,
                        samples,
                    },
                );
                r.want_features = true;
                r
            },
        )
        .collect();
    // Two start alone (one per worker); the rest join them mid-flight, so each
    // worker batches a different, changing set of jobs.
    let mut rxs: Vec<_> = reqs[..2]
        .iter()
        .map(|r| handle.submit(r.clone()).unwrap())
        .collect();
    for rx in &mut rxs {
        first_stage(rx);
    }
    rxs.extend(reqs[2..].iter().map(|r| handle.submit(r.clone()).unwrap()));
    let got: Vec<GenerateResult> = rxs.iter_mut().map(wait).collect();
    let stats = settled(&handle);
    assert_eq!(stats.finished, reqs.len() as u64, "{stats:?}");
    assert_eq!(
        stats.max_busy_workers, 2,
        "both workers ran jobs: {stats:?}"
    );
    assert!(stats.batched_calls > 0, "batches formed: {stats:?}");

    let mut backend = solo_backend(&bundle);
    for (req, got) in reqs.iter().zip(&got) {
        let solo =
            engine::run_single(&mut backend, &bundle, req, NoiseSource::Seeded(req.seed)).unwrap();
        assert_eq!(got.samples.len(), req.samples);
        assert!(got.samples[0].features.is_some());
        assert!(
            bits(&solo) == bits(got),
            "{:?}: on two workers vs solo, max difference {:e}",
            req.text,
            max_abs(&flat(&solo), &flat(got))
        );
    }
    println!("two workers: every job equals its solo run bit for bit; {stats:?}");
}

#[test]
fn concurrent_jobs_spread_over_the_workers() {
    // Two jobs on two workers run one each (on two cores), not batched on one:
    // whichever worker takes the first leaves the second to the idle one.
    let (bundle, handle) = engine(EngineConfig {
        workers: 2,
        ..EngineConfig::default()
    });
    let two_stages = |seed| GenerateRequest {
        stages: 2,
        ..simple(&bundle, 120, 30, seed)
    };
    let mut a = handle.submit(two_stages(1)).unwrap();
    let mut b = handle.submit(two_stages(2)).unwrap();
    wait(&mut a);
    wait(&mut b);
    let stats = settled(&handle);
    assert_eq!(stats.max_busy_workers, 2, "{stats:?}");
    assert_eq!(stats.max_jobs_per_call, 1, "never batched: {stats:?}");
    assert_eq!(stats.finished, 2);
}

#[test]
fn every_worker_warms_up_on_a_full_batch() {
    let (bundle, handle) = engine(EngineConfig {
        workers: 2,
        max_batch: 3,
        queue_capacity: 1,
        ..EngineConfig::default()
    });
    let report = handle.warmup().expect("warmup");
    assert_eq!((report.jobs, report.workers), (3, 2));
    let stats = settled(&handle);
    assert_eq!(stats.max_jobs_per_call, 3, "{stats:?}");
    assert_eq!(stats.finished, 6, "{stats:?}");
    // ... and then serve
    wait(&mut handle.submit(simple(&bundle, 40, 3, 1)).unwrap());
    assert_eq!(settled(&handle).finished, 7);
}

#[test]
fn shutdown_and_abort_stop_every_worker() {
    // shutdown: what was accepted still finishes, on both workers
    let (bundle, handle) = engine(EngineConfig {
        workers: 2,
        max_batch: 1,
        ..EngineConfig::default()
    });
    let mut rxs: Vec<_> = (0..3)
        .map(|i| handle.submit(simple(&bundle, 40, 6, i)).unwrap())
        .collect();
    handle.shutdown();
    assert_eq!(
        handle.submit(simple(&bundle, 40, 2, 9)).unwrap_err(),
        SubmitError::ShuttingDown
    );
    for rx in &mut rxs {
        wait(rx);
    }
    handle.join();
    assert!(handle.is_finished());
    assert_eq!(handle.stats().finished, 3);

    // abort: two running (one per worker), one queued; all dropped
    let (bundle, handle) = engine(EngineConfig {
        workers: 2,
        max_batch: 1,
        ..EngineConfig::default()
    });
    let mut running: Vec<_> = (0..2)
        .map(|_| handle.submit(long(&bundle)).unwrap())
        .collect();
    let mut queued = handle.submit(long(&bundle)).unwrap();
    for rx in &mut running {
        first_stage(rx);
    }
    assert_eq!((handle.running_jobs(), handle.queue_depth()), (2, 1));
    handle.abort();
    for rx in running.iter_mut().chain([&mut queued]) {
        while let Some(ev) = rx.blocking_recv() {
            assert!(matches!(ev, JobEvent::Stage(_)), "no answer after an abort");
        }
    }
    handle.join();
    assert!(handle.is_finished());
    let stats = handle.stats();
    assert_eq!((stats.running, stats.queued, stats.finished), (0, 0, 0));
}
