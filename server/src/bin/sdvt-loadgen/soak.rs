//! `sdvt-loadgen --soak SECONDS`: a long run of steady traffic (docs/serving.md, "Soak"):
//! `--idle-sessions` idle sessions opened first and left alone, then `--soak-sessions`
//! sessions each stepping in a closed loop on its own StepStream for the whole time. Every
//! `--soak-interval` seconds it prints (and records) the steps/s, the round trips' p50, p99 and
//! maximum, the server's RSS and the errors so far. A stream that fails is counted and
//! reopened as a new session, so that one error does not end the run. At the end it checks
//! that a sample of the idle sessions still exists and whether the RSS stayed flat.

use crate::traffic::{open_idle_sessions, percentile, rss_kib, Streamer};
use crate::Client;
use sdvt_server::proto::GetSessionRequest;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

pub struct SoakOptions {
    pub seconds: f64,
    pub streaming: usize,
    pub idle: usize,
    pub interval: f64,
}

/// The RSS may grow by this fraction from the first interval to the last and still count as
/// flat (allocator arenas settle during the first minutes).
const FLAT_GROWTH: f64 = 0.05;
/// Idle sessions looked up at the end.
const IDLE_SAMPLE: usize = 200;

/// One streaming session's loop: step, time each round trip, reopen after an error.
async fn stream_loop(
    mut client: Client,
    seed: u64,
    times: Arc<Mutex<Vec<f32>>>,
    errors: Arc<AtomicU64>,
    first_errors: Arc<Mutex<Vec<String>>>,
    stop: Arc<AtomicBool>,
) {
    let mut reopened = 0u64;
    while !stop.load(Ordering::Relaxed) {
        let result = async {
            let mut streamer = Streamer::open(&mut client, seed + reopened * 1_000_000).await?;
            while !stop.load(Ordering::Relaxed) {
                let start = Instant::now();
                streamer.step().await?;
                times.lock().unwrap().push(start.elapsed().as_secs_f32() * 1e3);
            }
            anyhow::Ok(())
        }
        .await;
        if let Err(e) = result {
            errors.fetch_add(1, Ordering::Relaxed);
            {
                let mut first = first_errors.lock().unwrap();
                if first.len() < 5 {
                    first.push(format!("{e:#}"));
                }
            }
            reopened += 1;
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
}

fn millis_summary(sorted: &[f32]) -> (f64, f64, f64) {
    let as_f64: Vec<f64> = sorted.iter().map(|&t| t as f64).collect();
    if as_f64.is_empty() {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    (percentile(&as_f64, 0.5), percentile(&as_f64, 0.99), *as_f64.last().unwrap())
}

pub async fn soak(
    clients: &[Client],
    control: &mut Client,
    pid: Option<u32>,
    options: &SoakOptions,
) -> anyhow::Result<serde_json::Value> {
    let rss_mb = || pid.and_then(|p| rss_kib(p).ok()).map(|kib| kib as f64 * 1024.0 / 1e6);
    println!("soak: opening {} idle sessions", options.idle);
    let idle = open_idle_sessions(clients, options.idle).await?;
    println!(
        "soak: {} streaming sessions for {:.0} s beside them (RSS {:.1} MB)",
        options.streaming,
        options.seconds,
        rss_mb().unwrap_or(f64::NAN)
    );
    let stop = Arc::new(AtomicBool::new(false));
    let errors = Arc::new(AtomicU64::new(0));
    let first_errors = Arc::new(Mutex::new(Vec::new()));
    let mut buffers = Vec::new();
    let mut tasks = Vec::new();
    for i in 0..options.streaming {
        let times = Arc::new(Mutex::new(Vec::new()));
        buffers.push(times.clone());
        let client = clients[i % clients.len()].clone();
        let (errors, first_errors, stop) = (errors.clone(), first_errors.clone(), stop.clone());
        tasks.push(tokio::spawn(stream_loop(client, i as u64, times, errors, first_errors, stop)));
    }
    println!(
        "{:>7} {:>10} {:>9} {:>9} {:>9} {:>9} {:>7}",
        "t (s)", "steps/s", "p50 ms", "p99 ms", "max ms", "RSS MB", "errors"
    );
    let start = Instant::now();
    let mut all: Vec<f32> = Vec::new();
    let mut intervals = Vec::new();
    let mut last = Instant::now();
    while start.elapsed().as_secs_f64() < options.seconds {
        let left = options.seconds - start.elapsed().as_secs_f64();
        tokio::time::sleep(Duration::from_secs_f64(options.interval.min(left).max(0.01))).await;
        let mut interval: Vec<f32> = Vec::new();
        for buffer in &buffers {
            interval.append(&mut buffer.lock().unwrap());
        }
        let elapsed = last.elapsed().as_secs_f64();
        last = Instant::now();
        interval.sort_by(f32::total_cmp);
        let (p50, p99, max) = millis_summary(&interval);
        let rate = interval.len() as f64 / elapsed;
        let rss = rss_mb();
        let errors_so_far = errors.load(Ordering::Relaxed);
        let t = start.elapsed().as_secs_f64();
        println!(
            "{t:>7.0} {rate:>10.0} {p50:>9.3} {p99:>9.3} {max:>9.1} {:>9.1} {errors_so_far:>7}",
            rss.unwrap_or(f64::NAN)
        );
        intervals.push(serde_json::json!({
            "t_s": t, "steps_per_s": rate, "p50_ms": p50, "p99_ms": p99, "max_ms": max,
            "rss_mb": rss, "errors": errors_so_far,
        }));
        all.extend(interval);
    }
    stop.store(true, Ordering::Relaxed);
    for task in tasks {
        task.await?;
    }
    all.sort_by(f32::total_cmp);
    let (p50, p99, max) = millis_summary(&all);
    let stride = (idle.len() / IDLE_SAMPLE).max(1);
    let mut missing = 0;
    for id in idle.iter().step_by(stride) {
        if control.get_session(GetSessionRequest { session_id: id.clone() }).await.is_err() {
            missing += 1;
        }
    }
    let sampled = idle.len().div_ceil(stride);
    let rss: Vec<f64> = intervals.iter().filter_map(|i| i["rss_mb"].as_f64()).collect();
    let (first, final_rss) = (rss.first().copied(), rss.last().copied());
    let growth = first.zip(final_rss).map(|(a, b)| (b - a) / a);
    let flat = growth.is_some_and(|g| g <= FLAT_GROWTH);
    let errors = errors.load(Ordering::Relaxed);
    println!(
        "soak: {} steps in {:.0} s ({:.0} steps/s); round trip p50 {p50:.3} ms, p99 {p99:.3} ms, max {max:.1} ms; \
         errors {errors}; idle sessions missing at the end: {missing} of {sampled} looked up",
        all.len(),
        start.elapsed().as_secs_f64(),
        all.len() as f64 / start.elapsed().as_secs_f64()
    );
    match growth {
        Some(g) => println!(
            "soak: RSS {:.1} MB after the first interval, {:.1} MB at the end ({:+.1}%): {}",
            first.unwrap_or_default(),
            final_rss.unwrap_or_default(),
            100.0 * g,
            if flat { "flat" } else { "GROWING" }
        ),
        None => println!("soak: no RSS figures (the server's pid is unknown)"),
    }
    for e in first_errors.lock().unwrap().iter() {
        println!("soak: error: {e}");
    }
    Ok(serde_json::json!({
        "seconds": options.seconds,
        "streaming_sessions": options.streaming,
        "idle_sessions": options.idle,
        "steps": all.len(),
        "p50_ms": p50,
        "p99_ms": p99,
        "max_ms": max,
        "errors": errors,
        "idle_missing": missing,
        "idle_looked_up": sampled,
        "rss_growth": growth,
        "rss_flat": flat,
        "intervals": intervals,
    }))
}
