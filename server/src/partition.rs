//! Stage partition (paper Eq. 5-6 in the official code's form; docs/contract.md
//! section 1), shared with the Python sampler (`models/pmg/partition.py`).
//!
//! `d(i) = min_g |i - g|`, `step = ceil(max d / K)`, `stage(i) = ceil(d(i) / step)`;
//! given frames are stage 0. No given frame: every frame is stage 1. Every frame
//! given: no stage. Stages `1..=ceil(max d / step)` are all non-empty, so `K` larger
//! than `max d` just gives fewer stages.

/// The stage of each frame and the frames of each stage.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Partition {
    /// `stage_of_frame[i]`: 0 = given, 1..=n_stages = generated in that stage.
    pub stage_of_frame: Vec<usize>,
    /// `stages[k - 1]`: the frames of stage k, increasing. All non-empty.
    pub stages: Vec<Vec<usize>>,
}

impl Partition {
    /// Partition `n_frames` frames given the (0-based) given frames and `k >= 1` stages.
    /// Given frames outside `0..n_frames` are ignored; `k = 0` is treated as 1.
    pub fn new(n_frames: usize, given: &[usize], k: usize) -> Partition {
        let stage_of_frame = stage_of_frames(n_frames, given, k);
        let n_stages = stage_of_frame.iter().copied().max().unwrap_or(0);
        let mut stages = vec![Vec::new(); n_stages];
        for (i, &s) in stage_of_frame.iter().enumerate() {
            if s > 0 {
                stages[s - 1].push(i);
            }
        }
        Partition {
            stage_of_frame,
            stages,
        }
    }

    /// Number of generation stages (0 when every frame is given).
    pub fn n_stages(&self) -> usize {
        self.stages.len()
    }
}

/// Eq. 5: the distance of each frame to its nearest given frame (`None` with no given frame).
pub fn distance_to_given(n_frames: usize, given: &[usize]) -> Option<Vec<usize>> {
    let mut g: Vec<usize> = given.iter().copied().filter(|&f| f < n_frames).collect();
    if g.is_empty() {
        return None;
    }
    g.sort_unstable();
    g.dedup();
    // two sweeps: distance to the nearest given frame at or before, and at or after
    let mut d = vec![usize::MAX; n_frames];
    let mut last: Option<usize> = None;
    let mut gi = 0;
    for (i, di) in d.iter_mut().enumerate() {
        if gi < g.len() && g[gi] == i {
            last = Some(i);
            gi += 1;
        }
        if let Some(l) = last {
            *di = i - l;
        }
    }
    let mut next: Option<usize> = None;
    let mut gi = g.len();
    for i in (0..n_frames).rev() {
        if gi > 0 && g[gi - 1] == i {
            next = Some(i);
            gi -= 1;
        }
        if let Some(n) = next {
            d[i] = d[i].min(n - i);
        }
    }
    Some(d)
}

/// The stage of every frame (0 = given).
pub fn stage_of_frames(n_frames: usize, given: &[usize], k: usize) -> Vec<usize> {
    let k = k.max(1);
    match distance_to_given(n_frames, given) {
        None => vec![1; n_frames],
        Some(d) => {
            let max_d = d.iter().copied().max().unwrap_or(0);
            if max_d == 0 {
                return vec![0; n_frames];
            }
            let step = max_d.div_ceil(k);
            d.iter().map(|&di| di.div_ceil(step)).collect()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_given_frame_is_one_stage() {
        let p = Partition::new(5, &[], 3);
        assert_eq!(p.stage_of_frame, vec![1; 5]);
        assert_eq!(p.stages, vec![vec![0, 1, 2, 3, 4]]);
    }

    #[test]
    fn every_frame_given_is_no_stage() {
        let p = Partition::new(3, &[0, 1, 2], 3);
        assert_eq!(p.stage_of_frame, vec![0; 3]);
        assert_eq!(p.n_stages(), 0);
    }

    #[test]
    fn eq_5_6_single_keyframe() {
        // frames 0..10, given 3: d = 3 2 1 0 1 2 3 4 5 6; max 6, K 3 -> step 2
        let s = stage_of_frames(10, &[3], 3);
        assert_eq!(s, vec![2, 1, 1, 0, 1, 1, 2, 2, 3, 3]);
    }

    #[test]
    fn k_larger_than_max_distance_gives_fewer_nonempty_stages() {
        // given 0 and 4 in 5 frames: d = 0 1 2 1 0, max 2; K 3 -> step 1 -> stages 1, 2
        let p = Partition::new(5, &[0, 4], 3);
        assert_eq!(p.stage_of_frame, vec![0, 1, 2, 1, 0]);
        assert_eq!(p.stages, vec![vec![1, 3], vec![2]]);
        // max d = 4, K = 3 -> step 2 -> stages 1-2 only (the official code's case)
        let p = Partition::new(5, &[0], 3);
        assert_eq!(p.stage_of_frame, vec![0, 1, 1, 2, 2]);
        assert_eq!(p.n_stages(), 2);
    }

    #[test]
    fn stages_are_nonempty_and_cover_every_frame() {
        for n in 1..40 {
            for k in 1..6 {
                for given in [
                    vec![0],
                    vec![n - 1],
                    vec![n / 2],
                    vec![0, n - 1],
                    vec![n / 3, n / 2],
                ] {
                    let p = Partition::new(n, &given, k);
                    assert!(p.n_stages() <= k);
                    assert!(
                        p.stages.iter().all(|s| !s.is_empty()),
                        "n {n} k {k} {given:?}"
                    );
                    let total: usize = p.stages.iter().map(|s| s.len()).sum();
                    let mut g = given.clone();
                    g.sort_unstable();
                    g.dedup();
                    assert_eq!(total + g.len(), n);
                    for &f in &g {
                        assert_eq!(p.stage_of_frame[f], 0);
                    }
                }
            }
        }
    }

    #[test]
    fn k_one_is_a_single_stage() {
        let s = stage_of_frames(8, &[2, 5], 1);
        assert_eq!(s, vec![1, 1, 0, 1, 1, 0, 1, 1]);
    }

    #[test]
    fn out_of_range_and_duplicate_given_frames_are_ignored() {
        assert_eq!(
            stage_of_frames(4, &[1, 1, 9], 2),
            stage_of_frames(4, &[1], 2)
        );
        assert_eq!(stage_of_frames(4, &[9], 2), vec![1; 4]);
        assert!(stage_of_frames(0, &[], 2).is_empty());
    }
}
