//! pmg-server: generates 3D human motion from text plus keyframes with PMG
//! (Progressive Motion Generation), running a model bundle on ONNX Runtime.
//!
//! Layout (router / core / backend, as in text-embeddings-inference):
//! - `bundle`: load and check a model bundle (manifest, hashes, graph signatures).
//! - `motion`, `partition`, `unipc`, `noise`: the method's host-side math.
//! - `backend`: the ONNX Runtime sessions (text encoder, FSD, denoiser).
//! - `engine`: the job state machine and the thread that owns the backend.
//! - `job`: what callers hand the engine and what they get back.
//! - `api`: HTTP (axum) and gRPC (tonic) front ends, validation, errors, metrics.

pub mod api;
pub mod backend;
pub mod bundle;
pub mod cli;
pub mod engine;
pub mod job;
pub mod metrics;
pub mod motion;
pub mod noise;
pub mod partition;
pub mod unipc;
