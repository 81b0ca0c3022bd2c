//! The Rust engine vs the Python reference sampler on the tiny bundle's golden cases
//! (models/bundles/tiny/golden, docs/contract.md sections 5 and 7): the output stages
//! on their own (the golden features to joints with and without the foot lock,
//! rotations, each stage event's joints) and the whole engine with the golden noise;
//! plus the engine's own invariants: a batched job equals its solo run, a seed means
//! one motion, samples use seed + j, keyframes come back where they were given,
//! cancellation and backpressure.
//!
//! ONNX Runtime is found through `ORT_DYLIB_PATH` (the PyPI wheel's
//! `onnxruntime/capi/libonnxruntime.so.*`), else the repository's
//! `models/.venv`. A missing bundle, fixture or library fails the tests.

use std::path::PathBuf;
use std::sync::Arc;

use ndarray::{Array2, ArrayD};
use ndarray_npy::read_npy;
use pmg_server::backend::{Backend, BackendConfig, StageMemory};
use pmg_server::bundle::{Bundle, LoadOptions};
use pmg_server::engine::{self, Engine, EngineConfig, NoiseSource, SubmitError};
use pmg_server::motion;
use pmg_server::output::{self, Stages};
use pmg_server::partition::Partition;
use pmg_server::request::Rotations;
use pmg_server::request::{GenerateRequest, JobEvent, Keyframe, Pose};
use pmg_server::selfcheck;
use serde_json::Value;

mod common;
use common::{ort_dylib, repo};

fn bundle_dir() -> PathBuf {
    let d = repo().join("models/bundles/tiny");
    assert!(
        d.join("manifest.json").is_file(),
        "the tiny bundle is missing at {} (build it with the models/ package's pmg-tiny-bundle)",
        d.display()
    );
    d
}

fn load() -> (Arc<Bundle>, Backend) {
    let dylib = ort_dylib();
    let bundle = Bundle::load_with(
        &bundle_dir(),
        &LoadOptions {
            ort_dylib: Some(dylib.clone()),
            ..LoadOptions::default()
        },
    )
    .expect("tiny bundle loads");
    let backend = Backend::load(
        &bundle,
        &BackendConfig {
            ort_dylib: Some(dylib),
            intra_threads: 1,
            int8: false,
            ..BackendConfig::default()
        },
    )
    .expect("sessions open");
    (Arc::new(bundle), backend)
}

struct Case {
    name: String,
    text: String,
    frames: usize,
    stages: usize,
    steps: usize,
    guidance: f32,
    keyframes: Vec<Keyframe>,
    files: Value,
}

fn cases() -> Vec<Case> {
    let p = bundle_dir().join("golden/cases.json");
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&p).expect("golden/cases.json"))
        .expect("JSON");
    let cases: Vec<Case> = v["cases"]
        .as_array()
        .expect("cases")
        .iter()
        .map(|c| Case {
            name: c["name"].as_str().unwrap().to_string(),
            text: c["text"].as_str().unwrap().to_string(),
            frames: c["frames"].as_u64().unwrap() as usize,
            stages: c["stages"].as_u64().unwrap() as usize,
            steps: c["steps"].as_u64().unwrap() as usize,
            guidance: c["guidance"].as_f64().unwrap() as f32,
            keyframes: c["keyframes"]
                .as_array()
                .unwrap()
                .iter()
                .map(|k| {
                    let mut joints: Pose = [[0.0; 3]; 22];
                    for (j, row) in k["joints"].as_array().unwrap().iter().enumerate() {
                        for (i, x) in row.as_array().unwrap().iter().enumerate() {
                            joints[j][i] = x.as_f64().unwrap() as f32;
                        }
                    }
                    Keyframe {
                        frame: k["frame"].as_u64().unwrap() as usize,
                        joints,
                    }
                })
                .collect(),
            files: c["files"].clone(),
        })
        .collect();
    assert_eq!(
        cases.len(),
        6,
        "contract section 5: 0, 1 and 3 given frames, each with K = 1 and K = 3"
    );
    cases
}

fn golden_f32(name: &str) -> ArrayD<f32> {
    read_npy(bundle_dir().join("golden").join(name))
        .unwrap_or_else(|e| panic!("golden/{name}: {e}"))
}

fn golden_i64(name: &str) -> ArrayD<i64> {
    read_npy(bundle_dir().join("golden").join(name))
        .unwrap_or_else(|e| panic!("golden/{name}: {e}"))
}

