//! The helper thread that takes a share of the large matrix products of a dense step, and
//! the hand-off protocol between it and the caller ([`Handoff`]); the safety argument of the
//! whole is written here, once.
//!
//! At batch 1 a dense step is bound by reading its weights (about 4.7 MB for the SDVT-LW
//! paper model), and two cores read them nearly twice as fast. The caller engages the helper
//! for one forward ([`engage`], through `protocol::DenseModel::with_helper`): the helper wakes,
//! and while the forward lasts both threads claim panels of each large product; when it ends
//! the helper goes back to sleep, so it takes no CPU between steps (OpenMP's workers spin
//! there, taking the CPU from the transport and the client). It is for steps at rest: under
//! load the other CPUs have other work. One caller at a time has the helper (the `owner`
//! mutex); others compute alone.
//!
//! # The hand-off
//!
//! A [`Handoff`] is shared by one caller at a time and one helper. Its atomics:
//! * `task_seq`: written by the caller only. Odd while a job is open, even while none is;
//!   opening and closing a job each add 1, so every job has its own odd number.
//! * `task`: the open job, written by the caller before it opens the job.
//! * `next`, `helped`: the next part to claim, and how many parts the helper computed; the
//!   caller resets both before it opens the job.
//! * `busy_seq`: written by the helper only: the number of the job it has announced it is in,
//!   0 when it is in none.
//!
//! The caller ([`Handoff::share`]): (1) store `task`, reset `next` and `helped`, (2) store
//! `task_seq = open` (Release: a helper that reads `open` sees 1), (3) claim and compute parts
//! until none is left, (4) close, in a drop guard so that it also runs when (3) unwinds: store
//! `next = parts` (nothing more is claimed), store `task_seq = open + 1`, a SeqCst fence, then
//! load `busy_seq` (Acquire) until it is not `open`; (5) check that every part was computed.
//!
//! The helper ([`Handoff::serve_once`]): (a) load `task_seq` (Acquire); if it is odd and not
//! the job it last served: (b) store `busy_seq = seq`, a SeqCst fence, (c) load `task_seq`
//! again and only if it is still `seq`, load `task` and claim and compute parts until none is
//! left, then store `helped`; (d) store `busy_seq = 0` (Release).
//!
//! Why the helper never touches a job after its `share` returned: each side stores, fences
//! and then loads the variable the other side stores (Dekker's pattern). The two SeqCst
//! fences are totally ordered. If the caller's fence comes first, the helper's load (c) sees
//! the job closed (or a later number) and it never reads `task` nor the job. If the helper's
//! fence comes first, the caller's load (4) sees `busy_seq = open` or a later value; the only
//! later value before `share` returns is the 0 of (d), whose Release store the caller's
//! Acquire load reads, so everything the helper did in the job happens before `share`
//! returns. Without the fences both loads could read the old values (store buffering), and
//! the caller could return while the helper runs the job on the caller's stack. Each part is
//! claimed by one `fetch_add` on `next`, so exactly one thread computes it.
//!
//! Unwinding. On the caller's side a panic inside (3) runs the guard of (4): the job is
//! closed and the caller waits for the helper before its stack frame (which holds the job)
//! goes; the panic then goes on to whoever catches it (the server contains a failed forward
//! pass). On the helper's side a panic inside a part is caught in (c), so (d) always runs
//! and the helper thread lives on to serve later jobs; the parts it claimed are then not
//! counted in `helped`, and the caller's check (5) panics, naming the helper, instead of
//! returning a product with columns missing. The `owner` mutex only serialises callers, so
//! its poisoning by a caller that unwound is ignored.
//!
//! `loom_checks` below (`cargo test --release -p sdvt-core --features loom --lib
//! dense::helper::loom_checks`; docs/design.md, "Dense step") model-checks this protocol under
//! the C11 memory model: a caller sharing consecutive jobs with a helper, every access of the
//! helper to a job ordered before `share` returned (or unwound), every part computed exactly
//! once. Removing either fence, making the caller's load of `busy_seq` Relaxed, or letting the
//! guard of (4) skip its work while unwinding, makes loom report a concurrent access to the
//! job within seconds (checked by hand: the protocol has no switch for it, so the experiment
//! is not a test; with the last change the std test below crashes too).

