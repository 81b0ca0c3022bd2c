//! Bundle loading: the tiny bundle loads, and every kind of broken bundle is refused
//! with an error naming the file (or manifest key) and the problem.
//!
//! ONNX Runtime comes from `ORT_DYLIB_PATH`, else the repository's `models/.venv`.
//! A missing tiny bundle fails the tests.

use std::path::{Path, PathBuf};

use pmg_server::bundle::{sha256_file, Bundle, BundleError, LoadOptions, TokenizeError};
use serde_json::Value;

mod common;
use common::{ort_dylib, repo};

fn tiny() -> PathBuf {
    let d = repo().join("models/bundles/tiny");
    assert!(
        d.join("manifest.json").is_file(),
        "the tiny bundle is missing at {}",
        d.display()
    );
    d
}

fn opts() -> LoadOptions {
    LoadOptions {
        ort_dylib: Some(ort_dylib()),
        ..LoadOptions::default()
    }
}

/// A scratch copy of the tiny bundle, removed on drop.
struct Scratch(PathBuf);

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        let p = e.path();
        let q = to.join(e.file_name());
        if p.is_dir() {
            copy_dir(&p, &q);
        } else {
            std::fs::copy(&p, &q).unwrap();
        }
    }
}

fn scratch(tag: &str) -> Scratch {
    let d = std::env::temp_dir().join(format!("pmg-bundle-test-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    copy_dir(&tiny(), &d);
    Scratch(d)
}

fn manifest(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap()
}

fn write_manifest(dir: &Path, m: &Value) {
    std::fs::write(
        dir.join("manifest.json"),
        serde_json::to_string_pretty(m).unwrap(),
    )
    .unwrap();
}

/// Change the manifest of a scratch copy and load it.
fn with_manifest(tag: &str, edit: impl FnOnce(&mut Value)) -> BundleError {
    let s = scratch(tag);
    let mut m = manifest(&s.0);
    edit(&mut m);
    write_manifest(&s.0, &m);
    Bundle::load_with(&s.0, &opts()).expect_err("a broken bundle is refused")
}

/// Replace a file of a scratch copy (and its hash when `rehash`) and load it.
fn with_file(tag: &str, rel: &str, bytes: &[u8], rehash: bool) -> BundleError {
    let s = scratch(tag);
    std::fs::write(s.0.join(rel), bytes).unwrap();
    if rehash {
        let mut m = manifest(&s.0);
        m["files"][rel] = Value::String(sha256_file(&s.0.join(rel)).unwrap());
        write_manifest(&s.0, &m);
    }
    Bundle::load_with(&s.0, &opts()).expect_err("a broken bundle is refused")
}

#[test]
fn the_tiny_bundle_loads() {
    let b = Bundle::load_with(&tiny(), &opts()).expect("tiny bundle loads");
    assert_eq!(b.model_id(), "pmg-tiny-random");
    assert_eq!(b.manifest.motion.feature_dim, 267);
    assert_eq!(b.manifest.normalization.mean.len(), 267);
    assert_eq!(b.normalizer.std.len(), 267);
    assert!(b.manifest.graphs.denoiser.int8.is_some());
    assert!(
        b.manifest.graphs.has_stage(),
        "the tiny bundle has prepare and step"
    );
    let ids = b.tokenize("a person walks forward").unwrap();
    assert!(ids.len() >= 3);
    assert!(
        !b.tokenize("").unwrap().is_empty(),
        "the empty text has its special tokens"
    );
    let long = "walk ".repeat(40);
    match b.tokenize(&long) {
        Err(TokenizeError::TooLong { tokens, max }) => {
            assert_eq!(max, b.manifest.text_encoder.max_tokens);
            assert!(tokens > max);
        }
        other => panic!("expected TooLong, got {other:?}"),
    }
}

type Edit = Box<dyn FnOnce(&mut Value)>;

#[test]
fn manifest_problems_name_the_key() {
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "format",
            Box::new(|m| m["format"] = "pmg-bundle/2".into()),
            "manifest.json:format",
        ),
        (
            "missing",
            Box::new(|m| {
                m["motion"].as_object_mut().unwrap().remove("fps");
            }),
            "manifest.json:motion.fps",
        ),
        (
            "fdim",
            Box::new(|m| m["motion"]["feature_dim"] = 263.into()),
            "manifest.json:motion.feature_dim",
        ),
        (
            "joints",
            Box::new(|m| m["motion"]["joints"] = 21.into()),
            "manifest.json:motion.joints",
        ),
        (
            "std0",
            Box::new(|m| m["normalization"]["std"][5] = 0.0.into()),
            "manifest.json:normalization.std",
        ),
        (
            "mean266",
            Box::new(|m| {
                m["normalization"]["mean"].as_array_mut().unwrap().pop();
            }),
            "manifest.json:normalization.mean",
        ),
        (
            "solver",
            Box::new(|m| m["sampler"]["solver_type"] = "bh1".into()),
            "manifest.json:sampler.solver_type",
        ),
        (
            "pred",
            Box::new(|m| m["diffusion"]["prediction_type"] = "epsilon".into()),
            "manifest.json:diffusion.prediction_type",
        ),
        (
            "kind",
            Box::new(|m| m["text_encoder"]["kind"] = "gpt".into()),
            "manifest.json:text_encoder.kind",
        ),
        (
            "maxf",
            Box::new(|m| m["motion"]["max_frames"] = 1000.into()),
            "manifest.json:motion.max_frames",
        ),
    ];
    for (tag, edit, want) in cases {
        let e = with_manifest(tag, edit);
        assert_eq!(e.file, want, "{tag}: {e}");
        assert!(!e.problem.is_empty());
    }
}

