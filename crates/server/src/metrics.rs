//! Prometheus metrics, kept in a `prometheus-client` registry and rendered with its Prometheus
//! text-format (0.0.4) encoder.
//!
//! Counters and gauges are the crate's own types behind [`Count`] and [`Level`], which also
//! read and add like their atomic (`fetch_add`, `load`), so the pool and the sessions count
//! with plain atomic operations.

use std::ops::Deref;
use std::sync::atomic::AtomicU64;
use std::time::Duration;

use prometheus_client::encoding::prometheus_text;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
pub use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::Registry;

/// The `Content-Type` of [`Metrics::render`]'s text.
pub const CONTENT_TYPE: &str = prometheus_text::CONTENT_TYPE;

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

/// The request parts timed in `wasd_time_seconds_total{part=...}`.
const PARTS: [&str; 4] = ["decode", "queue", "policy", "encode"];

/// One label, as `wasd_errors_total{kind}` and `wasd_time_seconds_total{part}` have.
type Label = [(&'static str, &'static str); 1];

/// A registered counter; derefs to its atomic value.
#[derive(Debug, Clone, Default)]
pub struct Count(Counter<u64, AtomicU64>);

impl Deref for Count {
    type Target = AtomicU64;
    fn deref(&self) -> &AtomicU64 {
        self.0.inner()
    }
}

/// A registered gauge; derefs to its atomic value.
#[derive(Debug, Clone, Default)]
pub struct Level(Gauge<u64, AtomicU64>);

impl Deref for Level {
    type Target = AtomicU64;
    fn deref(&self) -> &AtomicU64 {
        self.0.inner()
    }
}

/// Everything `/metrics` reports.
#[derive(Debug)]
pub struct Metrics {
    registry: Registry,
    /// `/act` requests received.
    pub requests: Count,
    /// `/act` requests answered with an action.
    pub ok: Count,
    errors: [Counter; ERROR_KINDS.len()],
    /// Requests refused with 503 (queue full or shutting down).
    pub rejected_503: Count,
    /// Requests waiting in the queue now.
    pub queue_depth: Level,
    /// Requests a worker is decoding now.
    pub busy_workers: Level,
    /// Queued requests dropped by a worker because their client had timed out.
    pub expired_in_queue: Count,
    /// Target forward passes over all answered requests.
    pub target_passes: Count,
    /// Speculative rounds over all answered requests.
    pub rounds: Count,
    /// End-to-end `/act` latency (seconds), measured in the handler.
    pub latency: Histogram,
    /// Mean accepted length per answered request.
    pub accepted_length: Histogram,
    /// Server overhead per answered request: decode + queue wait + encode (seconds).
    pub overhead: Histogram,
    times: [Counter<f64, AtomicU64>; PARTS.len()],
    /// Sessions open now.
    pub sessions_open: Level,
    /// Sessions opened so far.
    pub sessions_opened: Count,
    /// Sessions that expired after `session_idle_s` without a request.
    pub sessions_expired: Count,
    /// Sessions ended by their client.
    pub sessions_ended: Count,
    /// Queue capacity (constant).
    pub queue_capacity: u64,
    /// Worker count (constant).
    pub workers: u64,
    batch_size: StageHistograms,
    batch_wait: StageHistograms,
    /// Batched calls that failed and ran row by row instead.
    pub batch_fallbacks: Count,
}

/// The batched calls, as `stage` labels of `wasd_batch_size` and `wasd_batch_wait_seconds`.
const BATCH_STAGES: [&str; 2] = ["vision", "decoder"];
const BATCH_SIZE_BUCKETS: [f64; 8] = [1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0];
const BATCH_WAIT_BUCKETS: [f64; 9] = [
    0.00005, 0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.05,
];

fn batch_size_histogram() -> Histogram {
    Histogram::new(BATCH_SIZE_BUCKETS.iter().copied())
}

fn batch_wait_histogram() -> Histogram {
    Histogram::new(BATCH_WAIT_BUCKETS.iter().copied())
}

const SECS_BUCKETS: [f64; 14] = [
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
];
const OVERHEAD_BUCKETS: [f64; 11] = [
    0.00005, 0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.05, 0.1, 1.0,
];