fn max_abs(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len(), "lengths differ");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() as f64)
        .fold(0.0, f64::max)
}

fn request(bundle: &Bundle, c: &Case) -> GenerateRequest {
    GenerateRequest {
        text: c.text.clone(),
        token_ids: bundle.tokenize(&c.text).expect("golden text tokenizes"),
        frames: c.frames,
        keyframes: c.keyframes.clone(),
        stages: c.stages,
        steps: c.steps,
        guidance: c.guidance,
        seed: 0,
        samples: 1,
        want_features: true,
        want_rotations: false,
        foot_lock: true,
        stage_events: true,
        self_check: false,
        trust: Vec::new(),
    }
}

fn given_noise(c: &Case) -> NoiseSource {
    let arrays = c.files["noise"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| {
            golden_f32(f.as_str().unwrap())
                .into_dimensionality::<ndarray::Ix2>()
                .expect("noise is [G_k, 267]")
        })
        .collect::<Vec<Array2<f32>>>();
    NoiseSource::Given(arrays)
}

fn flat_joints(j: &[Pose]) -> Vec<f32> {
    j.iter().flat_map(|p| p.iter().flatten().copied()).collect()
}

fn flat_rotations(r: &[Rotations]) -> Vec<f32> {
    r.iter().flat_map(|p| p.iter().flatten().copied()).collect()
}

/// Where the output stages of a case differ from the reference's, at most.
#[derive(Debug, Default, Clone, Copy)]
struct OutputErrors {
    joints: f64,
    unlocked: f64,
    rotations: f64,
    stage_joints: f64,
}

impl OutputErrors {
    fn max(self, o: OutputErrors) -> OutputErrors {
        OutputErrors {
            joints: self.joints.max(o.joints),
            unlocked: self.unlocked.max(o.unlocked),
            rotations: self.rotations.max(o.rotations),
            stage_joints: self.stage_joints.max(o.stage_joints),
        }
    }

    fn assert_within(&self, tol: f64, what: &str) {
        for (name, e) in [
            ("joints", self.joints),
            ("joints_unlocked", self.unlocked),
            ("rotations", self.rotations),
            ("stage_joints", self.stage_joints),
        ] {
            assert!(e <= tol, "{what}: {name} off by {e:e} (> {tol:e})");
        }
    }
}

fn golden_stage_of_frame(c: &Case) -> Vec<usize> {
    golden_i64(c.files["stage_of_frame"].as_str().unwrap())
        .iter()
        .map(|&s| s as usize)
        .collect()
}

/// `stage_joints[k - 1]`: the golden joints stage k's event carries, `[G_k * 66]`.
fn golden_stage_joints(c: &Case) -> Vec<Vec<f32>> {
    c.files["stage_joints"]
        .as_array()
        .expect("stage_joints files")
        .iter()
        .map(|f| golden_f32(f.as_str().unwrap()).as_slice().unwrap().to_vec())
        .collect()
}

/// The output stages on a case's golden (normalized) final features against the
/// reference's joints, unlocked joints, rotations and stage joints.
fn output_errors(bundle: &Bundle, c: &Case) -> OutputErrors {
    let f = |k: &str| c.files[k].as_str().unwrap().to_string();
    let mut raw = golden_f32(&f("features")).as_slice().unwrap().to_vec();
    bundle.normalizer.denormalize(&mut raw);
    let sof = golden_stage_of_frame(c);
    let given: Vec<bool> = sof.iter().map(|&s| s == 0).collect();
    let all = vec![true; sof.len()];
    let enc = motion::encode_keyframes(
        &c.keyframes,
        c.frames,
        &bundle.normalizer,
        &bundle.manifest.keyframe.contact_height,
    );
    let t = &enc.canonical;
    let h = &bundle.manifest.keyframe.contact_height;
    let locked = output::output(&raw, &given, &all, t, Stages::as_is(true), h, None);
    let unlocked = output::output(&raw, &given, &all, t, Stages::as_is(false), h, None);
    let mut e = OutputErrors {
        joints: max_abs(
            &flat_joints(&locked.joints),
            golden_f32(&f("joints")).as_slice().unwrap(),
        ),
        unlocked: max_abs(
            &flat_joints(&unlocked.joints),
            golden_f32(&f("joints_unlocked")).as_slice().unwrap(),
        ),
        rotations: max_abs(
            &flat_rotations(&locked.rotations),
            golden_f32(&f("rotations")).as_slice().unwrap(),
        ),
        stage_joints: 0.0,
    };
    for (k, want) in golden_stage_joints(c).iter().enumerate() {
        let known: Vec<bool> = sof.iter().map(|&s| s <= k + 1).collect();
        let out = output::output(
            &raw,
            &given,
            &known,
            t,
            Stages::as_is(true),
            h,
            Some(locked.placement),
        );
        let frames: Vec<Pose> = (0..sof.len())
            .filter(|&fr| sof[fr] == k + 1)
            .map(|fr| out.joints[fr])
            .collect();
        e.stage_joints = e.stage_joints.max(max_abs(&flat_joints(&frames), want));
    }
    for kf in &c.keyframes {
        let err = motion::max_joint_error(&locked.joints[kf.frame], &kf.joints);
        assert!(
            err <= 1e-4,
            "{}: keyframe {} off by {err} m",
            c.name,
            kf.frame
        );
    }
    e
}

