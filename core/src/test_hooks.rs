//! Test-only pause points. When `SDVT_TEST_PAUSE_AT` names a point, the process writes the
//! file named by `SDVT_TEST_PAUSE_MARKER` (if set) on reaching it and then waits to be killed,
//! so a crash test can kill it at exactly that point. `SDVT_TEST_PAUSE_SKIP=n` lets the first
//! n passes through the point go by. Unset in normal use; costs one env lookup.

use std::sync::atomic::{AtomicU64, Ordering};

static PASSES: AtomicU64 = AtomicU64::new(0);

pub fn pause_if_requested(point: &str) {
    if std::env::var("SDVT_TEST_PAUSE_AT").as_deref() != Ok(point) {
        return;
    }
    let skip: u64 = std::env::var("SDVT_TEST_PAUSE_SKIP").ok().and_then(|s| s.parse().ok()).unwrap_or(0);
    if PASSES.fetch_add(1, Ordering::SeqCst) < skip {
        return;
    }
    if let Ok(marker) = std::env::var("SDVT_TEST_PAUSE_MARKER") {
        let _ = std::fs::write(marker, point);
    }
    loop {
        std::thread::sleep(std::time::Duration::from_secs(3600));
    }
}
