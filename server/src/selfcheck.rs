//! The keyframes' check on the model (docs/contract.md section 7, step 1's last part;
//! the Python reference is `models/pmg/selfcheck.py`, docs/default-model.md "Self-check"
//! has the figures): how far to trust the model's motion on one request.
//!
//! On motion like its training data the model beats the keyframes' interpolation by far;
//! on motion it never saw it is level with it or behind. The caller's keyframes tell
//! which: each is hidden in turn and the motion generated from the others
//! ([`hidden_requests`], run by `api::pipeline` before the request's own job); at the
//! hidden frame the model's pose and the interpolation of the same others are compared
//! with the given pose, and the least-squares weight `w` of `lerp + w (model - lerp)`
//! over the hidden frames, shrunk toward an even blend as far as the hidden frames
//! disagree on it and clipped to [0, 1] ([`fit_trust`]), is the trust. The
//! output stages then move every generated frame by `1 - w` toward the keyframes'
//! smooth interpolation ([`blend`]), before the skeleton and the foot lock, so the bones stay
//! rigid, the feet planted and the keyframes met.
//!
//! From [`MIN_GIVEN`] keyframes on: with two, hiding one leaves one, and the check would
//! measure the travel the text asks for from a single pose, not in-betweening. It costs
//! one job per hidden keyframe beside the request's own, [`MAX_HIDDEN`] at most.

use crate::decode::Joints;
use crate::motion::{self, JOINTS};
use crate::request::{GenerateRequest, Keyframe, Pose};

/// Fewest keyframes the check runs on.
pub const MIN_GIVEN: usize = 3;
/// Most keyframes hidden (each costs a job): with more, this many spread evenly.
pub const MAX_HIDDEN: usize = 8;
/// The trust's prior ([`fit_trust`]): before the keyframes say anything, the model and
/// the interpolation are as good as each other, and their even blend beats both.
pub const PRIOR: f64 = 0.5;
/// ... and its standard deviation: wider than a uniform weight in [0, 1] (0.29).
pub const PRIOR_SD: f64 = 0.4;

/// Which of `n` keyframes (by index) the check hides: none below [`MIN_GIVEN`], all up
/// to [`MAX_HIDDEN`], else [`MAX_HIDDEN`] of them from the first to the last, evenly
/// spaced (`round(i (n - 1) / (MAX_HIDDEN - 1))`, halves up).
pub fn hidden_indices(n: usize) -> Vec<usize> {
    if n < MIN_GIVEN {
        return Vec::new();
    }
    if n <= MAX_HIDDEN {
        return (0..n).collect();
    }
    let m = MAX_HIDDEN - 1;
    (0..MAX_HIDDEN)
        .map(|i| (2 * i * (n - 1) + m) / (2 * m))
        .collect()
}

/// The seed of the job that hides keyframe `index` (its samples add their index to it,
/// as every job's do): far from the request's own `seed + sample`.
pub fn hidden_seed(seed: u64, index: usize) -> u64 {
    seed.wrapping_add(0x9E37_79B9_7F4A_7C15u64.wrapping_mul(index as u64 + 1))
}

/// One request per hidden keyframe ([`hidden_indices`]), in keyframe order: the hidden
/// keyframe's frame, and the request without it (and without the check, the extra
/// outputs, stage events or a trust of its own).
pub fn hidden_requests(req: &GenerateRequest) -> Vec<(usize, GenerateRequest)> {
    hidden_window_requests(req, 0)
}