#[test]
fn self_check_matches_the_python_reference() {
    // pmg.selfcheck (models/scripts/record_selfcheck_cases.py): the output stages at a
    // trust below 1 on the golden features, and the trust of hidden-frame predictions
    let p = repo().join("server/tests/fixtures/selfcheck_cases.json");
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(&p).expect("fixture")).unwrap();
    let trust = doc["trust_weight"].as_f64().unwrap();
    let (bundle, mut backend) = load();
    let pose = |v: &Value| -> Pose {
        let x: Vec<f32> = v
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect();
        std::array::from_fn(|j| [x[3 * j], x[3 * j + 1], x[3 * j + 2]])
    };
    let (mut worst_joints, mut worst_engine, mut worst_trust, mut inside) =
        (0.0f64, 0.0f64, 0.0f64, 0);
    for c in cases() {
        let Some(want) = doc["cases"]
            .as_array()
            .unwrap()
            .iter()
            .find(|w| w["name"] == c.name.as_str())
        else {
            assert!(c.keyframes.is_empty(), "{}: no fixture", c.name);
            continue;
        };
        let f = |k: &str| c.files[k].as_str().unwrap().to_string();
        let mut raw = golden_f32(&f("features")).as_slice().unwrap().to_vec();
        bundle.normalizer.denormalize(&mut raw);
        let given: Vec<bool> = golden_stage_of_frame(&c).iter().map(|&s| s == 0).collect();
        let enc = motion::encode_keyframes(
            &c.keyframes,
            c.frames,
            &bundle.normalizer,
            &bundle.manifest.keyframe.contact_height,
        );
        let stages = Stages {
            foot_lock: true,
            trust,
        };
        let all = vec![true; c.frames];
        let h = &bundle.manifest.keyframe.contact_height;
        let out = output::output(&raw, &given, &all, &enc.canonical, stages, h, None);
        let want_joints: Vec<f32> = want["joints"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect();
        worst_joints = worst_joints.max(max_abs(&flat_joints(&out.joints), &want_joints));
        let plain = output::output(
            &raw,
            &given,
            &all,
            &enc.canonical,
            Stages::as_is(true),
            h,
            None,
        );
        assert!(
            max_abs(&flat_joints(&plain.joints), &want_joints) > 1e-3,
            "{}: the trust moved the motion",
            c.name
        );
        // the whole engine with the reference noise and the request's trust
        let req = GenerateRequest {
            trust: vec![trust],
            ..request(&bundle, &c)
        };
        let got = engine::run_single(&mut backend, &bundle, &req, given_noise(&c)).unwrap();
        assert_eq!(got.samples[0].trust, trust);
        worst_engine =
            worst_engine.max(max_abs(&flat_joints(&got.samples[0].joints), &want_joints));
        for check in want["checks"].as_array().unwrap() {
            let predicted: Vec<(usize, Pose)> = check["predicted"]
                .as_array()
                .unwrap()
                .iter()
                .map(|p| (p["frame"].as_u64().unwrap() as usize, pose(&p["joints"])))
                .collect();
            let hidden: Vec<usize> = selfcheck::hidden_indices(c.keyframes.len())
                .into_iter()
                .map(|i| c.keyframes[i].frame)
                .collect();
            assert_eq!(
                predicted.iter().map(|p| p.0).collect::<Vec<_>>(),
                hidden,
                "{}",
                c.name
            );
            let want_trust = check["trust"].as_f64().unwrap();
            let got = selfcheck::trust_of(&c.keyframes, &predicted);
            worst_trust = worst_trust.max((got - want_trust).abs());
            inside += usize::from(want_trust > 0.0 && want_trust < 1.0);
        }
    }
    assert!(
        inside >= 2,
        "the fixture's trusts lie inside (0, 1) in {inside} checks"
    );
    assert!(
        worst_joints <= JOINTS_TOL,
        "joints at trust {trust}: {worst_joints:e}"
    );
    assert!(
        worst_engine <= JOINTS_TOL,
        "the engine's joints at trust {trust}: {worst_engine:e}"
    );
    assert!(worst_trust <= 1e-6, "trust: {worst_trust:e}");
    println!(
        "self-check vs python: output stages {worst_joints:e} m, engine {worst_engine:e} m, trust {worst_trust:e}"
    );
}

