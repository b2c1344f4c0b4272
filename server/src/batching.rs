//! The batching policy, as pure functions of the queue, the clock and the settings (no
//! channel, thread or clock of its own), so that every route is unit-tested here; the actor
//! in [`crate::engine`] only executes what it decides (docs/serving.md, "Determinism";
//! docs/design.md, "Session protocol").
//!
//! A step takes one of three routes:
//! * inline at rest ([`at_rest`]): no step queued or running and no other session's step
//!   finished in the last [`REST`], so the caller runs it on the dense copy itself, sparing
//!   two thread wake-ups (about 100 µs on a VM, a third of the step);
//! * a batch on the dense copy, or on libtorch ([`BatchPolicy::backend`]), formed on the
//!   inference thread by [`BatchPolicy::next`].

use std::time::{Duration, Instant};

/// A step of another session that finished this recently means several sessions are busy.
pub const REST: Duration = Duration::from_millis(1);

/// How many recent batch sizes adaptive waiting looks at.
pub const RECENT: usize = 16;

/// Whether a step of `session` may run inline: the last step to finish was its own, or
/// finished at least [`REST`] before `now`. `last_session` is 0 after a batch. (The caller
/// still claims the idle engine atomically: "no step queued or running" is not decided here.)
pub fn at_rest(last_session: usize, last_done: Duration, now: Duration, session: usize) -> bool {
    last_session == session || now.saturating_sub(last_done) >= REST
}

/// What a batch of steps runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// The generation's `DenseModel` copy: a row gets the same bits in any batch.
    Dense,
    Libtorch,
}

/// What the inference thread does next with the batch it is gathering.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Plan {
    /// Run the steps gathered so far.
    Run,
    /// Wait this long for another job (then decide again).
    Wait(Duration),
}

/// The batch being gathered.
#[derive(Debug, Clone, Copy)]
pub struct Gathering {
    /// Steps gathered so far (session creations and loads ride along but do not count).
    pub steps: usize,
    /// When the batch runs at the latest ([`BatchPolicy::deadline`]).
    pub deadline: Instant,
    /// The largest recent batch when gathering began ([`Recent::largest`]).
    pub expected: usize,
}

/// The settings batching depends on.
#[derive(Debug, Clone)]
pub struct BatchPolicy {
    pub max_batch: usize,
    pub max_wait: Duration,
    /// Stop waiting once the batch is as large as the recent ones.
    pub adaptive_wait: bool,
    /// CPU batches of at most this many steps run on the dense copy (0: never).
    pub dense_max_batch: usize,
}

impl BatchPolicy {
    /// Whether generations loaded on `device` get a dense copy (which also enables the route at
    /// rest); elsewhere than the CPU every step runs on libtorch.
    pub fn dense_copy(&self, device: tch::Device) -> bool {
        device == tch::Device::Cpu && self.dense_max_batch > 0
    }

    /// What a batch of `rows` steps of a generation runs on.
    pub fn backend(&self, has_dense: bool, rows: usize) -> Backend {
        if has_dense && rows <= self.dense_max_batch {
            Backend::Dense
        } else {
            Backend::Libtorch
        }
    }

    /// When a batch whose first job is `first` runs at the latest: `max_wait` after the first
    /// step was queued (its wait so far counts), or after `now` when the first job is not a step.
    pub fn deadline(&self, first_step_enqueued: Option<Instant>, now: Instant) -> Instant {
        first_step_enqueued.unwrap_or(now) + self.max_wait
    }

    /// Run the batch, or wait for more, once the jobs already queued have been gathered (up to
    /// `max_batch` steps). A batch without steps runs at once.
    pub fn next(&self, batch: &Gathering, now: Instant) -> Plan {
        let full = batch.steps >= self.max_batch;
        let enough = self.adaptive_wait && batch.steps >= batch.expected;
        if full || enough || batch.steps == 0 || now >= batch.deadline {
            Plan::Run
        } else {
            Plan::Wait(batch.deadline - now)
        }
    }
}

/// The sizes of the last [`RECENT`] batches (1 before there were any).
#[derive(Debug, Clone)]
pub struct Recent {
    sizes: [usize; RECENT],
    at: usize,
}

impl Default for Recent {
    fn default() -> Self {
        Self { sizes: [1; RECENT], at: 0 }
    }
}

impl Recent {
    pub fn record(&mut self, size: usize) {
        self.sizes[self.at] = size;
        self.at = (self.at + 1) % RECENT;
    }

    pub fn largest(&self) -> usize {
        self.sizes.iter().copied().max().unwrap_or(1)
    }
}