use super::kernels::PanelJob;
use std::cell::Cell;
use std::sync::atomic::AtomicBool;
use std::sync::atomic::Ordering::{Acquire, Relaxed, Release, SeqCst};
use std::sync::{Mutex, MutexGuard, OnceLock, TryLockError};
use std::thread::Thread;

#[cfg(feature = "loom")]
use loom::{
    hint::spin_loop,
    sync::atomic::{fence, AtomicPtr, AtomicU64, AtomicUsize},
};
#[cfg(not(feature = "loom"))]
use std::{
    hint::spin_loop,
    sync::atomic::{fence, AtomicPtr, AtomicU64, AtomicUsize},
};

/// A job whose parts two threads may compute, each part on one of them.
pub(super) trait Parts: Sync {
    fn count(&self) -> usize;
    /// # Safety
    /// No other thread computes the same part at the same time.
    unsafe fn compute(&self, part: usize);
}

/// The protocol between one caller at a time and one helper (see the module docs).
pub(super) struct Handoff<J> {
    task_seq: AtomicU64,
    task: AtomicPtr<J>,
    next: AtomicUsize,
    helped: AtomicUsize,
    busy_seq: AtomicU64,
}

impl<J: Parts> Handoff<J> {
    pub(super) fn new() -> Self {
        Self {
            task_seq: AtomicU64::new(0),
            task: AtomicPtr::new(std::ptr::null_mut()),
            next: AtomicUsize::new(0),
            helped: AtomicUsize::new(0),
            busy_seq: AtomicU64::new(0),
        }
    }

    /// Compute every part of `job`, with the helper if it joins (steps 1-5 of the module docs).
    ///
    /// # Safety
    /// No other thread is inside `share` of this handoff at the same time.
    pub(super) unsafe fn share(&self, job: &J) {
        let parts = job.count();
        let open = self.task_seq.load(Relaxed) + 1;
        self.task.store(job as *const J as *mut J, Relaxed);
        self.next.store(0, Relaxed);
        self.helped.store(0, Relaxed);
        self.task_seq.store(open, Release);
        let close = Close { handoff: self, open, parts };
        let mine = self.claim(job);
        drop(close);
        let helped = self.helped.load(Relaxed);
        assert!(
            mine + helped == parts,
            "the dense helper thread panicked inside a shared product ({} of its {parts} parts missing)",
            parts - mine - helped
        );
    }

    /// One look for an open job, served if found; false when there was none to serve.
    /// `last` is the number of the job this helper served last (steps a-d of the module docs).
    pub(super) fn serve_once(&self, last: &mut u64) -> bool {
        let seq = self.task_seq.load(Acquire);
        if seq.is_multiple_of(2) || seq == *last {
            return false;
        }
        *last = seq;
        self.busy_seq.store(seq, Relaxed);
        fence(SeqCst);
        if self.task_seq.load(Relaxed) == seq {
            // SAFETY: `task` was stored before `task_seq` became `seq` (read with Acquire in
            // (a)), and its caller keeps the job alive until `busy_seq` is no longer `seq`.
            let job = unsafe { &*self.task.load(Relaxed) };
            // A panicking part is reported by the caller's check, not here: the helper must go
            // on to clear `busy_seq` whatever happened.
            if let Ok(helped) = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| self.claim(job))) {
                self.helped.store(helped, Relaxed);
            }
        }
        self.busy_seq.store(0, Release);
        true
    }

    /// Claim and compute parts until none is left; how many this thread computed.
    fn claim(&self, job: &J) -> usize {
        let mut computed = 0;
        loop {
            let part = self.next.fetch_add(1, Relaxed);
            if part >= job.count() {
                return computed;
            }
            // SAFETY: `fetch_add` gave `part` to this thread alone.
            unsafe { job.compute(part) };
            computed += 1;
        }
    }
}

