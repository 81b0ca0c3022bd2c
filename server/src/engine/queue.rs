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
//!
//! With several workers (each its own sessions and batch, all fed from this one
//! queue), a worker also stops before a job that another worker running fewer
//! jobs could take: two clients on two workers then run one each, on two cores,
//! instead of batched on one while the other idles (on one intra-op thread a
//! call's cost grows nearly with its rows, so spreading beats batching until
//! every worker is busy). Ties are allowed, so an idle worker always may start
//! the oldest job. What is left behind is not waited for: the batch counts as
//! full for the queue delay.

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

/// Oldest-first admission of `waiting` (in queue order) next to `running`, for
/// a single worker.
#[cfg(test)]
pub(crate) fn plan(
    running: &[Footprint],
    waiting: impl IntoIterator<Item = Footprint>,
    limits: &Limits,
) -> Plan {
    plan_among(running, &[], waiting, limits)
}

/// What a batch holds, and whether one more job fits in it.
#[derive(Debug, Clone, Copy)]
struct Batch {
    jobs: usize,
    rows: usize,
    slots: usize,
}

impl Batch {
    fn of(running: &[Footprint]) -> Batch {
        Batch {
            jobs: running.len(),
            rows: running.iter().map(|f| f.rows).sum(),
            slots: running.iter().map(|f| f.slots).max().unwrap_or(0),
        }
    }

    /// The batch with `f` added, if the limits allow it.
    fn with(self, f: Footprint, limits: &Limits) -> Option<Batch> {
        if self.jobs >= limits.max_batch.max(1) {
            return None;
        }
        let (rows, slots) = (self.rows + f.rows, self.slots.max(f.slots));
        // a job alone always fits: an oversized job runs by itself
        if limits.max_cells > 0 && self.jobs > 0 && rows * slots > limits.max_cells {
            return None;
        }
        Some(Batch {
            jobs: self.jobs + 1,
            rows,
            slots,
        })
    }
}

/// Oldest-first admission of `waiting` (in queue order) next to `running`, by
/// one worker while the other workers run `others` (what each last reported).
/// It stops at the first job that does not fit, or that a worker running fewer
/// jobs could take.
pub(crate) fn plan_among(
    running: &[Footprint],
    others: &[&[Footprint]],
    waiting: impl IntoIterator<Item = Footprint>,
    limits: &Limits,
) -> Plan {
    let mut batch = Batch::of(running);
    let mut admit = 0;
    for f in waiting {
        let Some(next) = batch.with(f, limits) else {
            return Plan { admit, full: true };
        };
        let lighter = others
            .iter()
            .any(|o| o.len() < batch.jobs && Batch::of(o).with(f, limits).is_some());
        if lighter {
            return Plan { admit, full: true };
        }
        batch = next;
        admit += 1;
    }
    Plan {
        admit,
        full: batch.jobs >= limits.max_batch.max(1),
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
    fn workers_share_the_queue_evenly() {
        let l = limits(8, 0);
        let w = [fp(2, 40); 4];
        // both idle: either may start the oldest job (ties), but not a second
        // one while the other still has none
        assert_eq!(
            plan_among(&[], &[&[]], w, &l),
            Plan {
                admit: 1,
                full: true
            }
        );
        // the other took one: one more each
        assert_eq!(plan_among(&[], &[&[fp(2, 40)]], w, &l).admit, 2);
        assert_eq!(plan_among(&[fp(2, 40)], &[&[fp(2, 40)]], w, &l).admit, 1);
        // three workers, one busy: the idle two split the queue
        assert_eq!(
            plan_among(&[], &[&[fp(2, 40); 3], &[]], w, &l).admit,
            1,
            "left for the other idle worker"
        );
        // a lighter worker holds a job back only if the job fits there: with a
        // budget of 200 cells, a 50-slot job fits next to two 10-slot rows
        // (3 x 50 = 150) but not next to a job of two 90-slot rows (2 x 90 =
        // 180 now, 3 x 90 = 270 with it)
        let budget = limits(8, 200);
        let two_small = [fp(1, 10); 2];
        let job = [fp(1, 50)];
        assert_eq!(
            plan_among(&two_small, &[&[fp(2, 90)]], job, &budget).admit,
            1
        );
        assert_eq!(
            plan_among(&two_small, &[&[fp(1, 10)]], job, &budget),
            Plan {
                admit: 0,
                full: true
            }
        );
        // nobody else: the single-worker plan
        assert_eq!(plan_among(&[], &[], w, &l), plan(&[], w, &l));
    }

    #[test]
    fn a_balanced_share_starts_without_the_delay() {
        // what the balance leaves to another worker is not waited for
        let l = Limits {
            max_batch: 4,
            max_cells: 0,
            max_delay: Duration::from_secs(5),
        };
        let p = plan_among(&[], &[&[]], [fp(2, 40); 2], &l);
        assert_eq!(p.admit, 1);
        assert!(admit_now(&p, Duration::ZERO, false, &l));
        // one job and another idle worker: the batch could still grow, so it waits
        let p = plan_among(&[], &[&[]], [fp(2, 40)], &l);
        assert!(!admit_now(&p, Duration::ZERO, false, &l));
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
