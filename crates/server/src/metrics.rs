//! Prometheus text-format metrics, kept with atomics and small mutexes (no registry crate).

use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Duration;

/// Error kinds counted in `wasd_errors_total{kind=...}`.
pub const ERROR_KINDS: [&str; 15] = [
    "bad_request",
    "too_large",
    "unknown_unnorm_key",
    "bad_proprio",
    "empty_instruction",
    "instruction_too_long",
    "bad_image",
    "session_required",
    "bad_session",
    "sessions_full",
    "not_found",
    "queue_full",
    "timeout",
    "policy",
    "shutting_down",
];

/// A fixed-bucket histogram.
#[derive(Debug)]
pub struct Histogram {
    bounds: Vec<f64>,
    inner: Mutex<HistState>,
}

#[derive(Debug, Default)]
struct HistState {
    counts: Vec<u64>,
    sum: f64,
    count: u64,
}

impl Histogram {
    /// A histogram with these upper bounds (ascending; `+Inf` is implicit).
    pub fn new(bounds: Vec<f64>) -> Self {
        let n = bounds.len();
        Histogram {
            bounds,
            inner: Mutex::new(HistState {
                counts: vec![0; n],
                ..Default::default()
            }),
        }
    }

    /// Records one value.
    pub fn observe(&self, v: f64) {
        let mut s = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        for (i, b) in self.bounds.iter().enumerate() {
            if v <= *b {
                s.counts[i] += 1;
            }
        }
        s.sum += v;
        s.count += 1;
    }

    /// `(count, sum)` so far.
    pub fn totals(&self) -> (u64, f64) {
        let s = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        (s.count, s.sum)
    }

    fn render(&self, out: &mut String, name: &str, help: &str) {
        let s = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} histogram");
        for (b, c) in self.bounds.iter().zip(&s.counts) {
            let _ = writeln!(out, "{name}_bucket{{le=\"{b}\"}} {c}");
        }
        let _ = writeln!(out, "{name}_bucket{{le=\"+Inf\"}} {}", s.count);
        let _ = writeln!(out, "{name}_sum {}\n{name}_count {}", s.sum, s.count);
    }
}

/// Everything `/metrics` reports.
#[derive(Debug)]
pub struct Metrics {
    /// `/act` requests received.
    pub requests: AtomicU64,
    /// `/act` requests answered with an action.
    pub ok: AtomicU64,
    errors: [AtomicU64; ERROR_KINDS.len()],
    /// Requests refused with 503 (queue full or shutting down).
    pub rejected_503: AtomicU64,
    /// Requests waiting in the queue now.
    pub queue_depth: AtomicU64,
    /// Requests a worker is decoding now.
    pub busy_workers: AtomicU64,
    /// Queued requests dropped by a worker because their client had timed out.
    pub expired_in_queue: AtomicU64,
    /// Target forward passes over all answered requests.
    pub target_passes: AtomicU64,
    /// Speculative rounds over all answered requests.
    pub rounds: AtomicU64,
    /// End-to-end `/act` latency (seconds), measured in the handler.
    pub latency: Histogram,
    /// Mean accepted length per answered request.
    pub accepted_length: Histogram,
    /// Server overhead per answered request: decode + queue wait + encode (seconds).
    pub overhead: Histogram,
    decode_ns: AtomicU64,
    queue_ns: AtomicU64,
    encode_ns: AtomicU64,
    policy_ns: AtomicU64,
    /// Sessions open now.
    pub sessions_open: AtomicU64,
    /// Sessions opened so far.
    pub sessions_opened: AtomicU64,
    /// Sessions that expired after `session_idle_s` without a request.
    pub sessions_expired: AtomicU64,
    /// Sessions ended by their client.
    pub sessions_ended: AtomicU64,
    /// Queue capacity (constant).
    pub queue_capacity: u64,
    /// Worker count (constant).
    pub workers: u64,
}

fn secs_buckets() -> Vec<f64> {
    vec![
        0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
    ]
}

impl Metrics {
    /// Empty metrics for a pool of `workers` behind a queue of `queue_capacity`.
    pub fn new(workers: usize, queue_capacity: usize) -> Self {
        Metrics {
            requests: AtomicU64::new(0),
            ok: AtomicU64::new(0),
            errors: Default::default(),
            rejected_503: AtomicU64::new(0),
            queue_depth: AtomicU64::new(0),
            busy_workers: AtomicU64::new(0),
            expired_in_queue: AtomicU64::new(0),
            target_passes: AtomicU64::new(0),
            rounds: AtomicU64::new(0),
            latency: Histogram::new(secs_buckets()),
            accepted_length: Histogram::new((1..=8).map(f64::from).collect()),
            overhead: Histogram::new(vec![
                0.00005, 0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.05, 0.1, 1.0,
            ]),
            decode_ns: AtomicU64::new(0),
            queue_ns: AtomicU64::new(0),
            encode_ns: AtomicU64::new(0),
            policy_ns: AtomicU64::new(0),
            sessions_open: AtomicU64::new(0),
            sessions_opened: AtomicU64::new(0),
            sessions_expired: AtomicU64::new(0),
            sessions_ended: AtomicU64::new(0),
            queue_capacity: queue_capacity as u64,
            workers: workers as u64,
        }
    }

