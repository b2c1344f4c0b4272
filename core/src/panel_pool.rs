//! A helper thread that takes a share of the large matrix products of a dense step.
//!
//! At batch 1 a dense step ([`crate::protocol::DenseModel`]) is bound by reading its weights
//! (about 4.7 MB for the SDVT-LW paper model), and two cores read them nearly twice as fast.
//! The caller engages the helper for one forward ([`engage`], through
//! [`crate::protocol::DenseModel::with_helper`]): the helper wakes, and while the forward lasts
//! both threads claim panels of each large product; when it ends the helper goes back to sleep,
//! so it takes no CPU between steps (OpenMP's workers spin there, taking the CPU from the
//! transport and the client). It is for steps at rest: under load the other CPUs have other
//! work. One caller at a time has the helper; others compute alone.
//!
//! Handing over a product: the caller publishes the job and opens it (an odd `task_seq`),
//! claims panels until none is left, closes it (`task_seq` + 1) and waits while the helper is
//! still inside that job (`busy_seq`). The helper joins a job only by announcing it in
//! `busy_seq` and then finding it still open, so it never reads a job its caller has finished.

use crate::nets::PanelJob;
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicPtr, AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard, OnceLock};
use std::thread::Thread;

/// Products with fewer panels than this are not worth handing over.
const MIN_SHARED_PANELS: usize = 8;

struct Pool {
    /// Held by the caller that has the helper engaged.
    owner: Mutex<()>,
    active: AtomicBool,
    /// Odd while a job is open.
    task_seq: AtomicU64,
    task: AtomicPtr<()>,
    /// The open job the helper has joined (0: none).
    busy_seq: AtomicU64,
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
            task_seq: AtomicU64::new(0),
            task: AtomicPtr::new(std::ptr::null_mut()),
            busy_seq: AtomicU64::new(0),
            helper: handle.thread().clone(),
        }));
        tx.send(pool).ok()?;
        Some(pool)
    })
}

fn helper_loop(pool: &'static Pool) {
    let mut last = 0;
    loop {
        if !pool.active.load(Ordering::Acquire) {
            std::thread::park();
            continue;
        }
        let seq = pool.task_seq.load(Ordering::SeqCst);
        if seq % 2 == 1 && seq != last {
            last = seq;
            pool.busy_seq.store(seq, Ordering::SeqCst);
            // Cleared however the job ends, so that its caller never waits for a dead helper.
            let _leave = Leave(&pool.busy_seq);
            if pool.task_seq.load(Ordering::SeqCst) == seq {
                let job = pool.task.load(Ordering::SeqCst) as *const PanelJob<'static>;
                // SAFETY: the job was published before `task_seq` became `seq`, and its caller
                // keeps it alive until `busy_seq` no longer holds `seq` (see the module docs).
                unsafe { &*job }.work();
            }
        } else {
            std::hint::spin_loop();
        }
    }
}

struct Leave<'a>(&'a AtomicU64);

impl Drop for Leave<'_> {
    fn drop(&mut self) {
        self.0.store(0, Ordering::SeqCst);
    }
}

/// Has the helper for as long as it lives (when the helper is free).
pub(crate) struct Engaged {
    owner: Option<MutexGuard<'static, ()>>,
}

/// Engage the helper for the forward that follows (until the returned guard drops).
pub(crate) fn engage() -> Engaged {
    let owner = pool().and_then(|pool| {
        let guard = pool.owner.try_lock().ok()?;
        pool.active.store(true, Ordering::Release);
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
                pool.active.store(false, Ordering::Release);
            }
        }
    }
}

/// Compute a product's panels, sharing them with the helper when this thread has it engaged
/// and the product is large.
pub(crate) fn share(job: &PanelJob) {
    let pool = match pool() {
        Some(pool) if job.total >= MIN_SHARED_PANELS && ENGAGED.with(Cell::get) => pool,
        _ => return job.work(),
    };
    let open = pool.task_seq.load(Ordering::SeqCst) + 1;
    pool.task.store(job as *const PanelJob as *mut (), Ordering::SeqCst);
    pool.task_seq.store(open, Ordering::SeqCst);
    job.work();
    pool.task_seq.store(open + 1, Ordering::SeqCst);
    while pool.busy_seq.load(Ordering::SeqCst) == open {
        std::hint::spin_loop();
    }
}
