//! Motions longer than the model's window, and motions of several texts: the layout of
//! a timeline in windows, each window's engine request, and the assembly of the
//! windows' results into one motion (docs/contract.md section 9).
//!
//! PMG conditions every stage on the frames obtained so far, so a window conditions
//! on the last frames of the windows before it in the same way: they are its first
//! `context` frames, given to the model like keyframes. The layout, per segment (a
//! window never mixes two texts):
//!
//! - a window holds at most `max_frames` frames: `context` frames taken from the
//!   motion so far (none in the first window) and then new ones;
//! - a window ends on a keyframe when one lies in the second half of its reach, so a
//!   keyframe is seen by the window that ends on it, with room before it;
//! - a stretch without such a keyframe is split into equal windows up to the next
//!   keyframe (or the segment's end), so no window is left with a few frames, and the
//!   window that holds the next keyframe still has at least half a window before it;
//! - a short window takes more context so that it holds the model's `min_frames`.
//!
//! The text changes at the segment boundary: the first window of a segment has the
//! new text, and its context frames (given, not generated) are the end of the
//! segment before. This module is pure; `api::pipeline` runs the windows.

use crate::motion::max_joint_error;
use crate::request::{
    GenerateRequest, GenerateResult, Keyframe, KeyframeReport, Offsets, Pose, Rotations,
    SampleResult, Segment, Timings,
};

/// Frames of context a window takes from the motion before it, at most: one second
/// (at `fps`), and no more than a quarter of the window, so most of it is new frames.
pub fn context_frames(fps: f64, max_frames: usize) -> usize {
    ((fps.round() as usize).max(1)).min((max_frames / 4).max(1))
}

/// What a layout needs of the model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shape {
    pub min_frames: usize,
    pub max_frames: usize,
    /// Context frames per window ([`context_frames`]).
    pub context: usize,
}

/// One window: timeline frames `start..start + frames`, of which the first `context`
/// are given (from the windows before) and the rest are generated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Window {
    /// 0-based index of the segment whose text the window has.
    pub segment: usize,
    pub start: usize,
    pub context: usize,
    pub frames: usize,
}

impl Window {
    /// The first frame this window adds to the timeline.
    pub fn first_new(&self) -> usize {
        self.start + self.context
    }

    pub fn end(&self) -> usize {
        self.start + self.frames
    }
}

/// Why a timeline cannot be laid out.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LayoutError {
    #[error("the first segment has {frames} frames; it must have at least the model's min_frames ({min}), since no earlier frames can fill its first window")]
    FirstTooShort { frames: usize, min: usize },
    #[error("segment {0} has no frames")]
    Empty(usize),
}

/// The windows of a timeline of `segments` (their frame counts, in order) with
/// keyframes at `keyframes` (timeline frames, sorted).
pub fn lay_out(
    segments: &[usize],
    keyframes: &[usize],
    shape: Shape,
) -> Result<Vec<Window>, LayoutError> {
    let Shape {
        min_frames,
        max_frames,
        context,
    } = shape;
    if let Some(&first) = segments.first() {
        if first < min_frames {
            return Err(LayoutError::FirstTooShort {
                frames: first,
                min: min_frames,
            });
        }
    }
    let mut windows = Vec::new();
    let mut seg_start = 0;
    for (s, &len) in segments.iter().enumerate() {
        if len == 0 {
            return Err(LayoutError::Empty(s));
        }
        let seg_end = seg_start + len;
        let mut next = seg_start; // the first frame not yet laid
        while next < seg_end {
            let ctx = context.min(next);
            let reach = (next + max_frames - ctx).min(seg_end);
            let end = if reach == seg_end {
                seg_end
            } else {
                let ahead = |k: &&usize| **k >= next && **k < seg_end;
                let half = next + (reach - next).div_ceil(2);
                let last_in_reach = keyframes
                    .iter()
                    .rev()
                    .find(|&&k| k >= next && k < reach)
                    .copied();
                match last_in_reach {
                    // end on the keyframe (it is the window's last frame)
                    Some(k) if k + 1 >= half => k + 1,
                    _ => {
                        // split the stretch up to the next keyframe evenly
                        let target = keyframes
                            .iter()
                            .filter(ahead)
                            .find(|&&k| k >= reach)
                            .map_or(seg_end, |&k| k + 1);
                        let cap = reach - next;
                        let pieces = (target - next).div_ceil(cap);
                        next + (target - next).div_ceil(pieces)
                    }
                }
            };
            // a short window takes more context, up to the frames that exist
            let ctx = ctx.max(min_frames.saturating_sub(end - next)).min(next);
            windows.push(Window {
                segment: s,
                start: next - ctx,
                context: ctx,
                frames: end - (next - ctx),
            });
            next = end;
        }
        seg_start = seg_end;
    }
    Ok(windows)
}

