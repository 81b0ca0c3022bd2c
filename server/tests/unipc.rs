//! Rust UniPC vs diffusers' UniPCMultistepScheduler on recorded traces
//! (tests/fixtures/unipc_traces.json, written by models/scripts/record_unipc_traces.py).
//! The recorded model outputs are replayed through the Rust sampler from the recorded
//! x_T; every prev_sample must match within the fixture's tolerance (1e-5). A missing
//! fixture fails the test.

use std::path::PathBuf;

use pmg_server::unipc::{Config, Prediction, Schedule, SolverType, State};

use serde_json::Value;

fn fixture() -> Value {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/unipc_traces.json");
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| {
        panic!(
            "missing UniPC fixture {} ({e}); record it with models/.venv/bin/python models/scripts/record_unipc_traces.py",
            p.display()
        )
    });
    serde_json::from_str(&text).expect("fixture is JSON")
}

fn flat(v: &Value, out: &mut Vec<f32>) {
    match v {
        Value::Array(a) => a.iter().for_each(|x| flat(x, out)),
        Value::Number(n) => out.push(n.as_f64().expect("number") as f32),
        other => panic!("unexpected {other}"),
    }
}

fn floats(v: &Value) -> Vec<f32> {
    let mut out = Vec::new();
    flat(v, &mut out);
    out
}

fn config_of(c: &Value) -> Config {
    let cfg = Config {
        num_train_timesteps: c["num_train_timesteps"].as_u64().unwrap() as usize,
        beta_start: c["beta_start"].as_f64().unwrap(),
        beta_end: c["beta_end"].as_f64().unwrap(),
        solver_order: c["solver_order"].as_u64().unwrap() as usize,
        solver_type: match c["solver_type"].as_str().unwrap() {
            "bh1" => SolverType::Bh1,
            "bh2" => SolverType::Bh2,
            other => panic!("solver_type {other}"),
        },
        lower_order_final: c["lower_order_final"].as_bool().unwrap(),
        prediction: match c["prediction_type"].as_str().unwrap() {
            "sample" => Prediction::Sample,
            "epsilon" => Prediction::Epsilon,
            other => panic!("prediction_type {other}"),
        },
        disable_corrector: c["disable_corrector"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect(),
    };
    assert_eq!(c["beta_schedule"], "linear");
    assert_eq!(c["timestep_spacing"], "linspace");
    assert_eq!(c["final_sigmas_type"], "zero");
    assert_eq!(c["predict_x0"], true);
    assert_eq!(c["thresholding"], false);
    cfg
}

#[test]
fn rust_unipc_matches_diffusers_traces() {
    let fx = fixture();
    let tol = fx["tolerance"].as_f64().unwrap_or(1e-5);
    let cfg = config_of(&fx["scheduler_config"]);
    let cases = fx["cases"].as_array().expect("cases");
    assert!(!cases.is_empty(), "the fixture has no cases");
    let mut worst = 0.0f64;
    let mut worst_sigma = 0.0f64;
    let mut steps_checked = 0;
    for case in cases {
        let name = case["name"].as_str().unwrap();
        let steps = case["steps"].as_u64().unwrap() as usize;
        let sched = Schedule::new(&cfg, steps).unwrap();
        let ts: Vec<i64> = case["timesteps"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_i64().unwrap())
            .collect();
        assert_eq!(sched.timesteps, ts, "{name}: timesteps");
        let acp = pmg_server::unipc::alphas_cumprod(&cfg);
        for (t, want) in ts.iter().zip(case["alphas_cumprod"].as_array().unwrap()) {
            let (a, b) = (acp[*t as usize] as f64, want.as_f64().unwrap());
            assert!(
                (a - b).abs() <= 1e-6 * b,
                "{name}: alphas_cumprod[{t}] {a} vs diffusers {b}"
            );
        }
        let sigmas = floats(&case["sigmas"]);
        assert_eq!(sigmas.len(), steps + 1, "{name}: sigmas");
        for (a, b) in sched.sigmas.iter().zip(&sigmas) {
            let rel = if *b == 0.0 {
                a.abs()
            } else {
                (a - *b as f64).abs() / (*b as f64).abs()
            };
            worst_sigma = worst_sigma.max(rel);
            assert!(rel < 1e-5, "{name}: sigma {a} vs diffusers {b}");
        }
        let trace = case["trace"].as_array().unwrap();
        assert_eq!(trace.len(), steps, "{name}: one trace entry per step");
        let mut x = floats(&trace[0]["sample"]);
        let mut st = State::new(&sched, x.len());
        for (j, step) in trace.iter().enumerate() {
            assert_eq!(
                step["timestep"].as_i64().unwrap(),
                st.timestep(&sched),
                "{name} step {j}: timestep"
            );
            let want_in = floats(&step["sample"]);
            for (a, b) in x.iter().zip(&want_in) {
                assert!(
                    ((a - b) as f64).abs() <= tol,
                    "{name} step {j}: input sample drifted {a} vs {b}"
                );
            }
            let m = floats(&step["model_output"]);
            st.step(&sched, &m, &mut x);
            let want = floats(&step["prev_sample"]);
            assert_eq!(want.len(), x.len());
            for (e, (a, b)) in x.iter().zip(&want).enumerate() {
                let d = ((a - b) as f64).abs();
                worst = worst.max(d);
                assert!(
                    d <= tol,
                    "{name} step {j} element {e}: rust {a} vs diffusers {b} (|d| = {d:e})"
                );
            }
            steps_checked += 1;
        }
        assert!(st.is_done(&sched));
    }
    println!(
        "UniPC: {} cases, {steps_checked} steps, max |rust - diffusers| = {worst:e}, max sigma rel err = {worst_sigma:e}",
        cases.len()
    );
}
