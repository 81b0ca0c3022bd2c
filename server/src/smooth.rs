//! Pose smoothing (docs/contract.md section 7, step 1; the Python reference is
//! `models/pmg/smooth.py`): the generated root-relative poses (ric) without their
//! frame-to-frame jitter.
//!
//! The model's ric channels jitter from one frame to the next while the pose itself is
//! close to the real one. A short Gaussian over time ([`SIGMA`] = 1 frame, weights
//! `exp(-k^2 / 2 SIGMA^2)` for offsets `|k| <= RADIUS`) removes that jitter and keeps
//! the motion. It runs per run of known frames, before the keyframe anchoring of
//! [`decode`](crate::decode); at a run's ends the kernel is cut at the run and its
//! weights renormalized. Given frames take part as samples (the generated frames next
//! to a keyframe are pulled toward its pose) and are never changed themselves. The same
//! kernel ([`gaussian`]) smooths the root's XZ velocity and height channels in
//! [`decode`](crate::decode), which jitter in the same way; there only the generated
//! frames are samples (a given frame's velocity and height dims are not the model's).

/// The kernel's standard deviation, frames (50 ms at 20 fps).
pub const SIGMA: f64 = 1.0;
/// Frames each side of the kernel: `ceil(3 SIGMA)`.
pub const RADIUS: usize = 3;

/// Each frame's reduction (`f`) of `x` over the frames within `radius` of it, the window
/// cut at the ends ([`floor`](crate::floor)'s running maximum and mean;
/// `pmg.smooth.windowed`).
pub fn windowed(x: &[f64], radius: usize, f: impl Fn(&[f64]) -> f64) -> Vec<f64> {
    let n = x.len();
    (0..n)
        .map(|t| f(&x[t.saturating_sub(radius)..(t + radius + 1).min(n)]))
        .collect()
}

/// The mean of a window (for [`windowed`]).
pub fn mean(w: &[f64]) -> f64 {
    w.iter().sum::<f64>() / w.len() as f64
}

/// The kernel for offsets `-RADIUS..=RADIUS` (not normalized).
pub fn weights() -> [f64; 2 * RADIUS + 1] {
    std::array::from_fn(|i| {
        let k = i as f64 - RADIUS as f64;
        (-0.5 * (k / SIGMA) * (k / SIGMA)).exp()
    })
}

/// Frame t's window in a series of `n` frames: its first frame and the normalized
/// kernel weights of frames `t - RADIUS ..= t + RADIUS` inside the series, 0 for a frame
/// that is not a `sample`; `None` when no sample is in reach.
fn window(t: usize, n: usize, sample: impl Fn(usize) -> bool) -> Option<(usize, Vec<f64>)> {
    let w = weights();
    let (lo, hi) = (t.saturating_sub(RADIUS), (t + RADIUS + 1).min(n));
    let k: Vec<f64> = (lo..hi)
        .map(|s| if sample(s) { w[s + RADIUS - t] } else { 0.0 })
        .collect();
    let total: f64 = k.iter().sum();
    (total > 0.0).then(|| (lo, k.iter().map(|ks| ks / total).collect()))
}

/// A series with every frame t replaced by the normalized Gaussian mean of the frames
/// `t - RADIUS ..= t + RADIUS` inside it that are `samples` (`pmg.smooth.gaussian`); a
/// frame with no sample in reach keeps its value. The decoded root's velocity and
/// height channels, over the generated frames.
pub fn gaussian(x: &[f64], samples: &[bool]) -> Vec<f64> {
    (0..x.len())
        .map(|t| match window(t, x.len(), |s| samples[s]) {
            Some((lo, k)) => k.iter().zip(&x[lo..]).map(|(ks, v)| ks * v).sum(),
            None => x[t],
        })
        .collect()
}