/// Closes the open job and waits until the helper is out of it, however `share` ends.
struct Close<'a, J> {
    handoff: &'a Handoff<J>,
    open: u64,
    parts: usize,
}

impl<J> Drop for Close<'_, J> {
    fn drop(&mut self) {
        let handoff = self.handoff;
        handoff.next.store(self.parts, Relaxed);
        handoff.task_seq.store(self.open + 1, Relaxed);
        fence(SeqCst);
        while handoff.busy_seq.load(Acquire) == self.open {
            spin_loop();
        }
    }
}

/// Products with fewer panels than this are not worth handing over.
const MIN_SHARED_PANELS: usize = 8;

/// The handoff of the process's helper thread, with what wakes and parks it.
struct Pool {
    /// Held by the caller that has the helper engaged.
    owner: Mutex<()>,
    /// Whether the helper should look for jobs (else it parks).
    active: AtomicBool,
    handoff: Handoff<PanelJob<'static>>,
    helper: Thread,
}

static POOL: OnceLock<Option<&'static Pool>> = OnceLock::new();

thread_local! {
    static ENGAGED: Cell<bool> = const { Cell::new(false) };
}

/// The helper, started on first use; none on a machine with one CPU.
fn pool() -> Option<&'static Pool> {
    *POOL.get_or_init(|| {
        if std::thread::available_parallelism().map_or(1, |n| n.get()) < 2 {
            return None;
        }
        let (tx, rx) = std::sync::mpsc::channel::<&'static Pool>();
        let spawned = std::thread::Builder::new().name("sdvt-dense-helper".into()).spawn(move || {
            if let Ok(pool) = rx.recv() {
                helper_loop(pool);
            }
        });
        let handle = spawned.ok()?;
        let pool: &'static Pool = Box::leak(Box::new(Pool {
            owner: Mutex::new(()),
            active: AtomicBool::new(false),
            handoff: Handoff::new(),
            helper: handle.thread().clone(),
        }));
        tx.send(pool).ok()?;
        Some(pool)
    })
}

fn helper_loop(pool: &'static Pool) {
    let mut last = 0;
    loop {
        if !pool.active.load(Acquire) {
            std::thread::park();
        } else if !pool.handoff.serve_once(&mut last) {
            spin_loop();
        }
    }
}

impl Parts for PanelJob<'_> {
    fn count(&self) -> usize {
        self.panel_count()
    }

    unsafe fn compute(&self, part: usize) {
        // SAFETY: passed on from the caller.
        unsafe { self.panel(part) }
    }
}

/// Has the helper for as long as it lives (when the helper is free).
pub(crate) struct Engaged {
    owner: Option<MutexGuard<'static, ()>>,
}

/// Engage the helper for the forward that follows (until the returned guard drops).
pub(crate) fn engage() -> Engaged {
    let owner = pool().and_then(|pool| {
        let guard = match pool.owner.try_lock() {
            Ok(guard) => guard,
            // A caller unwound with the helper engaged: the mutex guards nothing but the helper.
            Err(TryLockError::Poisoned(poisoned)) => poisoned.into_inner(),
            Err(TryLockError::WouldBlock) => return None,
        };
        pool.active.store(true, Release);
        pool.helper.unpark();
        ENGAGED.with(|e| e.set(true));
        Some(guard)
    });
    Engaged { owner }
}

impl Drop for Engaged {
    fn drop(&mut self) {
        if self.owner.is_some() {
            ENGAGED.with(|e| e.set(false));
            if let Some(pool) = pool() {
                pool.active.store(false, Release);
            }
        }
    }
}