/// Joints and rotations of the engine end to end vs the reference (docs/contract.md
/// section 5: Rust vs Python <= 1e-4 on joints).
const JOINTS_TOL: f64 = 1e-4;

#[test]
fn engine_matches_the_python_reference_on_golden_cases() {
    let (bundle, mut backend) = load();
    // token features, given, stage x0, features, joints, keyframe error, rotations,
    // stage joints, unlocked joints
    let mut worst = [0.0f64; 9];
    for c in cases() {
        let f = |k: &str| c.files[k].as_str().unwrap().to_string();
        let n = c.name.as_str();

        // token ids: cond then uncond, right-padded with pad_id
        let ids = golden_i64(&f("input_ids"));
        let l = ids.shape()[1];
        let cond = bundle.tokenize(&c.text).unwrap();
        let uncond = engine::uncond_token_ids(&bundle).unwrap();
        let pad = bundle.manifest.text_encoder.pad_id;
        for (row, want) in [(0usize, &cond), (1, &uncond)] {
            let got: Vec<i64> = ids
                .index_axis(ndarray::Axis(0), row)
                .iter()
                .copied()
                .collect();
            assert_eq!(&got[..want.len()], &want[..], "{n}: token ids row {row}");
            assert!(
                got[want.len()..].iter().all(|&x| x == pad),
                "{n}: padding of row {row}"
            );
        }
        assert_eq!(l, cond.len().max(uncond.len()));

        // token features of each row on its own (unpadded) vs the padded reference batch
        let tf = golden_f32(&f("token_features"));
        let dt = tf.shape()[2];
        for (row, want) in [(0usize, &cond), (1, &uncond)] {
            let (feats, lr) = backend.encode_text(&[want]).unwrap();
            assert_eq!(lr, want.len());
            let g: Vec<f32> = tf
                .index_axis(ndarray::Axis(0), row)
                .iter()
                .copied()
                .collect();
            let e = max_abs(&feats, &g[..lr * dt]);
            worst[0] = worst[0].max(e);
            assert!(e <= 1e-4, "{n}: token features row {row}: {e:e}");
            assert!(
                g[lr * dt..].iter().all(|&x| x == 0.0),
                "{n}: padded token features are 0"
            );
        }

        // given frames and the partition
        let enc = motion::encode_keyframes(
            &c.keyframes,
            c.frames,
            &bundle.normalizer,
            &bundle.manifest.keyframe.contact_height,
        );
        let given = golden_f32(&f("given"));
        let e = max_abs(&enc.given, given.as_slice().unwrap());
        worst[1] = worst[1].max(e);
        assert!(e <= 1e-5, "{n}: given: {e:e}");
        let sof = golden_i64(&f("stage_of_frame"));
        let part = Partition::new(c.frames, &enc.frames, c.stages);
        let want_sof: Vec<usize> = sof.iter().map(|&s| s as usize).collect();
        assert_eq!(part.stage_of_frame, want_sof, "{n}: stage_of_frame");

        // the whole engine loop with the reference noise
        let mut req = request(&bundle, &c);
        req.want_rotations = true;
        let out = engine::run_single_traced(&mut backend, &bundle, &req, given_noise(&c))
            .expect("engine run");
        assert_eq!(out.trace.stage_of_frame, want_sof);
        let stage_files = c.files["stage_x0"].as_array().unwrap();
        assert_eq!(
            out.trace.stage_x0[0].len(),
            stage_files.len(),
            "{n}: number of stages"
        );
        for (k, sf) in stage_files.iter().enumerate() {
            let want = golden_f32(sf.as_str().unwrap());
            let e = max_abs(&out.trace.stage_x0[0][k], want.as_slice().unwrap());
            worst[2] = worst[2].max(e);
            assert!(e <= 1e-3, "{n}: stage {} x0: {e:e}", k + 1);
        }
        let feats = golden_f32(&f("features"));
        let e = max_abs(&out.trace.features[0], feats.as_slice().unwrap());
        worst[3] = worst[3].max(e);
        assert!(e <= 1e-3, "{n}: final features: {e:e}");
        let joints = golden_f32(&f("joints"));
        let s = &out.result.samples[0];
        let e = max_abs(&flat_joints(&s.joints), joints.as_slice().unwrap());
        worst[4] = worst[4].max(e);
        assert!(e <= JOINTS_TOL, "{n}: world joints: {e:e}");
        let rotations = golden_f32(&f("rotations"));
        let got = s.rotations.as_ref().expect("rotations asked for");
        assert_eq!(got.len(), c.frames);
        let e = max_abs(&flat_rotations(got), rotations.as_slice().unwrap());
        worst[6] = worst[6].max(e);
        assert!(e <= JOINTS_TOL, "{n}: rotations: {e:e}");

        // foot lock off
        let mut off = request(&bundle, &c);
        off.foot_lock = false;
        let unlocked = engine::run_single(&mut backend, &bundle, &off, given_noise(&c))
            .expect("engine run, foot lock off");
        let want = golden_f32(&f("joints_unlocked"));
        let e = max_abs(
            &flat_joints(&unlocked.samples[0].joints),
            want.as_slice().unwrap(),
        );
        worst[8] = worst[8].max(e);
        assert!(e <= JOINTS_TOL, "{n}: joints with the foot lock off: {e:e}");
        assert!(unlocked.samples[0].rotations.is_none(), "only when asked");

        // returned features are the de-normalized final motion
        let raw = s.features.as_ref().expect("features asked for");
        let mut renorm: Vec<f32> = raw.iter().flatten().copied().collect();
        bundle.normalizer.normalize(&mut renorm);
        assert!(max_abs(&renorm, &out.trace.features[0]) < 1e-4);

        // keyframes come back where they were given
        assert_eq!(s.keyframes.len(), c.keyframes.len());
        for r in &s.keyframes {
            worst[5] = worst[5].max(r.max_joint_error as f64);
            assert!(
                r.max_joint_error < 1e-4,
                "{n}: keyframe {} off by {} m",
                r.frame,
                r.max_joint_error
            );
        }

        // one Stage event per stage, then Done; each carries the reference's stage
        // joints, and the last stage's are the final ones
        let golden_stages = golden_stage_joints(&c);
        let stages: Vec<_> = out
            .events
            .iter()
            .filter_map(|e| match e {
                JobEvent::Stage(u) => Some(u),
                _ => None,
            })
            .collect();
        assert_eq!(stages.len(), part.n_stages());
        assert!(matches!(out.events.last(), Some(JobEvent::Done(_))));
        for (k, u) in stages.iter().enumerate() {
            assert_eq!(u.stage, k + 1);
            assert_eq!(u.stages, part.n_stages());
            assert_eq!(u.frames, part.stages[k]);
            assert_eq!(s.stage_frames[k], part.stages[k]);
            let e = max_abs(&flat_joints(&u.joints), &golden_stages[k]);
            worst[7] = worst[7].max(e);
            assert!(e <= JOINTS_TOL, "{n}: stage {} joints: {e:e}", k + 1);
            if k + 1 == part.n_stages() {
                for (fi, &fr) in u.frames.iter().enumerate() {
                    assert_eq!(u.joints[fi], s.joints[fr], "{n}: last stage, frame {fr}");
                }
            }
        }
    }
    println!(
        "parity max |rust - python|: token features {:e}, given {:e}, stage x0 {:e}, features {:e}, joints {:e}, rotations {:e}, stage joints {:e}, joints unlocked {:e}; max keyframe error {:e} m",
        worst[0], worst[1], worst[2], worst[3], worst[4], worst[6], worst[7], worst[8], worst[5]
    );
}

