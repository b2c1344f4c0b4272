//! Prometheus metrics through the `prometheus-client` crate (OpenMetrics text, which
//! Prometheus scrapes natively; docs/serving.md, "Metrics"). Each metric is named once, where
//! it is registered in [`Metrics::new`]; counters get their `_total` suffix from the encoder.
//! Counters and histograms are lock-free atomics; the gauges that the caller owns (sessions,
//! models) are set when the text is rendered.

use crate::errors::Code;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::Registry;
use std::sync::{LazyLock, Mutex};
use std::time::Duration;

/// The media type of the rendered text.
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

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

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct PortLabel {
    port: &'static str,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct CodeLabel {
    code: &'static str,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct ModelLabel {
    model: String,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct ModelInfoLabels {
    model: String,
    checkpoint_sha256: String,
}

/// A counter per port, both present (at 0) from the start.
pub struct PerPort([Counter; 2]);

impl PerPort {
    fn register(registry: &mut Registry, name: &str, help: &str) -> PerPort {
        let family: Family<PortLabel, Counter> = family(registry, name, help);
        PerPort(Port::ALL.map(|port| family.get_or_create(&PortLabel { port: port.label() }).clone()))
    }

    pub fn inc(&self, port: Port) {
        self.0[port.index()].inc();
    }
}

/// Observations of a duration in seconds.
pub trait ObserveDuration {
    fn observe_duration(&self, d: Duration);
}

impl ObserveDuration for Histogram {
    fn observe_duration(&self, d: Duration) {
        self.observe(d.as_secs_f64());
    }
}

const BATCH_BOUNDS: [f64; 11] = [1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0, 1024.0];
const SECONDS_BOUNDS: [f64; 17] =
    [5e-6, 1e-5, 2.5e-5, 5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25, 0.5, 1.0];

pub struct Metrics {
    pub steps_total: Counter,
    /// Steps refused because their result was not finite (the session kept its state).
    pub steps_non_finite_total: Counter,
    /// Steps left uncomputed because their client had gone (the session kept its state).
    pub steps_cancelled_total: Counter,
    /// Compositions left uncomputed (or stopped) because their client had gone.
    pub compositions_cancelled_total: Counter,
    /// Forward passes that panicked (their steps got INTERNAL, their sessions kept their state).
    pub forward_failures_total: Counter,
    pub sessions_created_total: Counter,
    pub sessions_restored_total: Counter,
    pub sessions_closed_total: Counter,
    pub sessions_expired_total: Counter,
    pub model_reloads_total: Counter,
    /// Connections open on both ports that finished their handshake (connections.rs).
    pub connections_open: Gauge,
    /// Connections closed at once because the limit was reached.
    pub connections_refused_total: PerPort,
    /// Connections closed for sending too slowly (a handshake, a request head).
    pub connections_timed_out_total: PerPort,
    /// Unfinished handshakes closed for newer connections (--max-handshakes).
    pub handshakes_evicted_total: PerPort,
    pub tls_failures_total: PerPort,
    /// Failed accepts (e.g. out of descriptors).
    pub accept_errors_total: PerPort,
    /// Steps per forward pass.
    pub batch_size: Histogram,
    /// From a step's arrival at the inference thread's queue to the start of its batch.
    pub queue_wait: Histogram,
    /// One forward pass (protocol::step of one model group).
    pub forward: Histogram,
    /// Server-side latency of a step, from its validation to its reply.
    pub step_latency: Histogram,
    errors: Family<CodeLabel, Counter>,
    active_sessions: Gauge,
    model_open_sessions: Family<ModelLabel, Gauge>,
    model_info: Family<ModelInfoLabels, Gauge>,
    /// Rendering sets the caller's gauges, then encodes: one render at a time.
    registry: Mutex<Registry>,
}

fn counter(registry: &mut Registry, name: &str, help: &str) -> Counter {
    let counter = Counter::default();
    registry.register(name, help, counter.clone());
    counter
}

fn gauge(registry: &mut Registry, name: &str, help: &str) -> Gauge {
    let gauge = Gauge::default();
    registry.register(name, help, gauge.clone());
    gauge
}

fn histogram(registry: &mut Registry, name: &str, help: &str, bounds: &[f64]) -> Histogram {
    let histogram = Histogram::new(bounds.iter().copied());
    registry.register(name, help, histogram.clone());
    histogram
}

fn family<L, M>(registry: &mut Registry, name: &str, help: &str) -> Family<L, M>
where
    Family<L, M>: prometheus_client::registry::Metric + Clone + Default,
{
    let family = Family::<L, M>::default();
    registry.register(name, help, family.clone());
    family
}

impl Metrics {
    fn new() -> Self {
        let r = &mut Registry::default();
        let metrics = Self {
            steps_total: counter(r, "sdvt_steps", "Steps answered"),
            steps_non_finite_total: counter(
                r,
                "sdvt_steps_non_finite",
                "Steps refused because the model's output was not finite (the session kept its state)",
            ),
            steps_cancelled_total: counter(
                r,
                "sdvt_steps_cancelled",
                "Steps not computed because their client had gone (the session kept its state)",
            ),
            compositions_cancelled_total: counter(
                r,
                "sdvt_compositions_cancelled",
                "Compositions not computed, or stopped, because their client had gone",
            ),
            forward_failures_total: counter(
                r,
                "sdvt_forward_failures",
                "Forward passes that failed; their steps got INTERNAL and their sessions kept their state",
            ),
            sessions_created_total: counter(r, "sdvt_sessions_created", "Sessions created"),
            sessions_restored_total: counter(r, "sdvt_sessions_restored", "Sessions restored"),
            sessions_closed_total: counter(r, "sdvt_sessions_closed", "Sessions closed"),
            sessions_expired_total: counter(r, "sdvt_sessions_expired", "Idle sessions expired"),
            model_reloads_total: counter(r, "sdvt_model_reloads", "Successful model reloads"),
            connections_open: gauge(
                r,
                "sdvt_connections_open",
                "Connections open on both ports that finished their handshake",
            ),
            connections_refused_total: PerPort::register(
                r,
                "sdvt_connections_refused",
                "Connections closed at once because their port held --max-connections",
            ),
            connections_timed_out_total: PerPort::register(
                r,
                "sdvt_connections_timed_out",
                "Connections closed for sending too slowly (a handshake or a request head)",
            ),
            handshakes_evicted_total: PerPort::register(
                r,
                "sdvt_handshakes_evicted",
                "Unfinished handshakes closed for newer connections (--max-handshakes)",
            ),
            tls_failures_total: PerPort::register(r, "sdvt_tls_failures", "Failed TLS handshakes"),
            accept_errors_total: PerPort::register(r, "sdvt_accept_errors", "Failed accepts (e.g. out of descriptors)"),
            batch_size: histogram(r, "sdvt_batch_size", "Steps per forward pass", &BATCH_BOUNDS),
            queue_wait: histogram(r, "sdvt_queue_wait_seconds", "Time a step waited for its batch", &SECONDS_BOUNDS),
            forward: histogram(r, "sdvt_forward_seconds", "Time of one batched forward pass", &SECONDS_BOUNDS),
            step_latency: histogram(r, "sdvt_step_latency_seconds", "Server-side step latency", &SECONDS_BOUNDS),
            errors: family(r, "sdvt_errors", "Errors answered, by code"),
            active_sessions: gauge(r, "sdvt_active_sessions", "Open sessions"),
            model_open_sessions: family(r, "sdvt_model_open_sessions", "Open sessions per model"),
            model_info: family(r, "sdvt_model_info", "The checkpoint each model serves"),
            registry: Mutex::new(std::mem::take(r)),
        };
        for code in Code::ALL {
            let _ = metrics.errors.get_or_create(&CodeLabel { code: code.metric_label() });
        }
        metrics
    }

    /// Count one error answered to a client.
    pub fn error(&self, code: Code) {
        self.errors.get_or_create(&CodeLabel { code: code.metric_label() }).inc();
    }

    /// The exposition text, with the gauges the caller owns: open sessions, and per model
    /// (id, checkpoint sha256, open sessions).
    pub fn render(&self, active_sessions: usize, models: &[(String, String, u64)]) -> String {
        let registry = self.registry.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        self.active_sessions.set(active_sessions as i64);
        // A model no longer served leaves no sample behind.
        self.model_open_sessions.clear();
        self.model_info.clear();
        for (id, sha256, open) in models {
            self.model_open_sessions.get_or_create(&ModelLabel { model: id.clone() }).set(*open as i64);
            let labels = ModelInfoLabels { model: id.clone(), checkpoint_sha256: sha256.clone() };
            self.model_info.get_or_create(&labels).set(1);
        }
        let mut out = String::with_capacity(8192);
        prometheus_client::encoding::text::encode(&mut out, &registry).expect("writing to a String cannot fail");
        out
    }
}

/// The process-wide metrics.
pub static METRICS: LazyLock<Metrics> = LazyLock::new(Metrics::new);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_family_is_its_help_and_type_lines_then_its_samples() {
        let metrics = Metrics::new();
        metrics.connections_refused_total.inc(Port::Http);
        metrics.connections_refused_total.inc(Port::Http);
        metrics.error(Code::NotFound);
        for v in [1.0, 3.0, 3.0, 300.0, 5000.0] {
            metrics.batch_size.observe(v);
        }
        let models = [("m".to_string(), "ab".to_string(), 3u64)];
        let out = metrics.render(7, &models);
        for expected in [
            "# HELP sdvt_active_sessions Open sessions.\n# TYPE sdvt_active_sessions gauge\nsdvt_active_sessions 7\n",
            "# TYPE sdvt_steps counter\nsdvt_steps_total 0\n",
            "# TYPE sdvt_connections_refused counter\n",
            "sdvt_connections_refused_total{port=\"grpc\"} 0\n",
            "sdvt_connections_refused_total{port=\"http\"} 2\n",
            "sdvt_errors_total{code=\"NOT_FOUND\"} 1\n",
            "sdvt_errors_total{code=\"INTERNAL\"} 0\n",
            "sdvt_batch_size_bucket{le=\"1.0\"} 1\n",
            "sdvt_batch_size_bucket{le=\"4.0\"} 3\n",
            "sdvt_batch_size_bucket{le=\"+Inf\"} 5\n",
            "sdvt_batch_size_sum 5307.0\nsdvt_batch_size_count 5\n",
            "sdvt_model_open_sessions{model=\"m\"} 3\n",
            "sdvt_model_info{model=\"m\",checkpoint_sha256=\"ab\"} 1\n",
        ] {
            assert!(out.contains(expected), "missing {expected:?} in\n{out}");
        }
        assert_eq!(out.matches("# TYPE ").count(), out.matches("# HELP ").count());
        assert!(out.ends_with("# EOF\n"), "OpenMetrics ends with # EOF");
        // A model that is no longer served leaves no sample.
        let out = metrics.render(0, &[]);
        assert!(!out.contains("model=\"m\""), "{out}");
    }
}