/// The seed of sample `sample` in window `window` (0-based): window 0's are the
/// request's own (`seed + sample`, as without a timeline); later windows are offset
/// by multiples of the 64-bit golden ratio, so no two windows share a noise stream.
pub fn window_seed(seed: u64, window: usize, sample: usize) -> u64 {
    seed.wrapping_add((window as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15))
        .wrapping_add(sample as u64)
}

/// The engine request of window `w` for one sample: one sample, the window's text,
/// its context frames (taken from `so_far`, that sample's timeline joints up to the
/// window's first new frame) and the request's keyframes that fall in its new frames,
/// as keyframes at window frame indices.
pub fn window_request(
    base: &GenerateRequest,
    segments: &[Segment],
    windows: &[Window],
    w: usize,
    sample: usize,
    so_far: &[Pose],
) -> GenerateRequest {
    let win = windows[w];
    let seg = &segments[win.segment];
    let context = (win.start..win.first_new()).map(|t| Keyframe {
        frame: t - win.start,
        joints: so_far[t],
    });
    let given = base
        .keyframes
        .iter()
        .filter(|k| k.frame >= win.first_new() && k.frame < win.end())
        .map(|k| Keyframe {
            frame: k.frame - win.start,
            joints: k.joints,
        });
    GenerateRequest {
        text: seg.text.clone(),
        token_ids: seg.token_ids.clone(),
        frames: win.frames,
        keyframes: context.chain(given).collect(),
        seed: window_seed(base.seed, w, sample),
        samples: 1,
        // the pipeline runs the window's check (selfcheck::hidden_window_requests), not
        // the engine
        self_check: false,
        trust: Vec::new(),
        ..base.clone()
    }
}

/// One sample's timeline as its windows arrive.
#[derive(Debug, Clone, Default)]
pub struct Assembly {
    pub joints: Vec<Pose>,
    pub rotations: Option<Vec<Rotations>>,
    pub offsets: Option<Vec<Offsets>>,
    pub features: Option<Vec<Vec<f32>>>,
    /// Per stage the timeline frames it produced, over all windows.
    pub stage_frames: Vec<Vec<usize>>,
    /// The lowest self-check trust of the windows so far (none: no window yet).
    pub trust: Option<f64>,
}

impl Assembly {
    /// Appends window `win`'s new frames from its result `part` (a window-sized sample).
    pub fn append(&mut self, win: &Window, part: SampleResult) {
        debug_assert_eq!(self.joints.len(), win.first_new());
        self.trust = Some(self.trust.map_or(part.trust, |t| t.min(part.trust)));
        let skip = win.context;
        self.joints.extend_from_slice(&part.joints[skip..]);
        fn extend<T: Clone>(into: &mut Option<Vec<T>>, from: Option<Vec<T>>, skip: usize) {
            if let Some(from) = from {
                into.get_or_insert_with(Vec::new)
                    .extend_from_slice(&from[skip..]);
            }
        }
        extend(&mut self.rotations, part.rotations, skip);
        extend(&mut self.offsets, part.offsets, skip);
        extend(&mut self.features, part.features, skip);
        if self.stage_frames.len() < part.stage_frames.len() {
            self.stage_frames
                .resize(part.stage_frames.len(), Vec::new());
        }
        for (k, frames) in part.stage_frames.into_iter().enumerate() {
            // the context frames are given: no stage produced them in this window
            self.stage_frames[k].extend(frames.into_iter().map(|f| f + win.start));
        }
    }