    /// Counts one error of `kind` (one of [`ERROR_KINDS`]).
    pub fn error(&self, kind: &str) {
        if let Some(i) = ERROR_KINDS.iter().position(|k| *k == kind) {
            self.errors[i].fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Errors of `kind` so far.
    pub fn errors_of(&self, kind: &str) -> u64 {
        ERROR_KINDS
            .iter()
            .position(|k| *k == kind)
            .map_or(0, |i| self.errors[i].load(Ordering::Relaxed))
    }

    /// Records the parts of one answered request.
    pub fn record_parts(
        &self,
        decode: Duration,
        queue: Duration,
        policy: Duration,
        encode: Duration,
    ) {
        let ns = |d: Duration| d.as_nanos().min(u64::MAX as u128) as u64;
        self.decode_ns.fetch_add(ns(decode), Ordering::Relaxed);
        self.queue_ns.fetch_add(ns(queue), Ordering::Relaxed);
        self.policy_ns.fetch_add(ns(policy), Ordering::Relaxed);
        self.encode_ns.fetch_add(ns(encode), Ordering::Relaxed);
        self.overhead
            .observe((decode + queue + encode).as_secs_f64());
    }

    /// The Prometheus text exposition.
    pub fn render(&self) -> String {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let mut o = String::new();
        let mut line = |name: &str, kind: &str, help: &str, v: u64| {
            let _ = writeln!(o, "# HELP {name} {help}\n# TYPE {name} {kind}\n{name} {v}");
        };
        line(
            "wasd_requests_total",
            "counter",
            "POST /act requests received.",
            g(&self.requests),
        );
        line(
            "wasd_responses_ok_total",
            "counter",
            "POST /act requests answered with an action.",
            g(&self.ok),
        );
        line(
            "wasd_rejected_503_total",
            "counter",
            "Requests refused with 503 (queue full or shutting down).",
            g(&self.rejected_503),
        );
        line(
            "wasd_queue_depth",
            "gauge",
            "Requests waiting for a worker.",
            g(&self.queue_depth),
        );
        line(
            "wasd_queue_capacity",
            "gauge",
            "Queue bound; past it requests get 503.",
            self.queue_capacity,
        );
        line(
            "wasd_workers",
            "gauge",
            "Policy workers (one ONNX Runtime session set each).",
            self.workers,
        );
        line(
            "wasd_busy_workers",
            "gauge",
            "Workers decoding an action now.",
            g(&self.busy_workers),
        );
        line(
            "wasd_expired_in_queue_total",
            "counter",
            "Queued requests dropped because their client timed out (504).",
            g(&self.expired_in_queue),
        );
        line(
            "wasd_target_passes_total",
            "counter",
            "Target forward passes (prefill included) over answered requests.",
            g(&self.target_passes),
        );
        line(
            "wasd_rounds_total",
            "counter",
            "Verification rounds over answered requests.",
            g(&self.rounds),
        );
        line(
            "wasd_sessions_open",
            "gauge",
            "Sessions (episodes) open now.",
            g(&self.sessions_open),
        );
        line(
            "wasd_sessions_opened_total",
            "counter",
            "Sessions opened.",
            g(&self.sessions_opened),
        );
        line(
            "wasd_sessions_expired_total",
            "counter",
            "Sessions expired after session_idle_s without a request.",
            g(&self.sessions_expired),
        );
        line(
            "wasd_sessions_ended_total",
            "counter",
            "Sessions ended by their client (POST /session/end).",
            g(&self.sessions_ended),
        );
        let _ = writeln!(o, "# HELP wasd_errors_total Failed /act requests by kind.\n# TYPE wasd_errors_total counter");
        for (k, c) in ERROR_KINDS.iter().zip(&self.errors) {
            let _ = writeln!(o, "wasd_errors_total{{kind=\"{k}\"}} {}", g(c));
        }
        let _ = writeln!(o, "# HELP wasd_time_seconds_total Time of answered requests by part (decode, queue, policy, encode).\n# TYPE wasd_time_seconds_total counter");
        for (k, a) in [
            ("decode", &self.decode_ns),
            ("queue", &self.queue_ns),
            ("policy", &self.policy_ns),
            ("encode", &self.encode_ns),
        ] {
            let _ = writeln!(
                o,
                "wasd_time_seconds_total{{part=\"{k}\"}} {}",
                g(a) as f64 * 1e-9
            );
        }
        self.latency.render(
            &mut o,
            "wasd_request_duration_seconds",
            "POST /act latency in the server (body read to answer).",
        );
        self.accepted_length.render(
            &mut o,
            "wasd_accepted_length",
            "Mean accepted length per answered request (1 = autoregressive).",
        );
        self.overhead.render(
            &mut o,
            "wasd_server_overhead_seconds",
            "Per-request server overhead: request decode + queue wait + answer encode.",
        );
        o
    }
}