#[test]
fn output_stages_match_the_python_reference_on_golden_features() {
    // contract section 7 on the reference's own final features: decode, rigid skeleton,
    // foot lock (on and off), given frames exact, placement, rotations; each stage
    // event's joints on the frames of stages <= k
    let bundle = Bundle::load_with(
        &bundle_dir(),
        &LoadOptions {
            check_graphs: false,
            ..LoadOptions::default()
        },
    )
    .unwrap();
    let mut worst = OutputErrors::default();
    for c in cases() {
        let e = output_errors(&bundle, &c);
        e.assert_within(1e-4, &c.name);
        worst = worst.max(e);
    }
    println!("output stages on golden features, max |rust - python|: {worst:?}");
}

#[test]
fn a_batched_job_equals_its_solo_run() {
    let (bundle, mut backend) = load();
    let cs = cases();
    let reqs: Vec<(GenerateRequest, NoiseSource)> = cs
        .iter()
        .map(|c| (request(&bundle, c), given_noise(c)))
        .collect();
    let solo: Vec<_> = reqs
        .iter()
        .map(|(r, z)| engine::run_single_traced(&mut backend, &bundle, r, z.clone()).unwrap())
        .collect();
    let batched = engine::run_batch(&mut backend, &bundle, reqs);
    let mut worst = 0.0f64;
    for ((c, s), b) in cs.iter().zip(&solo).zip(batched) {
        let b = b.unwrap();
        let e = max_abs(&s.trace.features[0], &b.trace.features[0]);
        worst = worst.max(e);
        assert!(e <= 1e-5, "{}: batched vs solo features: {e:e}", c.name);
        let e = max_abs(
            &flat_joints(&s.result.samples[0].joints),
            &flat_joints(&b.result.samples[0].joints),
        );
        assert!(e <= 1e-5, "{}: batched vs solo joints: {e:e}", c.name);
    }
    println!("batched vs solo max difference {worst:e}");
}

