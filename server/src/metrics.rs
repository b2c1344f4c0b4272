//! Prometheus metrics (text exposition format 0.0.4, written by hand): counters and
//! histograms are lock-free atomics in one process-wide registry; [`Port`] is the label of the
//! per-port connection counters.

use crate::errors::Code;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::LazyLock;
use std::time::Duration;

/// Which port a connection came to (the `port` label of the connection metrics).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Port {
    Grpc,
    Http,
}

impl Port {
    pub const ALL: [Port; 2] = [Port::Grpc, Port::Http];

    pub fn label(self) -> &'static str {
        match self {
            Port::Grpc => "grpc",
            Port::Http => "http",
        }
    }

    pub fn index(self) -> usize {
        self as usize
    }
}

/// A histogram with fixed upper bounds (non-cumulative counts, summed when rendered).
pub struct Histogram {
    bounds: &'static [f64],
    counts: Vec<AtomicU64>,
    /// The sum of observations, as f64 bits.
    sum: AtomicU64,
}

impl Histogram {
    fn new(bounds: &'static [f64]) -> Self {
        Self { bounds, counts: (0..=bounds.len()).map(|_| AtomicU64::new(0)).collect(), sum: AtomicU64::new(0) }
    }

    pub fn observe(&self, value: f64) {
        let i = self.bounds.iter().position(|&b| value <= b).unwrap_or(self.bounds.len());
        self.counts[i].fetch_add(1, Ordering::Relaxed);
        let _ = self
            .sum
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |bits| Some((f64::from_bits(bits) + value).to_bits()));
    }

    pub fn observe_duration(&self, d: Duration) {
        self.observe(d.as_secs_f64());
    }

    /// (upper bound, cumulative count) pairs, the last bound being +Inf.
    pub fn cumulative(&self) -> Vec<(f64, u64)> {
        let mut total = 0;
        let mut out = Vec::with_capacity(self.counts.len());
        for (i, c) in self.counts.iter().enumerate() {
            total += c.load(Ordering::Relaxed);
            out.push((self.bounds.get(i).copied().unwrap_or(f64::INFINITY), total));
        }
        out
    }

    pub fn count(&self) -> u64 {
        self.counts.iter().map(|c| c.load(Ordering::Relaxed)).sum()
    }

    pub fn sum(&self) -> f64 {
        f64::from_bits(self.sum.load(Ordering::Relaxed))
    }

    fn render(&self, out: &mut String, name: &str, help: &str) {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} histogram");
        for (bound, count) in self.cumulative() {
            let le = if bound.is_infinite() { "+Inf".to_string() } else { format!("{bound}") };
            let _ = writeln!(out, "{name}_bucket{{le=\"{le}\"}} {count}");
        }
        let _ = writeln!(out, "{name}_sum {}\n{name}_count {}", self.sum(), self.count());
    }
}

const BATCH_BOUNDS: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0, 1024.0];
const SECONDS_BOUNDS: &[f64] =
    &[5e-6, 1e-5, 2.5e-5, 5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25, 0.5, 1.0];

pub struct Metrics {
    pub steps_total: AtomicU64,
    /// Steps refused because their result was not finite (the session kept its state).
    pub steps_non_finite_total: AtomicU64,
    /// Steps left uncomputed because their client had gone (the session kept its state).
    pub steps_cancelled_total: AtomicU64,
    /// Compositions left uncomputed (or stopped) because their client had gone.
    pub compositions_cancelled_total: AtomicU64,
    /// Forward passes that panicked (their steps got INTERNAL, their sessions kept their state).
    pub forward_failures_total: AtomicU64,
    pub sessions_created_total: AtomicU64,
    pub sessions_restored_total: AtomicU64,
    pub sessions_closed_total: AtomicU64,
    pub sessions_expired_total: AtomicU64,
    pub model_reloads_total: AtomicU64,
    /// Connections open on both ports (connections.rs).
    pub connections_open: AtomicU64,
    /// Connections closed at once because the limit was reached, by port ([`Port::index`]).
    pub connections_refused_total: [AtomicU64; 2],
    /// Connections closed for sending too slowly (first bytes, a request head), by port.
    pub connections_timed_out_total: [AtomicU64; 2],
    /// Failed accepts (e.g. out of descriptors), by port.
    pub accept_errors_total: [AtomicU64; 2],
    /// Steps per forward pass.
    pub batch_size: Histogram,
    /// From a step's arrival at the batcher's queue to the start of its batch.
    pub queue_wait: Histogram,
    /// One forward pass (protocol::step of one model group).
    pub forward: Histogram,
    /// Server-side latency of a step, from its validation to its reply.
    pub step_latency: Histogram,
    errors: Vec<AtomicU64>,
}

