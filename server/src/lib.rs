//! pmg-server: generates 3D human motion from text plus keyframes with PMG
//! (Progressive Motion Generation), running a model bundle on ONNX Runtime.
//!
//! Layout (router / core / backend, as in text-embeddings-inference):
//! - `graph`: the bundle's three graphs as the contract names them, and their check
//!   in ONNX Runtime (used by `bundle` at load and by `backend`).
//! - `bundle`: load and check a model bundle (manifest, hashes, graph signatures).
//! - `motion`, `partition`, `unipc`, `noise`: the method's host-side math.
//! - `decode`, `trust`, `selfcheck`, `skeleton`, `footlock`, `floor`, `output`: the
//!   output stages, features to the joints and rotations a user gets (docs/contract.md
//!   section 7).
//! - `export`: BVH and binary glTF files of a motion (`formats: ["bvh"]`, `["glb"]`).
//! - `backend`: the ONNX Runtime sessions (text encoder, FSD, denoiser).
//! - `engine`: the job state machine and the thread that owns the backend.
//! - `request`: what callers hand the engine and what they get back.
//! - `timeline`: motions longer than one window or of several texts: the windows'
//!   layout, their engine requests, and their assembly into one motion.
//! - `api`: HTTP (axum) and gRPC (tonic) front ends, validation, errors, metrics.

pub mod api;
pub mod backend;
pub mod bundle;
pub mod cli;
pub mod decode;
pub mod engine;
pub mod export;
pub mod floor;
pub mod footlock;
pub mod graph;
pub mod metrics;
pub mod motion;
pub mod noise;
pub mod output;
pub mod partition;
pub mod request;
pub mod selfcheck;
pub mod skeleton;
pub mod smooth;
pub mod timeline;
pub mod trust;
pub mod unipc;