/// A counter per label value of `family`, in `values`' order.
fn labelled<M: Clone, const N: usize>(
    family: &Family<Label, M>,
    key: &'static str,
    values: [&'static str; N],
) -> [M; N] {
    values.map(|v| family.get_or_create_owned(&[(key, v)]))
}

/// Registers the counter `name` (without its `_total`, which the encoder writes).
fn counter(r: &mut Registry, name: &str, help: &str) -> Count {
    let c = Count::default();
    r.register(name, help, c.0.clone());
    c
}

/// Registers the gauge `name`.
fn gauge(r: &mut Registry, name: &str, help: &str) -> Level {
    let g = Level::default();
    r.register(name, help, g.0.clone());
    g
}

/// Registers the histogram `name` with these upper bounds (`+Inf` is implicit).
fn histogram(r: &mut Registry, name: &str, help: &str, bounds: &[f64]) -> Histogram {
    let h = Histogram::new(bounds.iter().copied());
    r.register(name, help, h.clone());
    h
}

/// Registers the session gauges and counters: open now, opened, expired, ended.
fn session_metrics(r: &mut Registry) -> (Level, Count, Count, Count) {
    let open = gauge(r, "wasd_sessions_open", "Sessions (episodes) open now.");
    let opened = counter(r, "wasd_sessions_opened", "Sessions opened.");
    let expired = counter(
        r,
        "wasd_sessions_expired",
        "Sessions expired after session_idle_s without a request.",
    );
    let ended = counter(
        r,
        "wasd_sessions_ended",
        "Sessions ended by their client (POST /session/end).",
    );
    (open, opened, expired, ended)
}

/// The batcher's per-stage histograms for one label family each.
type StageHistograms = [Histogram; BATCH_STAGES.len()];

/// Registers the batcher's metrics: group sizes and waits by stage, and its fallbacks.
fn batch_metrics(r: &mut Registry) -> (StageHistograms, StageHistograms, Count) {
    let sizes =
        Family::<Label, Histogram, fn() -> Histogram>::new_with_constructor(batch_size_histogram);
    r.register(
        "wasd_batch_size",
        "Calls run as one ONNX Runtime call (cross-request batching), per group, by stage.",
        sizes.clone(),
    );
    let waits =
        Family::<Label, Histogram, fn() -> Histogram>::new_with_constructor(batch_wait_histogram);
    r.register(
        "wasd_batch_wait_seconds",
        "Time a call waited in the batcher for its group to run, per call, by stage.",
        waits.clone(),
    );
    let fallbacks = counter(
        r,
        "wasd_batch_fallbacks",
        "Batched calls that failed and were run row by row instead.",
    );
    (
        BATCH_STAGES.map(|v| sizes.get_or_create_owned(&[("stage", v)])),
        BATCH_STAGES.map(|v| waits.get_or_create_owned(&[("stage", v)])),
        fallbacks,
    )
}

impl Metrics {
    /// Empty metrics for a pool of `workers` behind a queue of `queue_capacity`.
    pub fn new(workers: usize, queue_capacity: usize) -> Self {
        let mut r = Registry::default();
        let r = &mut r;
        let requests = counter(r, "wasd_requests", "POST /act requests received.");
        let ok = counter(
            r,
            "wasd_responses_ok",
            "POST /act requests answered with an action.",
        );
        let rejected_503 = counter(
            r,
            "wasd_rejected_503",
            "Requests refused with 503 (queue full or shutting down).",
        );
        let queue_depth = gauge(r, "wasd_queue_depth", "Requests waiting for a worker.");
        let capacity = gauge(
            r,
            "wasd_queue_capacity",
            "Queue bound; past it requests get 503.",
        );
        capacity.0.set(queue_capacity as u64);
        let worker_count = gauge(
            r,
            "wasd_workers",
            "Policy workers (one ONNX Runtime session set each).",
        );
        worker_count.0.set(workers as u64);
        let busy_workers = gauge(r, "wasd_busy_workers", "Workers decoding an action now.");
        let expired_in_queue = counter(
            r,
            "wasd_expired_in_queue",
            "Queued requests dropped because their client timed out (504).",
        );
        let target_passes = counter(
            r,
            "wasd_target_passes",
            "Target forward passes (prefill included) over answered requests.",
        );
        let rounds = counter(
            r,
            "wasd_rounds",
            "Verification rounds over answered requests.",
        );
        let (sessions_open, sessions_opened, sessions_expired, sessions_ended) = session_metrics(r);
        let errors = Family::<Label, Counter>::default();
        r.register(
            "wasd_errors",
            "Failed /act requests by kind.",
            errors.clone(),
        );
        let times = Family::<Label, Counter<f64, AtomicU64>>::default();
        r.register(
            "wasd_time_seconds",
            "Time of answered requests by part (decode, queue, policy, encode).",
            times.clone(),
        );
        let latency = histogram(
            r,
            "wasd_request_duration_seconds",
            "POST /act latency in the server (body read to answer).",
            &SECS_BUCKETS,
        );
        let accepted_length = histogram(
            r,
            "wasd_accepted_length",
            "Mean accepted length per answered request (1 = autoregressive).",
            &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0],
        );
        let overhead = histogram(
            r,
            "wasd_server_overhead_seconds",
            "Per-request server overhead: request decode + queue wait + answer encode.",
            &OVERHEAD_BUCKETS,
        );
        let (batch_size, batch_wait, batch_fallbacks) = batch_metrics(r);
        Metrics {
            batch_size,
            batch_wait,
            batch_fallbacks,
            registry: std::mem::take(r),
            requests,
            ok,
            errors: labelled(&errors, "kind", ERROR_KINDS),
            rejected_503,
            queue_depth,
            busy_workers,
            expired_in_queue,
            target_passes,
            rounds,
            latency,
            accepted_length,
            overhead,
            times: labelled(&times, "part", PARTS),
            sessions_open,
            sessions_opened,
            sessions_expired,
            sessions_ended,
            queue_capacity: queue_capacity as u64,
            workers: workers as u64,
        }
    }

    /// Counts one error of `kind` (one of [`ERROR_KINDS`]).
    pub fn error(&self, kind: &str) {
        if let Some(i) = ERROR_KINDS.iter().position(|k| *k == kind) {
            self.errors[i].inc();
        }
    }

    /// Errors of `kind` so far.
    pub fn errors_of(&self, kind: &str) -> u64 {
        ERROR_KINDS
            .iter()
            .position(|k| *k == kind)
            .map_or(0, |i| self.errors[i].get())
    }

    /// Records the parts of one answered request.
    pub fn record_parts(
        &self,
        decode: Duration,
        queue: Duration,
        policy: Duration,
        encode: Duration,
    ) {
        for (c, d) in self.times.iter().zip([decode, queue, policy, encode]) {
            c.inc_by(d.as_secs_f64());
        }
        self.overhead
            .observe((decode + queue + encode).as_secs_f64());
    }

    /// Records one group the batcher ran (its size, each call's wait).
    pub fn record_batch(&self, ev: &wasd_adapters::BatchEvent<'_>) {
        let i = match ev.key {
            wasd_adapters::batch::Key::Vision => 0,
            wasd_adapters::batch::Key::Decoder { .. } => 1,
        };
        self.batch_size[i].observe(ev.waits.len() as f64);
        for w in ev.waits {
            self.batch_wait[i].observe(w.as_secs_f64());
        }
        if ev.fell_back {
            self.batch_fallbacks
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
    }

    /// The Prometheus text exposition ([`CONTENT_TYPE`]).
    pub fn render(&self) -> String {
        let mut o = String::new();
        // Writing into a `String` cannot fail.
        let _ = prometheus_text::encode(&mut o, &self.registry);
        o
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::Ordering;

    #[test]
    fn renders_todays_names_labels_and_buckets() {
        let m = Metrics::new(2, 8);
        m.requests.fetch_add(3, Ordering::Relaxed);
        m.error("timeout");
        m.error("not_a_kind");
        m.queue_depth.fetch_add(2, Ordering::SeqCst);
        m.queue_depth.fetch_sub(1, Ordering::SeqCst);
        m.record_parts(
            Duration::from_millis(1),
            Duration::from_millis(2),
            Duration::from_millis(500),
            Duration::from_millis(1),
        );
        m.latency.observe(0.7);
        let text = m.render();
        for want in [
            "# TYPE wasd_requests_total counter\nwasd_requests_total 3\n",
            "wasd_queue_depth 1\n",
            "wasd_queue_capacity 8\n",
            "wasd_workers 2\n",
            "wasd_errors_total{kind=\"timeout\"} 1\n",
            "wasd_errors_total{kind=\"bad_request\"} 0\n",
            "wasd_time_seconds_total{part=\"policy\"} 0.5\n",
            "wasd_request_duration_seconds_bucket{le=\"0.5\"} 0\n",
            "wasd_request_duration_seconds_bucket{le=\"1\"} 1\n",
            "wasd_request_duration_seconds_bucket{le=\"+Inf\"} 1\n",
            "wasd_server_overhead_seconds_bucket{le=\"0.005\"} 1\n",
            "wasd_accepted_length_bucket{le=\"8\"} 0\n",
            "wasd_sessions_ended_total 0\n",
        ] {
            assert!(text.contains(want), "lacks `{want}`:\n{text}");
        }
        assert_eq!(text.matches("# TYPE wasd_errors_total counter").count(), 1);
        assert_eq!(
            text.matches("wasd_errors_total{").count(),
            ERROR_KINDS.len()
        );
        assert_eq!(m.errors_of("timeout"), 1);
        assert!(!text.contains("_total_total"), "{text}");
    }
}
