//! Admission: which waiting jobs join the running batch, and when.
//!
//! Jobs are admitted strictly oldest first. When the oldest waiting job does not
//! fit (the batch has `max_batch` jobs, or adding it would take a denoiser call
//! over `max_cells`), nothing behind it is admitted either: a large job waits for
//! room instead of being overtaken forever by small ones. A job larger than the
//! cell budget on its own is admitted when the engine is empty, and runs alone.
//!
//! A job that could be admitted may still be held back for up to
//! `max_queue_delay` (measured from its submission) while the batch is not full,
//! so that jobs arriving close together start together (one text-encoder and one
//! FSD call, steps in lockstep). With a delay of 0 (the default) jobs are
//! admitted at the first step boundary after they arrive.

use std::time::Duration;

use super::job::Footprint;

/// The batching knobs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Limits {
    /// Jobs in the engine at most (each takes `samples x branches` rows of a call).
    pub max_batch: usize,
    /// Padded cells (`rows x target slots`) of one denoiser call at most; 0: no limit.
    pub max_cells: usize,
    /// How long a job may be held back to fill a batch.
    pub max_delay: Duration,
}

/// What admission may do now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Plan {
    /// How many jobs from the front of the queue fit.
    pub admit: usize,
    /// The batch cannot take more than that (job limit reached, or the next
    /// waiting job does not fit): waiting longer gains nothing.
    pub full: bool,
}

/// The padded cells of a denoiser call over these jobs.
#[cfg(test)]
pub(crate) fn cells(jobs: impl IntoIterator<Item = Footprint>) -> usize {
    let (rows, slots) = jobs
        .into_iter()
        .fold((0, 0), |(r, s), f| (r + f.rows, s.max(f.slots)));
    rows * slots
}

/// Oldest-first admission of `waiting` (in queue order) next to `running`.
pub(crate) fn plan(
    running: &[Footprint],
    waiting: impl IntoIterator<Item = Footprint>,
    limits: &Limits,
) -> Plan {
    let max_batch = limits.max_batch.max(1);
    let mut jobs = running.len();
    let mut rows: usize = running.iter().map(|f| f.rows).sum();
    let mut slots = running.iter().map(|f| f.slots).max().unwrap_or(0);
    let mut admit = 0;
    for f in waiting {
        if jobs >= max_batch {
            return Plan { admit, full: true };
        }
        let (r, s) = (rows + f.rows, slots.max(f.slots));
        // a job alone always fits: an oversized job runs by itself
        if limits.max_cells > 0 && jobs > 0 && r * s > limits.max_cells {
            return Plan { admit, full: true };
        }
        (rows, slots) = (r, s);
        jobs += 1;
        admit += 1;
    }
    Plan {
        admit,
        full: jobs >= max_batch,
    }
}

/// Whether to admit `plan.admit` jobs now, given how long the oldest has waited.
pub(crate) fn admit_now(
    plan: &Plan,
    oldest_waited: Duration,
    closing: bool,
    limits: &Limits,
) -> bool {
    plan.admit > 0 && (plan.full || closing || oldest_waited >= limits.max_delay)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fp(rows: usize, slots: usize) -> Footprint {
        Footprint { rows, slots }
    }

    fn limits(max_batch: usize, max_cells: usize) -> Limits {
        Limits {
            max_batch,
            max_cells,
            max_delay: Duration::ZERO,
        }
    }

    #[test]
    fn job_limit() {
        let l = limits(3, 0);
        let w = [fp(2, 40); 5];
        assert_eq!(
            plan(&[], w, &l),
            Plan {
                admit: 3,
                full: true
            }
        );
        assert_eq!(
            plan(&[fp(2, 40)], w, &l),
            Plan {
                admit: 2,
                full: true
            }
        );
        assert_eq!(
            plan(&[fp(2, 40); 3], w, &l),
            Plan {
                admit: 0,
                full: true
            }
        );
        assert_eq!(
            plan(&[], [fp(2, 40)], &l),
            Plan {
                admit: 1,
                full: false
            }
        );
        assert_eq!(
            plan(&[], [], &l),
            Plan {
                admit: 0,
                full: false
            }
        );
    }

    #[test]
    fn cell_budget_counts_padding() {
        // 2 rows x 40 + 2 rows x 100 pads to 4 x 100 = 400 cells
        assert_eq!(cells([fp(2, 40), fp(2, 100)]), 400);
        let l = limits(8, 400);
        assert_eq!(plan(&[fp(2, 40)], [fp(2, 100)], &l).admit, 1);
        let l = limits(8, 399);
        assert_eq!(
            plan(&[fp(2, 40)], [fp(2, 100)], &l),
            Plan {
                admit: 0,
                full: true
            }
        );
    }

    #[test]
    fn an_oversized_job_runs_alone() {
        let l = limits(8, 100);
        assert_eq!(
            plan(&[], [fp(16, 196), fp(2, 10)], &l),
            Plan {
                admit: 1,
                full: true
            }
        );
        assert_eq!(plan(&[fp(2, 10)], [fp(16, 196)], &l).admit, 0);
    }

    #[test]
    fn oldest_first_no_overtaking() {
        // the head does not fit next to the running job: the small jobs behind it
        // (which would fit) are not admitted past it
        let l = limits(8, 400);
        let running = [fp(2, 40)];
        let waiting = [fp(2, 196), fp(2, 40), fp(2, 40)];
        assert_eq!(
            plan(&running, waiting, &l),
            Plan {
                admit: 0,
                full: true
            }
        );
        // once the running job is gone, the head goes first
        assert_eq!(
            plan(&[], waiting, &l),
            Plan {
                admit: 1,
                full: true
            }
        );
    }

    #[test]
    fn delay_holds_a_batch_that_is_not_full() {
        let l = Limits {
            max_batch: 4,
            max_cells: 0,
            max_delay: Duration::from_millis(50),
        };
        let p = plan(&[], [fp(2, 40)], &l);
        assert!(!admit_now(&p, Duration::from_millis(10), false, &l));
        assert!(admit_now(&p, Duration::from_millis(50), false, &l));
        assert!(
            admit_now(&p, Duration::ZERO, true, &l),
            "no waiting while closing"
        );
        let full = plan(&[], [fp(2, 40); 4], &l);
        assert!(
            admit_now(&full, Duration::ZERO, false, &l),
            "a full batch starts at once"
        );
        let none = plan(&[fp(2, 40); 4], [fp(2, 40)], &l);
        assert!(!admit_now(&none, Duration::from_secs(1), false, &l));
        let zero = limits(4, 0);
        assert!(admit_now(
            &plan(&[], [fp(2, 40)], &zero),
            Duration::ZERO,
            false,
            &zero
        ));
    }
}