/// [`hidden_requests`] for a timeline window's request, whose first `context` keyframes
/// are the window's context frames (`timeline::window_request`): the rule of
/// [`hidden_indices`] on the window's own keyframes, the context never hidden (it stays
/// in every hidden job and in the interpolation); the seeds count the own keyframes
/// from 0. Why not from two own keyframes, with the context as the third anchor: on
/// long CMU takes with keyframes every 70 frames, two hidden frames gave a trust near
/// the prior's 0.5 where the model was 3 cm better than lerp (docs/default-model.md).
pub fn hidden_window_requests(
    req: &GenerateRequest,
    context: usize,
) -> Vec<(usize, GenerateRequest)> {
    let own = req.keyframes.len().saturating_sub(context);
    hidden_indices(own)
        .into_iter()
        .map(|i| {
            let mut keyframes = req.keyframes.clone();
            let hidden = keyframes.remove(context + i);
            let request = GenerateRequest {
                keyframes,
                seed: hidden_seed(req.seed, i),
                want_features: false,
                want_rotations: false,
                stage_events: false,
                self_check: false,
                trust: Vec::new(),
                ..req.clone()
            };
            (hidden.frame, request)
        })
        .collect()
}

fn to_f64(p: &Pose) -> Joints {
    std::array::from_fn(|j| [p[j][0] as f64, p[j][1] as f64, p[j][2] as f64])
}

/// The least-squares `w` of `y ~ w d` from the sums `(sum d y, sum d^2)`, unclipped; 1
/// where `d` is 0.
fn weight((num, den): (f64, f64)) -> f64 {
    if den < 1e-12 {
        1.0
    } else {
        num / den
    }
}

/// The trust of the hidden poses: the least-squares `w` of
/// `given ~ lerp + w (model - lerp)`, shrunk toward [`PRIOR`] as far as the hidden frames
/// disagree on it, clipped to [0, 1]; 1 where the model equals the interpolation
/// (nothing to weigh). The shrink is the posterior mean of a normal prior
/// `N(PRIOR, PRIOR_SD^2)` and the fit, whose variance `s^2` is its jackknife variance
/// over the hidden frames (each left out in turn): `w + (PRIOR - w) s^2 / (PRIOR_SD^2 +
/// s^2)`. With one hidden frame there is no variance: the fit as it is.
pub fn fit_trust(model: &[Joints], lerp: &[Joints], given: &[Joints]) -> f64 {
    // Per hidden frame: (sum d y, sum d^2), d = model - lerp, y = given - lerp.
    let sums: Vec<(f64, f64)> = model
        .iter()
        .zip(lerp)
        .zip(given)
        .map(|((m, l), g)| {
            let (mut num, mut den) = (0.0, 0.0);
            for j in 0..JOINTS {
                for c in 0..3 {
                    let d = m[j][c] - l[j][c];
                    num += d * (g[j][c] - l[j][c]);
                    den += d * d;
                }
            }
            (num, den)
        })
        .collect();
    let total = |skip: Option<usize>| {
        sums.iter()
            .enumerate()
            .filter(|(i, _)| Some(*i) != skip)
            .fold((0.0, 0.0), |(n, d), (_, s)| (n + s.0, d + s.1))
    };
    let all = total(None);
    if all.1 < 1e-12 {
        return 1.0;
    }
    let mut w = weight(all);
    let h = sums.len();
    if h >= 2 {
        let loo: Vec<f64> = (0..h).map(|i| weight(total(Some(i)))).collect();
        let mean = loo.iter().sum::<f64>() / h as f64;
        let s2 =
            (h - 1) as f64 / h as f64 * loo.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>();
        w += (PRIOR - w) * s2 / (PRIOR_SD * PRIOR_SD + s2);
    }
    w.clamp(0.0, 1.0)
}

/// The trust of a request with `keyframes` (sorted by frame), from `predicted`: per
/// hidden frame, the model's pose there when generated from the other keyframes; 1
/// with none.
pub fn trust_of(keyframes: &[Keyframe], predicted: &[(usize, Pose)]) -> f64 {
    let (mut model, mut lerp, mut given) = (Vec::new(), Vec::new(), Vec::new());
    for (frame, pose) in predicted {
        let Some(hidden) = keyframes.iter().find(|k| k.frame == *frame) else {
            continue;
        };
        let rest: Vec<(f64, Joints)> = keyframes
            .iter()
            .filter(|k| k.frame != *frame)
            .map(|k| (k.frame as f64, to_f64(&k.joints)))
            .collect();
        if rest.is_empty() {
            continue;
        }
        lerp.push(motion::interpolate_held(&rest, *frame as f64));
        model.push(to_f64(pose));
        given.push(to_f64(&hidden.joints));
    }
    if model.is_empty() {
        return 1.0;
    }
    fit_trust(&model, &lerp, &given)
}