/// Compute a product's panels, sharing them with the helper when this thread has it engaged
/// and the product is large, else all on this thread.
pub(super) fn compute(job: &PanelJob) {
    match pool() {
        Some(pool) if job.panel_count() >= MIN_SHARED_PANELS && ENGAGED.with(Cell::get) => {
            // SAFETY: only the owner of the engaged helper shares (ENGAGED is set while this
            // thread holds `owner`). The lifetime is widened for the pool's type alone: the
            // helper reads the job only until `share` returns (the module docs).
            unsafe { pool.handoff.share(&*std::ptr::from_ref(job).cast::<PanelJob<'static>>()) }
        }
        // SAFETY: one thread computes every panel.
        _ => (0..job.panel_count()).for_each(|p| unsafe { job.panel(p) }),
    }
}

/// How unwinding is handled on each side, on std threads.
#[cfg(all(test, not(feature = "loom")))]
mod tests {
    use super::*;
    use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
    use std::thread::ThreadId;
    use std::time::{Duration, Instant};

    /// A job whose first part on the caller waits until the helper is inside a part; a side
    /// may be told to fail (silently: `resume_unwind` runs no panic hook).
    struct Probe {
        caller: ThreadId,
        caller_started: AtomicBool,
        caller_fails: bool,
        helper_fails: bool,
        helper_joined: AtomicBool,
        helper_inside: AtomicBool,
        computed: Vec<AtomicUsize>,
    }

    impl Probe {
        fn new(caller_fails: bool, helper_fails: bool) -> Self {
            Self {
                caller: std::thread::current().id(),
                caller_started: AtomicBool::new(false),
                caller_fails,
                helper_fails,
                helper_joined: AtomicBool::new(false),
                helper_inside: AtomicBool::new(false),
                computed: (0..16).map(|_| AtomicUsize::new(0)).collect(),
            }
        }
    }

    impl Parts for Probe {
        fn count(&self) -> usize {
            self.computed.len()
        }

        unsafe fn compute(&self, part: usize) {
            if std::thread::current().id() == self.caller {
                if !self.caller_started.swap(true, SeqCst) {
                    let deadline = Instant::now() + Duration::from_secs(20);
                    while !self.helper_joined.load(SeqCst) {
                        assert!(Instant::now() < deadline, "the helper never joined");
                        std::thread::yield_now();
                    }
                    if self.caller_fails {
                        resume_unwind(Box::new("a caller part fails"));
                    }
                }
            } else {
                self.helper_inside.store(true, SeqCst);
                self.helper_joined.store(true, SeqCst);
                if self.helper_fails {
                    resume_unwind(Box::new("a helper part fails"));
                }
                std::thread::sleep(Duration::from_millis(20));
                self.helper_inside.store(false, SeqCst);
            }
            self.computed[part].fetch_add(1, SeqCst);
        }
    }

    /// `body` with a helper thread serving `handoff` until it returns.
    fn with_helper(handoff: &Handoff<Probe>, body: impl FnOnce()) {
        let stop = AtomicBool::new(false);
        std::thread::scope(|s| {
            s.spawn(|| {
                let mut last = 0;
                while !stop.load(Acquire) {
                    if !handoff.serve_once(&mut last) {
                        std::thread::yield_now();
                    }
                }
            });
            let outcome = catch_unwind(AssertUnwindSafe(body));
            stop.store(true, Release);
            outcome.unwrap();
        });
    }

    #[test]
    fn a_caller_that_unwinds_waits_for_the_helper_to_leave_its_job() {
        let handoff = Handoff::new();
        with_helper(&handoff, || {
            let job = Probe::new(true, false);
            // SAFETY: the only caller.
            let failed = catch_unwind(AssertUnwindSafe(|| unsafe { handoff.share(&job) }));
            assert!(failed.is_err(), "the caller's panic goes on");
            assert!(!job.helper_inside.load(SeqCst), "share unwound while the helper was inside a part");
            assert_eq!(handoff.busy_seq.load(SeqCst), 0, "the helper is in no job");
        });
    }

    #[test]
    fn a_panic_in_a_helper_part_is_a_panic_of_the_caller_and_the_helper_lives_on() {
        let handoff = Handoff::new();
        with_helper(&handoff, || {
            let job = Probe::new(false, true);
            // SAFETY: the only caller.
            let failed = catch_unwind(AssertUnwindSafe(|| unsafe { handoff.share(&job) }));
            let message = failed.expect_err("parts are missing").downcast::<String>().unwrap();
            assert!(message.contains("the dense helper thread panicked"), "{message}");
            let job = Probe::new(false, false);
            // SAFETY: the only caller.
            unsafe { handoff.share(&job) };
            assert!(job.computed.iter().all(|c| c.load(SeqCst) == 1), "every part once, with the helper");
        });
    }
}

/// The model check of the hand-off (module docs): loom runs the caller and the helper
/// through every interleaving, and every value a load may read under the C11 memory model,
/// up to a bound of preemptions.
#[cfg(all(test, feature = "loom"))]
mod loom_checks {
    use super::*;
    use loom::cell::UnsafeCell;
    use loom::sync::atomic::AtomicBool;
    use loom::sync::Arc;

    /// A job as the caller holds it: its output, and whether it still exists. The caller
    /// writes both when `share` has returned, as dropping or reusing the job would, so loom
    /// fails the model on any access of the helper that is not ordered before that.
    struct Job {
        alive: UnsafeCell<bool>,
        out: Vec<UnsafeCell<u8>>,
        /// The caller's thread unwinds out of its first part.
        caller_fails: Option<loom::thread::ThreadId>,
    }

    // SAFETY: every access to the cells is checked by loom: that is the test.
    unsafe impl Sync for Job {}

    impl Parts for Job {
        fn count(&self) -> usize {
            self.out.len()
        }

        unsafe fn compute(&self, part: usize) {
            // SAFETY (both): loom checks the accesses.
            self.alive.with(|alive| assert!(unsafe { *alive }, "the helper is in a job whose share returned"));
            if self.caller_fails == Some(loom::thread::current().id()) {
                std::panic::resume_unwind(Box::new("a caller part fails"));
            }
            self.out[part].with_mut(|v| unsafe { *v += 1 });
        }
    }

    /// One caller sharing `jobs` jobs of `parts` parts, one after another, with a helper that
    /// serves until it is stopped. Returns the number of executions loom explored.
    fn check(jobs: usize, parts: usize, caller_fails: bool) -> usize {
        static EXECUTIONS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        EXECUTIONS.store(0, SeqCst);
        let mut model = loom::model::Builder::new();
        model.preemption_bound = Some(3);
        model.check(move || {
            EXECUTIONS.fetch_add(1, Relaxed);
            let handoff = Arc::new(Handoff::<Job>::new());
            let stop = Arc::new(AtomicBool::new(false));
            let helper = {
                let (handoff, stop) = (handoff.clone(), stop.clone());
                loom::thread::spawn(move || {
                    let mut last = 0;
                    while !stop.load(Acquire) {
                        if !handoff.serve_once(&mut last) {
                            loom::thread::yield_now();
                        }
                    }
                })
            };
            let caller = loom::thread::current().id();
            // Owned here, not by `share`, so that even a broken protocol reads live memory.
            let jobs: Vec<Job> = (0..jobs)
                .map(|_| Job {
                    alive: UnsafeCell::new(true),
                    out: (0..parts).map(|_| UnsafeCell::new(0)).collect(),
                    caller_fails: caller_fails.then_some(caller),
                })
                .collect();
            for job in &jobs {
                // SAFETY: the only caller.
                let shared = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| unsafe { handoff.share(job) }));
                // A failing caller goes on only when the helper took every part.
                assert!(shared.is_ok() || caller_fails);
                // SAFETY (both): loom checks the accesses.
                job.alive.with_mut(|alive| unsafe { *alive = false });
                for v in &job.out {
                    let computed = v.with_mut(|v| unsafe { *v });
                    assert!(computed == 1 || shared.is_err() && computed == 0, "a part computed {computed} times");
                }
            }
            stop.store(true, Release);
            helper.join().unwrap();
        });
        let executions = EXECUTIONS.load(SeqCst);
        eprintln!("loom: {jobs} jobs of {parts} parts, caller fails: {caller_fails}: {executions} executions");
        executions
    }

    #[test]
    fn the_helper_never_touches_a_job_after_share_returned() {
        assert!(check(2, 2, false) > 1);
        assert!(check(3, 3, false) > 1);
    }

    #[test]
    fn the_helper_never_touches_a_job_after_share_unwound() {
        assert!(check(2, 2, true) > 1);
    }
}
