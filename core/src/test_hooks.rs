//! Test-only pause points. When `SDVT_TEST_PAUSE_AT` names a point, the process writes the
//! file named by `SDVT_TEST_PAUSE_MARKER` (if set) on reaching it and then waits to be killed,
//! so a crash test can kill it at exactly that point. Unset in normal use; costs one env lookup.

pub fn pause_if_requested(point: &str) {
    if std::env::var("SDVT_TEST_PAUSE_AT").as_deref() != Ok(point) {
        return;
    }
    if let Ok(marker) = std::env::var("SDVT_TEST_PAUSE_MARKER") {
        let _ = std::fs::write(marker, point);
    }
    loop {
        std::thread::sleep(std::time::Duration::from_secs(3600));
    }
}