fn seeded(
    bundle: &Bundle,
    text: &str,
    seed: u64,
    samples: usize,
    keyframes: Vec<Keyframe>,
) -> GenerateRequest {
    GenerateRequest {
        text: text.into(),
        token_ids: bundle.tokenize(text).unwrap(),
        frames: 30,
        keyframes,
        stages: 3,
        steps: 4,
        guidance: 2.5,
        seed,
        samples,
        want_features: false,
        want_rotations: false,
        foot_lock: true,
        stage_events: true,
        self_check: false,
        trust: Vec::new(),
    }
}

fn golden_keyframe() -> Keyframe {
    cases()
        .into_iter()
        .find(|c| !c.keyframes.is_empty())
        .map(|c| Keyframe {
            frame: 7,
            joints: c.keyframes[0].joints,
        })
        .unwrap()
}

#[test]
fn seeds_and_samples_are_reproducible() {
    let (bundle, mut backend) = load();
    let kf = vec![golden_keyframe()];
    let two = seeded(&bundle, "a person walks forward", 41, 2, kf.clone());
    let a = engine::run_single(&mut backend, &bundle, &two, NoiseSource::Seeded(41)).unwrap();
    let b = engine::run_single(&mut backend, &bundle, &two, NoiseSource::Seeded(41)).unwrap();
    assert_eq!(a.samples.len(), 2);
    assert_eq!(
        flat_joints(&a.samples[0].joints),
        flat_joints(&b.samples[0].joints),
        "same seed, same motion"
    );
    assert_ne!(
        flat_joints(&a.samples[0].joints),
        flat_joints(&a.samples[1].joints),
        "samples differ"
    );
    let one = seeded(&bundle, "a person walks forward", 42, 1, kf);
    let c = engine::run_single(&mut backend, &bundle, &one, NoiseSource::Seeded(42)).unwrap();
    let e = max_abs(
        &flat_joints(&a.samples[1].joints),
        &flat_joints(&c.samples[0].joints),
    );
    assert!(
        e <= 1e-5,
        "sample j of seed s is sample 0 of seed s + j: {e:e}"
    );
    for s in &a.samples {
        assert!(s.keyframes[0].max_joint_error < 1e-4);
        assert_eq!(s.joints.len(), 30);
    }
}