/// Split items into runs of equal keys (sorted by key, stable within a key): a batch's steps
/// (or session creations) by model generation, one forward pass each.
pub fn groups<T>(mut items: Vec<T>, key: impl Fn(&T) -> u64) -> Vec<(u64, Vec<T>)> {
    items.sort_by_key(|item| key(item));
    let mut out: Vec<(u64, Vec<T>)> = Vec::new();
    for item in items {
        let k = key(&item);
        match out.last_mut() {
            Some((last, group)) if *last == k => group.push(item),
            _ => out.push((k, vec![item])),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const US: Duration = Duration::from_micros(1);

    fn policy() -> BatchPolicy {
        BatchPolicy { max_batch: 8, max_wait: 200 * US, adaptive_wait: true, dense_max_batch: usize::MAX }
    }

    fn gathering(steps: usize, deadline: Instant, expected: usize) -> Gathering {
        Gathering { steps, deadline, expected }
    }

    #[test]
    fn a_step_runs_inline_at_rest_only() {
        let ms = Duration::from_millis(1);
        // Nothing finished yet, or long ago: at rest.
        assert!(at_rest(0, Duration::ZERO, 5 * ms, 7));
        // The session's own previous step: at rest however recent.
        assert!(at_rest(7, 5 * ms, 5 * ms, 7));
        // Another session's step (or a batch, 0) just finished: busy, queue it.
        assert!(!at_rest(9, 5 * ms, 5 * ms + 999 * US, 7));
        assert!(!at_rest(0, 5 * ms, 5 * ms, 7));
        // Exactly REST later: at rest again.
        assert!(at_rest(9, 5 * ms, 6 * ms, 7));
        // A clock read before the last step finished (another thread) is not at rest.
        assert!(!at_rest(9, 5 * ms, 4 * ms, 7));
    }

    #[test]
    fn the_deadline_counts_from_the_first_steps_enqueueing() {
        let t0 = Instant::now();
        let p = policy();
        assert_eq!(p.deadline(Some(t0), t0 + 50 * US), t0 + 200 * US);
        assert_eq!(p.deadline(None, t0 + 50 * US), t0 + 250 * US);
    }

    #[test]
    fn a_partial_batch_waits_until_its_deadline() {
        let t0 = Instant::now();
        let p = BatchPolicy { adaptive_wait: false, ..policy() };
        let b = gathering(3, t0 + 200 * US, 1);
        assert_eq!(p.next(&b, t0), Plan::Wait(200 * US));
        assert_eq!(p.next(&b, t0 + 150 * US), Plan::Wait(50 * US));
        assert_eq!(p.next(&b, t0 + 200 * US), Plan::Run);
        assert_eq!(p.next(&b, t0 + 300 * US), Plan::Run);
    }

    #[test]
    fn a_full_batch_runs_at_once() {
        let t0 = Instant::now();
        let p = BatchPolicy { adaptive_wait: false, ..policy() };
        assert_eq!(p.next(&gathering(8, t0 + 200 * US, 1), t0), Plan::Run);
        assert_eq!(p.next(&gathering(7, t0 + 200 * US, 1), t0), Plan::Wait(200 * US));
    }

    #[test]
    fn a_batch_without_steps_runs_at_once() {
        let t0 = Instant::now();
        assert_eq!(policy().next(&gathering(0, t0 + 200 * US, 1), t0), Plan::Run);
    }

    #[test]
    fn adaptive_waiting_stops_once_the_batch_is_as_large_as_recent_ones() {
        let t0 = Instant::now();
        let p = policy();
        // At rest (recent batches of 1) a lone step does not wait.
        assert_eq!(p.next(&gathering(1, t0 + 200 * US, 1), t0), Plan::Run);
        // Under load it waits until it matches the largest recent batch, or the deadline.
        assert_eq!(p.next(&gathering(3, t0 + 200 * US, 5), t0), Plan::Wait(200 * US));
        assert_eq!(p.next(&gathering(5, t0 + 200 * US, 5), t0), Plan::Run);
        assert_eq!(p.next(&gathering(3, t0 + 200 * US, 5), t0 + 200 * US), Plan::Run);
        // max_batch still caps a larger expectation.
        assert_eq!(p.next(&gathering(8, t0 + 200 * US, 20), t0), Plan::Run);
    }

    #[test]
    fn recent_sizes_forget_after_sixteen_batches() {
        let mut recent = Recent::default();
        assert_eq!(recent.largest(), 1);
        recent.record(5);
        recent.record(2);
        assert_eq!(recent.largest(), 5);
        for _ in 0..RECENT - 1 {
            recent.record(2);
        }
        assert_eq!(recent.largest(), 2);
    }

    #[test]
    fn cpu_batches_run_dense_up_to_dense_max_batch() {
        let p = policy();
        assert!(p.dense_copy(tch::Device::Cpu));
        assert_eq!(p.backend(true, 1), Backend::Dense);
        assert_eq!(p.backend(true, 256), Backend::Dense);
        let p = BatchPolicy { dense_max_batch: 16, ..policy() };
        assert_eq!(p.backend(true, 16), Backend::Dense);
        assert_eq!(p.backend(true, 17), Backend::Libtorch);
        // A generation without a dense copy always runs on libtorch.
        assert_eq!(p.backend(false, 1), Backend::Libtorch);
    }

    #[test]
    fn no_dense_copy_when_disabled_or_off_the_cpu() {
        assert!(!BatchPolicy { dense_max_batch: 0, ..policy() }.dense_copy(tch::Device::Cpu));
        // CUDA: every step runs on libtorch, none inline.
        assert!(!policy().dense_copy(tch::Device::Cuda(0)));
    }

    #[test]
    fn groups_are_runs_of_equal_keys_in_arrival_order_within_each() {
        let items = vec![(3, 'a'), (1, 'b'), (3, 'c'), (2, 'd'), (1, 'e')];
        let got = groups(items, |item| item.0);
        let expected = vec![(1, vec![(1, 'b'), (1, 'e')]), (2, vec![(2, 'd')]), (3, vec![(3, 'a'), (3, 'c')])];
        assert_eq!(got, expected);
        assert!(groups(Vec::<u64>::new(), |&k| k).is_empty());
    }
}