impl Metrics {
    fn new() -> Self {
        Self {
            steps_total: AtomicU64::new(0),
            steps_non_finite_total: AtomicU64::new(0),
            compositions_cancelled_total: AtomicU64::new(0),
            forward_failures_total: AtomicU64::new(0),
            steps_cancelled_total: AtomicU64::new(0),
            sessions_created_total: AtomicU64::new(0),
            sessions_restored_total: AtomicU64::new(0),
            sessions_closed_total: AtomicU64::new(0),
            sessions_expired_total: AtomicU64::new(0),
            model_reloads_total: AtomicU64::new(0),
            connections_open: AtomicU64::new(0),
            connections_refused_total: Default::default(),
            connections_timed_out_total: Default::default(),
            accept_errors_total: Default::default(),
            batch_size: Histogram::new(BATCH_BOUNDS),
            queue_wait: Histogram::new(SECONDS_BOUNDS),
            forward: Histogram::new(SECONDS_BOUNDS),
            step_latency: Histogram::new(SECONDS_BOUNDS),
            errors: Code::ALL.iter().map(|_| AtomicU64::new(0)).collect(),
        }
    }

    /// Count one error answered to a client.
    pub fn error(&self, code: Code) {
        if let Some(i) = Code::ALL.iter().position(|&c| c == code) {
            self.errors[i].fetch_add(1, Ordering::Relaxed);
        }
    }

    pub fn errors(&self, code: Code) -> u64 {
        Code::ALL.iter().position(|&c| c == code).map_or(0, |i| self.errors[i].load(Ordering::Relaxed))
    }

