//! Initial noise of each stage (docs/contract.md section 6).
//!
//! The documented stream, so a seed means the same motion on every machine and in
//! every batch: one `ChaCha8Rng::seed_from_u64(seed + sample)` (wrapping) per sample,
//! `StandardNormal` f32 draws, stage after stage, each stage `[G_k, 267]` row-major in
//! frame order. The Python reference sampler draws its noise differently, so parity
//! tests pass the noise in ([`NoiseSource::Given`]).

use ndarray::Array2;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// Where a job's stage noise comes from.
#[derive(Debug, Clone)]
pub enum NoiseSource {
    /// The documented seeded stream; sample `j` uses `seed + j`.
    Seeded(u64),
    /// Fixed arrays, one per stage in stage order, each `[G_k, 267]`; every sample of
    /// the job uses the same arrays (tests).
    Given(Vec<Array2<f32>>),
}

/// The RNG of one sample.
pub fn sample_rng(seed: u64, sample: usize) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed.wrapping_add(sample as u64))
}

/// Fill `out` with standard normal draws, in order.
pub fn fill_standard_normal(rng: &mut ChaCha8Rng, out: &mut [f32]) {
    for v in out.iter_mut() {
        *v = StandardNormal.sample(rng);
    }
}

/// One sample's noise for its stages, drawn lazily stage after stage.
#[derive(Debug, Clone)]
pub enum SampleNoise {
    Seeded(Box<ChaCha8Rng>),
    Given {
        arrays: std::sync::Arc<Vec<Array2<f32>>>,
    },
}

/// Why noise could not be produced.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NoiseError {
    #[error("given noise has {have} arrays, the request has {want} stages")]
    StageCount { have: usize, want: usize },
    #[error("given noise for stage {stage} has shape {got:?}, expected [{rows}, 267]")]
    Shape {
        stage: usize,
        rows: usize,
        got: Vec<usize>,
    },
}

impl SampleNoise {
    /// The seeded stream of sample `sample` of a job with seed `seed`.
    pub fn seeded(seed: u64, sample: usize) -> SampleNoise {
        SampleNoise::Seeded(Box::new(sample_rng(seed, sample)))
    }

    /// Fixed per-stage arrays.
    pub fn given(arrays: std::sync::Arc<Vec<Array2<f32>>>) -> SampleNoise {
        SampleNoise::Given { arrays }
    }

    /// Write stage `stage` (1-based) noise, `out.len() / 267` rows, into `out`.
    pub fn fill_stage(&mut self, stage: usize, out: &mut [f32]) -> Result<(), NoiseError> {
        match self {
            SampleNoise::Seeded(rng) => {
                fill_standard_normal(rng, out);
                Ok(())
            }
            SampleNoise::Given { arrays } => {
                let a = arrays.get(stage - 1).ok_or(NoiseError::StageCount {
                    have: arrays.len(),
                    want: stage,
                })?;
                let rows = out.len() / crate::motion::FEATURE_DIM;
                if a.shape() != [rows, crate::motion::FEATURE_DIM] {
                    return Err(NoiseError::Shape {
                        stage,
                        rows,
                        got: a.shape().to_vec(),
                    });
                }
                for (o, v) in out.iter_mut().zip(a.iter()) {
                    *o = *v;
                }
                Ok(())
            }
        }
    }
}

/// Check given noise against the stage sizes of a request.
pub fn check_given(arrays: &[Array2<f32>], stage_sizes: &[usize]) -> Result<(), NoiseError> {
    if arrays.len() != stage_sizes.len() {
        return Err(NoiseError::StageCount {
            have: arrays.len(),
            want: stage_sizes.len(),
        });
    }
    for (k, (a, &g)) in arrays.iter().zip(stage_sizes).enumerate() {
        if a.shape() != [g, crate::motion::FEATURE_DIM] {
            return Err(NoiseError::Shape {
                stage: k + 1,
                rows: g,
                got: a.shape().to_vec(),
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_stream_is_deterministic_and_per_sample() {
        let mut a = vec![0.0f32; 10];
        let mut b = vec![0.0f32; 10];
        fill_standard_normal(&mut sample_rng(7, 0), &mut a);
        fill_standard_normal(&mut sample_rng(7, 0), &mut b);
        assert_eq!(a, b);
        fill_standard_normal(&mut sample_rng(6, 1), &mut b);
        assert_eq!(a, b, "seed + sample is what seeds the stream");
        fill_standard_normal(&mut sample_rng(7, 1), &mut b);
        assert_ne!(a, b);
        // wrapping
        let _ = sample_rng(u64::MAX, 3);
    }

    #[test]
    fn stages_continue_one_stream() {
        let mut whole = vec![0.0f32; 12];
        fill_standard_normal(&mut sample_rng(1, 0), &mut whole);
        let mut s = SampleNoise::seeded(1, 0);
        let mut a = vec![0.0f32; 5];
        let mut b = vec![0.0f32; 7];
        s.fill_stage(1, &mut a).unwrap();
        s.fill_stage(2, &mut b).unwrap();
        assert_eq!(&whole[..5], &a[..]);
        assert_eq!(&whole[5..], &b[..]);
    }

    #[test]
    fn draws_look_standard_normal() {
        let mut v = vec![0.0f32; 20000];
        fill_standard_normal(&mut sample_rng(42, 0), &mut v);
        let n = v.len() as f64;
        let mean = v.iter().map(|x| *x as f64).sum::<f64>() / n;
        let var = v.iter().map(|x| (*x as f64 - mean).powi(2)).sum::<f64>() / n;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "var {var}");
    }
}