/// Smooths the poses of one run in place: each generated frame t becomes the
/// normalized Gaussian mean of frames `t - RADIUS ..= t + RADIUS` inside the run (the
/// poses before any is smoothed); given frames are left as they are.
pub fn smooth_poses<const J: usize>(poses: &mut [[[f64; 3]; J]], given: &[bool]) {
    let n = poses.len();
    let before = poses.to_vec();
    for t in (0..n).filter(|&t| !given[t]) {
        let (lo, k) = window(t, n, |_| true).expect("every frame is a sample");
        let mut out = [[0.0f64; 3]; J];
        for (ks, pose) in k.iter().zip(&before[lo..]) {
            for (o, p) in out.iter_mut().zip(pose) {
                for (oc, pc) in o.iter_mut().zip(p) {
                    *oc += ks * pc;
                }
            }
        }
        poses[t] = out;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_linear_motion_is_kept_and_given_frames_do_not_move() {
        let n = 20;
        let mut poses: Vec<[[f64; 3]; 2]> = (0..n)
            .map(|t| [[t as f64 * 0.1, 1.0, -(t as f64)], [0.5, t as f64, 2.0]])
            .collect();
        let want = poses.clone();
        let mut given = vec![false; n];
        given[7] = true;
        poses[7] = [[9.0; 3]; 2];
        smooth_poses(&mut poses, &given);
        assert_eq!(poses[7], [[9.0; 3]; 2]);
        // frames whose kernel is whole and does not reach frame 7 keep the line
        for t in (RADIUS..n - RADIUS).filter(|t| t.abs_diff(7) > RADIUS) {
            for j in 0..2 {
                for c in 0..3 {
                    assert!(
                        (poses[t][j][c] - want[t][j][c]).abs() < 1e-12,
                        "{t} {j} {c}"
                    );
                }
            }
        }
    }

    #[test]
    fn the_series_gaussian_is_the_pose_gaussian_on_every_frame() {
        let x: Vec<f64> = (0..9)
            .map(|t| ((t * 7) % 5) as f64 - 0.3 * t as f64)
            .collect();
        let mut poses: Vec<[[f64; 3]; 1]> = x.iter().map(|&v| [[v, 0.0, 0.0]]).collect();
        smooth_poses(&mut poses, &[false; 9]);
        for (g, p) in gaussian(&x, &[true; 9]).iter().zip(&poses) {
            assert!((g - p[0][0]).abs() < 1e-12);
        }
        assert_eq!(gaussian(&[2.5], &[true]), vec![2.5]);
        // frames that are not samples do not count, and one with none in reach keeps its value
        let mut samples = [true; 9];
        samples[..5].fill(false);
        let g = gaussian(&x, &samples);
        assert_eq!(g[0], x[0]);
        let w = weights();
        let want =
            (w[2] * x[5] + w[3] * x[6] + w[4] * x[7] + w[5] * x[8]) / (w[2] + w[3] + w[4] + w[5]);
        assert!((g[6] - want).abs() < 1e-12);
    }

    #[test]
    fn alternating_jitter_is_damped_and_the_ends_use_the_cut_kernel() {
        let n = 12;
        let mut poses: Vec<[[f64; 3]; 1]> = (0..n)
            .map(|t| [[if t % 2 == 0 { 1.0 } else { -1.0 }, 0.0, 0.0]])
            .collect();
        smooth_poses(&mut poses, &[false; 12]);
        let w = weights();
        let alt: f64 = w
            .iter()
            .enumerate()
            .map(|(i, x)| if i % 2 == 1 { *x } else { -x })
            .sum();
        let mid = alt / w.iter().sum::<f64>();
        assert!((poses[6][0][0] - mid).abs() < 1e-12, "{}", poses[6][0][0]);
        assert!(mid.abs() < 0.25);
        let tail = &w[RADIUS..];
        let first: f64 = tail
            .iter()
            .enumerate()
            .map(|(i, x)| if i % 2 == 0 { *x } else { -x })
            .sum::<f64>()
            / tail.iter().sum::<f64>();
        assert!((poses[0][0][0] - first).abs() < 1e-12);
        let mut one = vec![[[3.0, 4.0, 5.0]]];
        smooth_poses(&mut one, &[false]);
        assert_eq!(one[0], [[3.0, 4.0, 5.0]]);
    }
}