#[test]
fn engine_thread_serves_cancels_and_pushes_back() {
    let bundle = Arc::new(
        Bundle::load_with(
            &bundle_dir(),
            &LoadOptions {
                ort_dylib: Some(ort_dylib()),
                ..LoadOptions::default()
            },
        )
        .unwrap(),
    );
    let handle = Engine::start(
        bundle.clone(),
        EngineConfig {
            ort_dylib: Some(ort_dylib()),
            queue_capacity: 2,
            intra_threads: 1,
            int8: false,
            max_batch: 4,
            ..EngineConfig::default()
        },
    )
    .expect("engine starts");

    // the threaded engine gives what run_single gives for the same seed
    let req = seeded(&bundle, "someone jumps", 5, 1, vec![golden_keyframe()]);
    let threaded = engine::generate_blocking(&handle, req.clone()).unwrap();
    let mut backend = Backend::load(
        &bundle,
        &BackendConfig {
            ort_dylib: Some(ort_dylib()),
            intra_threads: 1,
            int8: false,
            ..BackendConfig::default()
        },
    )
    .unwrap();
    let solo = engine::run_single(&mut backend, &bundle, &req, NoiseSource::Seeded(5)).unwrap();
    let e = max_abs(
        &flat_joints(&threaded.samples[0].joints),
        &flat_joints(&solo.samples[0].joints),
    );
    assert!(e <= 1e-5, "threaded vs solo: {e:e}");
    assert_eq!(threaded.model_id, bundle.model_id());
    assert_eq!(
        threaded.timings.stage_ms.len(),
        threaded.samples[0].stage_frames.len()
    );

    // stage events stream in order, then Done
    let mut rx = handle.submit(req.clone()).unwrap();
    let mut stages = 0;
    loop {
        match rx.blocking_recv().expect("events until Done") {
            JobEvent::Stage(u) => {
                stages += 1;
                assert_eq!(u.stage, stages);
            }
            JobEvent::Done(_) => break,
            JobEvent::Failed(m) => panic!("failed: {m}"),
        }
    }
    assert!(stages >= 1);

    // a dropped receiver cancels the job; the engine keeps serving
    let before = pmg_server::metrics::METRICS.cancelled.get();
    let mut long = req.clone();
    long.steps = 200;
    drop(handle.submit(long).unwrap());
    let again = engine::generate_blocking(&handle, req.clone()).unwrap();
    assert_eq!(
        flat_joints(&again.samples[0].joints),
        flat_joints(&threaded.samples[0].joints)
    );
    assert!(
        pmg_server::metrics::METRICS.cancelled.get() > before,
        "the dropped job was cancelled"
    );

    // a full queue says so instead of waiting
    let mut busy = req.clone();
    busy.steps = 300;
    let mut held = Vec::new();
    let mut full = false;
    for _ in 0..20 {
        match handle.submit(busy.clone()) {
            Ok(rx) => held.push(rx),
            Err(SubmitError::QueueFull) => {
                full = true;
                break;
            }
            Err(e) => panic!("unexpected {e}"),
        }
    }
    assert!(full, "a bounded queue of 2 fills up");
    drop(held);

    // an invalid request is refused at submit, before the queue
    let mut bad = req.clone();
    bad.keyframes[0].frame = 99;
    assert!(matches!(handle.submit(bad), Err(SubmitError::Invalid(_))));

    // shutdown: no new work, accepted work finishes, the thread exits
    // (the dropped jobs above leave the queue as the engine reaches them)
    let t0 = std::time::Instant::now();
    let rx = loop {
        match handle.submit(req.clone()) {
            Ok(rx) => break rx,
            Err(SubmitError::QueueFull) if t0.elapsed().as_secs() < 30 => {
                std::thread::sleep(std::time::Duration::from_millis(20))
            }
            Err(e) => panic!("unexpected {e}"),
        }
    };
    handle.shutdown();
    assert!(matches!(handle.submit(req), Err(SubmitError::ShuttingDown)));
    let mut rx = rx;
    assert!(
        engine::wait_blocking(&mut rx).is_ok(),
        "accepted work finishes after shutdown"
    );
    handle.join();
    assert!(handle.is_finished());
}