    /// The exposition text; `gauges` adds the values the caller owns (sessions, models).
    pub fn render(&self, active_sessions: usize, models: &[(String, String, u64)]) -> String {
        let mut out = String::with_capacity(4096);
        let counter = |out: &mut String, name: &str, help: &str, value: u64| {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} counter\n{name} {value}");
        };
        let _ = writeln!(
            out,
            "# HELP sdvt_active_sessions Open sessions.\n# TYPE sdvt_active_sessions gauge\nsdvt_active_sessions {active_sessions}"
        );
        let load = |a: &AtomicU64| a.load(Ordering::Relaxed);
        counter(&mut out, "sdvt_steps_total", "Steps answered.", load(&self.steps_total));
        counter(
            &mut out,
            "sdvt_steps_non_finite_total",
            "Steps refused because the model's output was not finite (the session kept its state).",
            load(&self.steps_non_finite_total),
        );
        counter(
            &mut out,
            "sdvt_steps_cancelled_total",
            "Steps not computed because their client had gone (the session kept its state).",
            load(&self.steps_cancelled_total),
        );
        counter(
            &mut out,
            "sdvt_compositions_cancelled_total",
            "Compositions not computed, or stopped, because their client had gone.",
            load(&self.compositions_cancelled_total),
        );
        counter(
            &mut out,
            "sdvt_forward_failures_total",
            "Forward passes that failed; their steps got INTERNAL and their sessions kept their state.",
            load(&self.forward_failures_total),
        );
        counter(&mut out, "sdvt_sessions_created_total", "Sessions created.", load(&self.sessions_created_total));
        counter(&mut out, "sdvt_sessions_restored_total", "Sessions restored.", load(&self.sessions_restored_total));
        counter(&mut out, "sdvt_sessions_closed_total", "Sessions closed.", load(&self.sessions_closed_total));
        counter(&mut out, "sdvt_sessions_expired_total", "Idle sessions expired.", load(&self.sessions_expired_total));
        counter(&mut out, "sdvt_model_reloads_total", "Successful model reloads.", load(&self.model_reloads_total));
        let _ = writeln!(
            out,
            "# HELP sdvt_connections_open Connections open on both ports.\n# TYPE sdvt_connections_open gauge\nsdvt_connections_open {}",
            load(&self.connections_open)
        );
        let by_port = |out: &mut String, name: &str, help: &str, values: &[AtomicU64; 2]| {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} counter");
            for port in Port::ALL {
                let _ = writeln!(out, "{name}{{port=\"{}\"}} {}", port.label(), load(&values[port.index()]));
            }
        };
        by_port(
            &mut out,
            "sdvt_connections_refused_total",
            "Connections closed at once because the server held --max-connections.",
            &self.connections_refused_total,
        );
        by_port(
            &mut out,
            "sdvt_connections_timed_out_total",
            "Connections closed for sending too slowly (first bytes or a request head).",
            &self.connections_timed_out_total,
        );
        by_port(
            &mut out,
            "sdvt_accept_errors_total",
            "Failed accepts (e.g. out of descriptors).",
            &self.accept_errors_total,
        );
        self.batch_size.render(&mut out, "sdvt_batch_size", "Steps per forward pass.");
        self.queue_wait.render(&mut out, "sdvt_queue_wait_seconds", "Time a step waited for its batch.");
        self.forward.render(&mut out, "sdvt_forward_seconds", "Time of one batched forward pass.");
        self.step_latency.render(&mut out, "sdvt_step_latency_seconds", "Server-side step latency.");
        let _ = writeln!(out, "# HELP sdvt_errors_total Errors answered, by code.\n# TYPE sdvt_errors_total counter");
        for (i, code) in Code::ALL.iter().enumerate() {
            let _ = writeln!(out, "sdvt_errors_total{{code=\"{}\"}} {}", code.metric_label(), load(&self.errors[i]));
        }
        let _ = writeln!(
            out,
            "# HELP sdvt_model_open_sessions Open sessions per model.\n# TYPE sdvt_model_open_sessions gauge"
        );
        for (id, _, open) in models {
            let _ = writeln!(out, "sdvt_model_open_sessions{{model=\"{id}\"}} {open}");
        }
        let _ = writeln!(out, "# HELP sdvt_model_info The checkpoint each model serves.\n# TYPE sdvt_model_info gauge");
        for (id, sha, _) in models {
            let _ = writeln!(out, "sdvt_model_info{{model=\"{id}\",checkpoint_sha256=\"{sha}\"}} 1");
        }
        out
    }
}

/// The process-wide metrics.
pub static METRICS: LazyLock<Metrics> = LazyLock::new(Metrics::new);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histograms_are_cumulative_and_rendered() {
        let h = Histogram::new(BATCH_BOUNDS);
        for v in [1.0, 3.0, 3.0, 300.0, 5000.0] {
            h.observe(v);
        }
        let c = h.cumulative();
        assert_eq!(c[0], (1.0, 1));
        assert_eq!(c[2], (4.0, 3));
        assert_eq!(c.last().unwrap().1, 5);
        assert_eq!(h.sum(), 5307.0);
        let mut out = String::new();
        h.render(&mut out, "x", "help");
        assert!(out.contains("x_bucket{le=\"+Inf\"} 5"), "{out}");
        assert!(out.contains("x_count 5"));
    }
}