/// Known generated frames moved by `1 - w` toward the given frames' joints' smooth
/// interpolation (`motion::interpolate_smooth`, held beyond the ends); given frames and
/// unknown ones unchanged. Smooth, not the line [`fit_trust`] weighs the model against:
/// where the motion leans toward its keyframes the spline is nearer the real motion and
/// has no kink at each keyframe; at the hidden frames (a doubled gap) it overshoots, and
/// a fit against it trusted the model more (docs/default-model.md).
pub fn blend(joints: &mut [Joints], given: &[bool], known: &[bool], w: f64) {
    if w >= 1.0 {
        return;
    }
    let poses: Vec<(f64, Joints)> = (0..joints.len())
        .filter(|&t| given[t])
        .map(|t| (t as f64, joints[t]))
        .collect();
    if poses.is_empty() {
        return;
    }
    for t in 0..joints.len() {
        if known[t] && !given[t] {
            let l = motion::interpolate_smooth(&poses, t as f64);
            let p = &mut joints[t];
            for j in 0..JOINTS {
                for c in 0..3 {
                    p[j][c] = l[j][c] + w * (p[j][c] - l[j][c]);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(seed: u64) -> Joints {
        // a deterministic, irregular pose
        std::array::from_fn(|j| {
            std::array::from_fn(|c| {
                ((seed as f64 + 1.3) * (j as f64 + 0.7) * (c as f64 + 1.9)).sin()
            })
        })
    }

    fn to_f32(p: &Joints) -> Pose {
        std::array::from_fn(|j| std::array::from_fn(|c| p[j][c] as f32))
    }

    fn along(p: &Joints, q: &Joints, u: f64) -> Joints {
        std::array::from_fn(|j| std::array::from_fn(|c| p[j][c] + u * (q[j][c] - p[j][c])))
    }

    #[test]
    fn hidden_indices_are_all_up_to_the_cap_then_spread() {
        assert!(hidden_indices(2).is_empty());
        assert_eq!(hidden_indices(3), vec![0, 1, 2]);
        assert_eq!(hidden_indices(8), (0..8).collect::<Vec<_>>());
        assert_eq!(hidden_indices(9), vec![0, 1, 2, 3, 5, 6, 7, 8]);
        for n in 9..200 {
            let h = hidden_indices(n);
            assert_eq!(h.len(), MAX_HIDDEN);
            assert_eq!((h[0], h[MAX_HIDDEN - 1]), (0, n - 1));
            assert!(h.windows(2).all(|w| w[0] < w[1]), "{n}: {h:?}");
        }
    }

    /// A request of `frames` frames with `n` keyframes, one every `every` frames from 0.
    fn request_with(frames: usize, n: usize, every: usize) -> GenerateRequest {
        GenerateRequest {
            text: "a".into(),
            token_ids: vec![1],
            frames,
            keyframes: (0..n)
                .map(|i| Keyframe {
                    frame: every * i,
                    joints: to_f32(&pose(i as u64)),
                })
                .collect(),
            stages: 3,
            steps: 10,
            guidance: 2.0,
            seed: 7,
            samples: 2,
            want_features: true,
            want_rotations: true,
            foot_lock: true,
            stage_events: true,
            self_check: true,
            trust: vec![0.5],
        }
    }

    #[test]
    fn hidden_requests_leave_out_one_keyframe_each_with_their_own_seed() {
        let req = request_with(40, 10, 4);
        let hidden = hidden_requests(&req);
        let frames: Vec<usize> = hidden.iter().map(|(f, _)| *f).collect();
        // 10 keyframes: 8 hidden, indices 0, 1, 3, 4, 5, 6, 8, 9
        assert_eq!(frames, vec![0, 4, 12, 16, 20, 24, 32, 36]);
        for ((frame, r), i) in hidden.iter().zip(hidden_indices(10)) {
            assert_eq!(r.keyframes.len(), 9);
            assert!(r.keyframes.iter().all(|k| k.frame != *frame));
            assert_eq!(r.seed, hidden_seed(7, i));
            assert!(!r.self_check && !r.want_features && !r.want_rotations && r.trust.is_empty());
            assert!(!r.stage_events, "nobody reads a hidden job's stage events");
            assert_eq!((r.samples, r.frames, r.foot_lock), (2, 40, true));
        }
        assert!(hidden_requests(&GenerateRequest {
            keyframes: req.keyframes[..2].to_vec(),
            ..req.clone()
        })
        .is_empty());
    }

    #[test]
    fn a_window_hides_its_own_keyframes_never_its_context() {
        let req = |n: usize| GenerateRequest {
            seed: 9,
            ..request_with(80, n, 3)
        };
        // 4 context frames (0, 3, 6, 9) and 3 own keyframes (12, 15, 18): the own ones
        // are hidden, each with the seed of its own index
        let hidden = hidden_window_requests(&req(7), 4);
        let frames: Vec<usize> = hidden.iter().map(|(f, _)| *f).collect();
        assert_eq!(frames, vec![12, 15, 18]);
        for (i, (frame, r)) in hidden.iter().enumerate() {
            assert_eq!(r.keyframes.len(), 6);
            assert_eq!(r.keyframes[..4], req(7).keyframes[..4], "the context stays");
            assert!(r.keyframes.iter().all(|k| k.frame != *frame));
            assert_eq!(r.seed, hidden_seed(9, i));
            assert!(!r.stage_events && !r.want_rotations && r.trust.is_empty());
            assert!(!r.self_check && !r.want_features);
        }
        // two own keyframes after the context: too few, as in a request of one window
        assert!(hidden_window_requests(&req(6), 4).is_empty());
        // more own keyframes than MAX_HIDDEN: that many, evenly spread, the ends included
        let many: Vec<usize> = hidden_window_requests(&req(24), 4)
            .iter()
            .map(|(f, _)| *f)
            .collect();
        assert_eq!(many.len(), MAX_HIDDEN);
        assert_eq!((many[0], many[MAX_HIDDEN - 1]), (12, 69));
    }

    #[test]
    fn fit_trust_is_the_least_squares_weight_clipped() {
        let (l, m) = (pose(1), pose(2));
        let w = fit_trust(&[m], &[l], &[along(&l, &m, 0.3)]);
        assert!((w - 0.3).abs() < 1e-12, "{w}");
        assert_eq!(fit_trust(&[m], &[l], &[along(&l, &m, -1.0)]), 0.0);
        assert_eq!(fit_trust(&[m], &[l], &[along(&l, &m, 2.0)]), 1.0);
        assert_eq!(fit_trust(&[l], &[l], &[m]), 1.0);
    }

    #[test]
    fn fit_trust_shrinks_toward_the_prior_as_far_as_the_hidden_frames_disagree() {
        let (l, m) = (pose(1), pose(2));
        // Two hidden frames that agree on 0.3: no variance, the fit as it is.
        let agree = fit_trust(&[m, m], &[l, l], &[along(&l, &m, 0.3), along(&l, &m, 0.3)]);
        assert!((agree - 0.3).abs() < 1e-12, "{agree}");
        // 0.6 and 1.0 of the same size: the fit 0.8, left-out fits 1.0 and 0.6, jackknife
        // variance 1/2 (0.04 + 0.04) = 0.04, so 0.8 + (0.5 - 0.8) 0.04 / (0.16 + 0.04).
        let split = fit_trust(&[m, m], &[l, l], &[along(&l, &m, 0.6), along(&l, &m, 1.0)]);
        assert!((split - 0.74).abs() < 1e-12, "{split}");
        // Shrunk before the clip: 1.4 and 2.2 (fit 1.8, variance 0.16) give 1.8 - 1.3 / 2.
        let high = fit_trust(&[m, m], &[l, l], &[along(&l, &m, 1.4), along(&l, &m, 2.2)]);
        assert_eq!(high, 1.0);
        let wide = fit_trust(&[m, m], &[l, l], &[along(&l, &m, -0.6), along(&l, &m, 2.2)]);
        // fit 0.8, left-out fits 2.2 and -0.6, variance 1/2 (1.96 + 1.96) = 1.96.
        assert!(
            (wide - (0.8 - 0.3 * 1.96 / (0.16 + 1.96))).abs() < 1e-12,
            "{wide}"
        );
    }

    #[test]
    fn interpolation_is_linear_between_and_held_beyond() {
        let poses = [(2.0, pose(1)), (8.0, pose(2))];
        assert_eq!(motion::interpolate_held(&poses, 0.0), pose(1));
        assert_eq!(motion::interpolate_held(&poses, 11.0), pose(2));
        let mid = motion::interpolate_held(&poses, 5.0);
        let want = along(&pose(1), &pose(2), 0.5);
        for j in 0..JOINTS {
            for c in 0..3 {
                assert!((mid[j][c] - want[j][c]).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn trust_of_weighs_the_model_at_the_hidden_frames() {
        let keyframes: Vec<Keyframe> = [0usize, 6, 12, 18]
            .iter()
            .map(|&f| Keyframe {
                frame: f,
                joints: to_f32(&pose(f as u64)),
            })
            .collect();
        let rest_lerp = |f: usize| {
            let rest: Vec<(f64, Joints)> = keyframes
                .iter()
                .filter(|k| k.frame != f)
                .map(|k| (k.frame as f64, to_f64(&k.joints)))
                .collect();
            motion::interpolate_held(&rest, f as f64)
        };
        let guess = |u: f64| -> Vec<(usize, Pose)> {
            keyframes
                .iter()
                .map(|k| {
                    (
                        k.frame,
                        to_f32(&along(&rest_lerp(k.frame), &to_f64(&k.joints), u)),
                    )
                })
                .collect()
        };
        assert!((trust_of(&keyframes, &guess(1.0)) - 1.0).abs() < 1e-6);
        assert_eq!(trust_of(&keyframes, &guess(-1.0)), 0.0);
        assert!((trust_of(&keyframes, &guess(2.0)) - 0.5).abs() < 1e-6);
        assert_eq!(trust_of(&keyframes, &[]), 1.0);
    }

    #[test]
    fn blend_moves_known_generated_frames_toward_the_smooth_interpolation() {
        let orig: Vec<Joints> = (0..10).map(pose).collect();
        let mut given = vec![false; 10];
        given[2] = true;
        given[5] = true;
        given[7] = true;
        let mut known = vec![true; 10];
        known[9] = false;
        let mut j = orig.clone();
        blend(&mut j, &given, &known, 1.0);
        assert_eq!(j, orig);
        blend(&mut j, &given, &known, 0.25);
        let poses = [(2.0, orig[2]), (5.0, orig[5]), (7.0, orig[7])];
        for t in 0..10 {
            if given[t] || !known[t] {
                assert_eq!(j[t], orig[t]);
            } else {
                let want = along(
                    &motion::interpolate_smooth(&poses, t as f64),
                    &orig[t],
                    0.25,
                );
                for (a, b) in j[t].iter().flatten().zip(want.iter().flatten()) {
                    assert!((a - b).abs() < 1e-12);
                }
            }
        }
    }
}