#[test]
fn edge_requests() {
    let (bundle, mut backend) = load();
    let kf = golden_keyframe();
    // every frame given: nothing to generate, the keyframes come back
    let mut all = seeded(&bundle, "a person stands", 1, 1, Vec::new());
    all.frames = 3;
    all.keyframes = (0..3)
        .map(|f| Keyframe {
            frame: f,
            joints: kf.joints,
        })
        .collect();
    let out =
        engine::run_single_traced(&mut backend, &bundle, &all, NoiseSource::Seeded(1)).unwrap();
    assert!(out.events.iter().all(|e| !matches!(e, JobEvent::Stage(_))));
    let s = &out.result.samples[0];
    assert!(s.stage_frames.is_empty());
    for r in &s.keyframes {
        assert!(r.max_joint_error < 1e-4);
    }
    // guidance 1: the unconditional branch is skipped; x0 = c
    let mut g1 = seeded(&bundle, "a person walks", 3, 1, vec![kf.clone()]);
    g1.guidance = 1.0;
    let r = engine::run_single(&mut backend, &bundle, &g1, NoiseSource::Seeded(3)).unwrap();
    assert!(r.samples[0]
        .joints
        .iter()
        .flatten()
        .flatten()
        .all(|v| v.is_finite()));
    // no keyframe: one stage, starting near the origin
    let none = seeded(&bundle, "a person walks", 4, 1, Vec::new());
    let r = engine::run_single(&mut backend, &bundle, &none, NoiseSource::Seeded(4)).unwrap();
    assert_eq!(r.samples[0].stage_frames.len(), 1);
    assert_eq!(r.samples[0].stage_frames[0].len(), 30);
    // a request that does not fit is an error, not a panic
    let mut bad = seeded(&bundle, "a person walks", 4, 1, Vec::new());
    bad.frames = 10_000;
    assert!(engine::run_single(&mut backend, &bundle, &bad, NoiseSource::Seeded(4)).is_err());
    let c = &cases()[3];
    let mut wrong_noise = request(&bundle, c);
    wrong_noise.stages = 1;
    assert!(engine::run_single(&mut backend, &bundle, &wrong_noise, given_noise(c)).is_err());
}

#[test]
fn stage_graphs_give_the_unsplit_denoisers_motion() {
    let (bundle, mut split) = load();
    assert!(
        matches!(split.stage_memory(), StageMemory::KeysValues { .. }),
        "the tiny bundle's stage graphs are used by default"
    );
    let mut whole = Backend::load(
        &bundle,
        &BackendConfig {
            ort_dylib: Some(ort_dylib()),
            intra_threads: 1,
            no_stage_cache: true,
            ..BackendConfig::default()
        },
    )
    .expect("unsplit sessions open");
    assert!(matches!(
        whole.stage_memory(),
        StageMemory::Semantics { .. }
    ));
    let mut worst = (0.0f64, 0.0f64);
    for c in cases() {
        let req = request(&bundle, &c);
        let a = engine::run_single_traced(&mut split, &bundle, &req, given_noise(&c)).unwrap();
        let b = engine::run_single_traced(&mut whole, &bundle, &req, given_noise(&c)).unwrap();
        let ja = flat_joints(&a.result.samples[0].joints);
        let jb = flat_joints(&b.result.samples[0].joints);
        worst.0 = worst
            .0
            .max(max_abs(&a.trace.features[0], &b.trace.features[0]));
        worst.1 = worst.1.max(max_abs(&ja, &jb));
    }
    println!(
        "split vs unsplit denoiser over the golden cases: features {:e}, joints {:e} m",
        worst.0, worst.1
    );
    assert!(worst.0 <= 1e-5, "features differ by {}", worst.0);
    assert!(worst.1 <= 1e-5, "joints differ by {} m", worst.1);
}

#[test]
fn int8_variants_run_close_to_fp32() {
    let (bundle, mut fp32) = load();
    let mut int8 = Backend::load(
        &bundle,
        &BackendConfig {
            ort_dylib: Some(ort_dylib()),
            intra_threads: 1,
            int8: true,
            ..BackendConfig::default()
        },
    )
    .expect("int8 sessions open");
    assert_eq!(
        int8.int8.len(),
        3,
        "the tiny bundle has an int8 variant of every graph"
    );
    let c = &cases()[5];
    let req = request(&bundle, c);
    let a = engine::run_single_traced(&mut fp32, &bundle, &req, given_noise(c)).unwrap();
    let b = engine::run_single_traced(&mut int8, &bundle, &req, given_noise(c)).unwrap();
    let e = max_abs(&a.trace.features[0], &b.trace.features[0]);
    println!(
        "int8 vs fp32 max |features| difference on {}: {e:e}",
        c.name
    );
    assert!(b.trace.features[0].iter().all(|v| v.is_finite()));
    assert!(e < 1.0, "int8 drifts too far from fp32: {e}");
    for r in &b.result.samples[0].keyframes {
        assert!(
            r.max_joint_error < 1e-4,
            "keyframes are exact whatever the graphs"
        );
    }
}