#[test]
fn file_problems_name_the_file() {
    // a changed file no longer matches its hash
    let e = with_file("hash", "tokenizer.json", b"{}", false);
    assert_eq!(e.file, "tokenizer.json");
    assert!(e.problem.contains("sha256 mismatch"), "{e}");

    // a listed file that is missing
    let s = scratch("missing");
    std::fs::remove_file(s.0.join("fsd.int8.onnx")).unwrap();
    let e = Bundle::load_with(&s.0, &opts()).unwrap_err();
    assert_eq!(e.file, "fsd.int8.onnx");
    assert!(e.problem.contains("missing"), "{e}");

    // a graph the manifest names but does not list in files
    let e = with_manifest("unlisted", |m| {
        m["files"].as_object_mut().unwrap().remove("fsd.onnx");
    });
    assert_eq!(e.file, "fsd.onnx");
    assert!(e.problem.contains("not listed"), "{e}");

    // a path that leaves the bundle
    let e = with_manifest("escape", |m| {
        m["files"]["../outside.bin"] = "0".repeat(64).into();
    });
    assert_eq!(e.file, "../outside.bin");

    // not JSON at all
    let s = scratch("json");
    std::fs::write(s.0.join("manifest.json"), "{ nope").unwrap();
    let e = Bundle::load_with(&s.0, &opts()).unwrap_err();
    assert_eq!(e.file, "manifest.json");
    assert!(e.problem.contains("JSON"), "{e}");

    // no directory
    assert!(Bundle::load_with(Path::new("/nonexistent/pmg-bundle"), &opts()).is_err());
}

#[test]
fn graph_problems_name_the_graph_file() {
    // the FSD graph where the denoiser should be: wrong inputs
    let fsd = std::fs::read(tiny().join("fsd.onnx")).unwrap();
    let e = with_file("sig", "denoiser.onnx", &fsd, true);
    assert_eq!(e.file, "denoiser.onnx");
    assert!(e.problem.contains("input"), "{e}");
    println!("{e}");

    // an int8 variant is checked too
    let te = std::fs::read(tiny().join("text_encoder.onnx")).unwrap();
    let e = with_file("sig8", "fsd.int8.onnx", &te, true);
    assert_eq!(e.file, "fsd.int8.onnx");

    // the stage graphs are checked against their own signatures
    let e = with_file("sigstep", "step.onnx", &fsd, true);
    assert_eq!(e.file, "step.onnx");
    assert!(e.problem.contains("input"), "{e}");

    // not an ONNX file
    let e = with_file("garbage", "fsd.onnx", b"not a model", true);
    assert_eq!(e.file, "fsd.onnx");
    assert!(e.problem.contains("cannot load"), "{e}");
}

#[test]
fn stage_graphs_come_as_a_pair_or_not_at_all() {
    let e = with_manifest("halfstage", |m| {
        m["graphs"].as_object_mut().unwrap().remove("step");
    });
    assert_eq!(e.file, "manifest.json:graphs");
    assert!(e.problem.contains("pair"), "{e}");

    // neither is a bundle like any other (the engine runs the unsplit denoiser)
    let s = scratch("nostage");
    let mut m = manifest(&s.0);
    for g in ["prepare", "step"] {
        m["graphs"].as_object_mut().unwrap().remove(g);
        m["files"]
            .as_object_mut()
            .unwrap()
            .remove(&format!("{g}.onnx"));
        std::fs::remove_file(s.0.join(format!("{g}.onnx"))).unwrap();
    }
    write_manifest(&s.0, &m);
    let b = Bundle::load_with(&s.0, &opts()).expect("a bundle without stage graphs loads");
    assert!(!b.manifest.graphs.has_stage());
}

#[test]
fn hashes_and_graphs_can_be_skipped() {
    let s = scratch("skip");
    std::fs::write(s.0.join("fsd.onnx"), b"not a model").unwrap();
    let b = Bundle::load_with(
        &s.0,
        &LoadOptions {
            verify_hashes: false,
            check_graphs: false,
            ort_dylib: None,
        },
    );
    assert!(b.is_ok(), "structure-only load: {:?}", b.err());
}

/// Every file of the bundle, each broken three ways (missing, truncated with its hash
/// updated, changed under its old hash): the load fails naming that file and the rule.
#[test]
fn every_file_missing_truncated_or_changed_is_named() {
    let files: Vec<String> = manifest(&tiny())["files"]
        .as_object()
        .unwrap()
        .keys()
        .cloned()
        .collect();
    assert!(files.len() > 20, "the tiny bundle lists its files");
    for (i, rel) in files.iter().enumerate() {
        let s = scratch(&format!("each-{i}"));
        std::fs::remove_file(s.0.join(rel)).unwrap();
        let e = Bundle::load_with(&s.0, &opts()).expect_err("a missing file is refused");
        assert_eq!(&e.file, rel, "missing: {e}");
        assert!(e.problem.contains("missing"), "{e}");
        drop(s);

        let bytes = std::fs::read(tiny().join(rel)).unwrap();
        let half = &bytes[..bytes.len() / 2];
        let e = with_file(&format!("trunc-{i}"), rel, half, false);
        assert_eq!(&e.file, rel, "changed: {e}");
        assert!(e.problem.contains("sha256 mismatch"), "{e}");

        // truncated with a matching hash: what the file is must be checked, not only its hash
        let graph_or_tokenizer = rel.ends_with(".onnx") || rel == "tokenizer.json";
        if graph_or_tokenizer {
            let e = with_file(&format!("trunc8-{i}"), rel, half, true);
            assert_eq!(&e.file, rel, "truncated: {e}");
        }
    }
}
