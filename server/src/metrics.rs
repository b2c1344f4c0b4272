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
    /// Connections open on both ports that finished their handshake (connections.rs).
    pub connections_open: AtomicU64,
    /// Connections closed at once because the limit was reached, by port ([`Port::index`]).
    pub connections_refused_total: [AtomicU64; 2],
    /// Connections closed for sending too slowly (a handshake, a request head), by port.
    pub connections_timed_out_total: [AtomicU64; 2],
    /// Unfinished handshakes closed for newer connections (--max-handshakes), by port.
    pub handshakes_evicted_total: [AtomicU64; 2],
    /// Failed TLS handshakes, by port.
    pub tls_failures_total: [AtomicU64; 2],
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
            handshakes_evicted_total: Default::default(),
            tls_failures_total: Default::default(),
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
        let load = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let single = |value: u64| [(String::new(), value.to_string())];
        family(&mut out, "sdvt_active_sessions", "Open sessions.", "gauge", single(active_sessions as u64));
        let counters = [
            ("sdvt_steps_total", "Steps answered.", &self.steps_total),
            (
                "sdvt_steps_non_finite_total",
                "Steps refused because the model's output was not finite (the session kept its state).",
                &self.steps_non_finite_total,
            ),
            (
                "sdvt_steps_cancelled_total",
                "Steps not computed because their client had gone (the session kept its state).",
                &self.steps_cancelled_total,
            ),
            (
                "sdvt_compositions_cancelled_total",
                "Compositions not computed, or stopped, because their client had gone.",
                &self.compositions_cancelled_total,
            ),
            (
                "sdvt_forward_failures_total",
                "Forward passes that failed; their steps got INTERNAL and their sessions kept their state.",
                &self.forward_failures_total,
            ),
            ("sdvt_sessions_created_total", "Sessions created.", &self.sessions_created_total),
            ("sdvt_sessions_restored_total", "Sessions restored.", &self.sessions_restored_total),
            ("sdvt_sessions_closed_total", "Sessions closed.", &self.sessions_closed_total),
            ("sdvt_sessions_expired_total", "Idle sessions expired.", &self.sessions_expired_total),
            ("sdvt_model_reloads_total", "Successful model reloads.", &self.model_reloads_total),
        ];
        for (name, help, value) in counters {
            family(&mut out, name, help, "counter", single(load(value)));
        }
        let open = load(&self.connections_open);
        let help = "Connections open on both ports that finished their handshake.";
        family(&mut out, "sdvt_connections_open", help, "gauge", single(open));
        let per_port = [
            (
                "sdvt_connections_refused_total",
                "Connections closed at once because their port held --max-connections.",
                &self.connections_refused_total,
            ),
            (
                "sdvt_connections_timed_out_total",
                "Connections closed for sending too slowly (a handshake or a request head).",
                &self.connections_timed_out_total,
            ),
            (
                "sdvt_handshakes_evicted_total",
                "Unfinished handshakes closed for newer connections (--max-handshakes).",
                &self.handshakes_evicted_total,
            ),
            ("sdvt_tls_failures_total", "Failed TLS handshakes.", &self.tls_failures_total),
            ("sdvt_accept_errors_total", "Failed accepts (e.g. out of descriptors).", &self.accept_errors_total),
        ];
        for (name, help, values) in per_port {
            let rows = Port::ALL
                .map(|port| (format!("{{port=\"{}\"}}", port.label()), load(&values[port.index()]).to_string()));
            family(&mut out, name, help, "counter", rows);
        }
        self.batch_size.render(&mut out, "sdvt_batch_size", "Steps per forward pass.");
        self.queue_wait.render(&mut out, "sdvt_queue_wait_seconds", "Time a step waited for its batch.");
        self.forward.render(&mut out, "sdvt_forward_seconds", "Time of one batched forward pass.");
        self.step_latency.render(&mut out, "sdvt_step_latency_seconds", "Server-side step latency.");
        let errors = Code::ALL
            .iter()
            .enumerate()
            .map(|(i, code)| (format!("{{code=\"{}\"}}", code.metric_label()), load(&self.errors[i]).to_string()));
        family(&mut out, "sdvt_errors_total", "Errors answered, by code.", "counter", errors);
        let open_sessions = models.iter().map(|(id, _, open)| (format!("{{model=\"{id}\"}}"), open.to_string()));
        family(&mut out, "sdvt_model_open_sessions", "Open sessions per model.", "gauge", open_sessions);
        let info =
            models.iter().map(|(id, sha, _)| (format!("{{model=\"{id}\",checkpoint_sha256=\"{sha}\"}}"), "1".into()));
        family(&mut out, "sdvt_model_info", "The checkpoint each model serves.", "gauge", info);
        out
    }
}

/// One metric family: its HELP and TYPE lines, then a sample per (labels, value) row.
fn family(out: &mut String, name: &str, help: &str, kind: &str, rows: impl IntoIterator<Item = (String, String)>) {
    let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
    for (labels, value) in rows {
        let _ = writeln!(out, "{name}{labels} {value}");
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

    #[test]
    fn every_family_is_its_help_and_type_lines_then_its_samples() {
        let metrics = Metrics::new();
        metrics.connections_refused_total[Port::Http.index()].fetch_add(2, Ordering::Relaxed);
        let models = [("m".to_string(), "ab".to_string(), 3u64)];
        let out = metrics.render(7, &models);
        for expected in [
            "# HELP sdvt_active_sessions Open sessions.\n# TYPE sdvt_active_sessions gauge\nsdvt_active_sessions 7\n",
            "# TYPE sdvt_steps_total counter\nsdvt_steps_total 0\n# HELP sdvt_steps_non_finite_total",
            "# TYPE sdvt_connections_refused_total counter\nsdvt_connections_refused_total{port=\"grpc\"} 0\n\
             sdvt_connections_refused_total{port=\"http\"} 2\n",
            "# TYPE sdvt_model_open_sessions gauge\nsdvt_model_open_sessions{model=\"m\"} 3\n",
            "sdvt_model_info{model=\"m\",checkpoint_sha256=\"ab\"} 1\n",
        ] {
            assert!(out.contains(expected), "missing {expected:?} in\n{out}");
        }
        assert_eq!(out.matches("# TYPE ").count(), out.matches("# HELP ").count());
    }
}