    /// The finished sample: the keyframe reports measured on the assembled joints, and
    /// the lowest trust of its windows (1 where none was checked).
    pub fn finish(self, keyframes: &[Keyframe]) -> SampleResult {
        let reports = keyframes
            .iter()
            .map(|k| KeyframeReport {
                frame: k.frame,
                max_joint_error: max_joint_error(&self.joints[k.frame], &k.joints),
            })
            .collect();
        let mut stage_frames = self.stage_frames;
        for frames in &mut stage_frames {
            frames.sort_unstable();
        }
        SampleResult {
            joints: self.joints,
            rotations: self.rotations,
            offsets: self.offsets,
            stage_frames,
            keyframes: reports,
            features: self.features,
            trust: self.trust.unwrap_or(1.0),
        }
    }
}

/// Adds one window's timings (the slowest of its samples' jobs) to `total`: queue and
/// text times add up; `stage_ms[k]` sums stage k+1 over the windows.
pub fn add_timings(total: &mut Timings, window: &[GenerateResult]) {
    let max =
        |f: &dyn Fn(&Timings) -> f64| window.iter().map(|r| f(&r.timings)).fold(0.0, f64::max);
    total.queue_ms += max(&|t| t.queue_ms);
    total.text_ms += max(&|t| t.text_ms);
    let stages = window
        .iter()
        .map(|r| r.timings.stage_ms.len())
        .max()
        .unwrap_or(0);
    if total.stage_ms.len() < stages {
        total.stage_ms.resize(stages, 0.0);
    }
    for k in 0..stages {
        total.stage_ms[k] += max(&|t| t.stage_ms.get(k).copied().unwrap_or(0.0));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SHAPE: Shape = Shape {
        min_frames: 24,
        max_frames: 196,
        context: 20,
    };

    /// Every window fits the model, windows tile the timeline in order, context comes
    /// from earlier frames of the timeline, and no window mixes segments.
    fn check(segments: &[usize], keyframes: &[usize], windows: &[Window]) {
        let total: usize = segments.iter().sum();
        let mut next = 0;
        for w in windows {
            assert!(
                w.frames <= SHAPE.max_frames && w.frames >= SHAPE.min_frames,
                "{w:?}"
            );
            assert_eq!(w.first_new(), next, "{w:?}");
            assert!(w.frames > w.context, "{w:?}");
            let seg_start: usize = segments[..w.segment].iter().sum();
            assert!(w.first_new() >= seg_start && w.end() <= seg_start + segments[w.segment]);
            next = w.end();
        }
        assert_eq!(next, total);
        // every keyframe is generated by exactly one window
        for &k in keyframes {
            assert_eq!(
                windows
                    .iter()
                    .filter(|w| k >= w.first_new() && k < w.end())
                    .count(),
                1
            );
        }
    }

    #[test]
    fn a_request_that_fits_is_one_window() {
        let w = lay_out(&[120], &[0, 119], SHAPE).unwrap();
        assert_eq!(
            w,
            vec![Window {
                segment: 0,
                start: 0,
                context: 0,
                frames: 120
            }]
        );
    }

    #[test]
    fn a_long_segment_splits_evenly() {
        let w = lay_out(&[2000], &[], SHAPE).unwrap();
        check(&[2000], &[], &w);
        assert_eq!(w[0].context, 0);
        assert!(w[1..].iter().all(|w| w.context == 20));
        let new: Vec<usize> = w.iter().map(|w| w.frames - w.context).collect();
        let (lo, hi) = (new.iter().min().unwrap(), new.iter().max().unwrap());
        assert!(hi - lo <= 20, "{new:?}");
    }

    #[test]
    fn windows_end_on_keyframes_with_room_before_them() {
        let keys = [30, 200, 700, 1500];
        let w = lay_out(&[2000], &keys, SHAPE).unwrap();
        check(&[2000], &keys, &w);
        for &k in &keys[1..] {
            let win = w
                .iter()
                .find(|w| k >= w.first_new() && k < w.end())
                .unwrap();
            assert_eq!(win.end(), k + 1, "{k} ends its window: {w:?}");
            assert!(k - win.first_new() >= 80, "room before {k}: {win:?}");
        }
    }

    #[test]
    fn segments_never_share_a_window_and_short_ones_take_more_context() {
        let segs = [100, 3, 700, 30];
        let w = lay_out(&segs, &[101, 800], SHAPE).unwrap();
        check(&segs, &[101, 800], &w);
        let short = w.iter().find(|w| w.segment == 1).unwrap();
        assert_eq!((short.start, short.context, short.frames), (79, 21, 24));
        assert_eq!(w.iter().filter(|w| w.segment == 1).count(), 1);
        let first_of_2 = w.iter().find(|w| w.segment == 2).unwrap();
        assert_eq!((first_of_2.first_new(), first_of_2.context), (103, 20));
    }

    #[test]
    fn bad_timelines_are_refused() {
        assert_eq!(
            lay_out(&[10, 100], &[], SHAPE),
            Err(LayoutError::FirstTooShort {
                frames: 10,
                min: 24
            })
        );
        assert_eq!(lay_out(&[100, 0], &[], SHAPE), Err(LayoutError::Empty(1)));
    }

    #[test]
    fn window_seeds_keep_window_zero_and_differ_elsewhere() {
        assert_eq!(window_seed(7, 0, 3), 10);
        let seeds: std::collections::BTreeSet<u64> = (0..100)
            .flat_map(|w| (0..8).map(move |s| window_seed(u64::MAX - 3, w, s)))
            .collect();
        assert_eq!(seeds.len(), 800);
    }

    #[test]
    fn window_requests_carry_context_and_their_keyframes() {
        let pose = |x: f32| -> Pose { [[x, 1.0, 0.0]; 22] };
        let base = GenerateRequest {
            text: "a".into(),
            token_ids: vec![1],
            frames: 300,
            keyframes: vec![
                Keyframe {
                    frame: 10,
                    joints: pose(1.0),
                },
                Keyframe {
                    frame: 250,
                    joints: pose(2.0),
                },
            ],
            stages: 3,
            steps: 10,
            guidance: 3.0,
            seed: 5,
            samples: 2,
            want_features: false,
            want_rotations: true,
            foot_lock: true,
            stage_events: true,
            self_check: false,
            trust: Vec::new(),
        };
        let segments = vec![Segment {
            text: "a".into(),
            token_ids: vec![1],
            frames: 300,
        }];
        let windows = lay_out(&[300], &[10, 250], SHAPE).unwrap();
        let so_far: Vec<Pose> = (0..windows[1].first_new())
            .map(|t| pose(t as f32))
            .collect();
        let r = window_request(&base, &segments, &windows, 1, 1, &so_far);
        let w = windows[1];
        assert_eq!(
            (r.frames, r.samples, r.seed),
            (w.frames, 1, window_seed(5, 1, 1))
        );
        assert_eq!(r.keyframes.len(), w.context + 1);
        assert_eq!(r.keyframes[0].joints, pose(w.start as f32));
        let last = r.keyframes.last().unwrap();
        assert_eq!((last.frame, last.joints), (250 - w.start, pose(2.0)));
    }
}
