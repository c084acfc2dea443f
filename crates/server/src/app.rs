//! The HTTP side: routes, handlers, error answers, graceful shutdown.

use std::future::Future;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::{Body, Bytes};
use axum::extract::{RawQuery, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use http_body_util::BodyExt as _;
use serde_json::json;
use wasd_adapters::ProprioSpec;
use wasd_spec_loop::{ActionOutput, QueryStats};

use crate::checks::EdgeChecks;
use crate::codec::{decode_request, encode_answer};
use crate::config::ServerConfig;
use crate::metrics::Metrics;
use crate::pool::{ActError, BackendFactory, Job, JobDone, Pool, SubmitError};
use crate::session::Sessions;
use crate::{Codecs, ServerError};

/// Bodies over the limit are still read (and dropped) up to this many times the limit, so the
/// client sees the 413 instead of a reset connection; past that the connection is closed.
mod act;
use act::handle;

const DRAIN_FACTOR: usize = 4;

/// The running state: pool, metrics, settings, codecs per `unnorm_key`.
pub struct App {
    pool: Pool,
    metrics: Arc<Metrics>,
    settings: ServerConfig,
    codecs: Codecs,
    default_key: Option<String>,
    label: String,
    checks: EdgeChecks,
    sessions: Sessions,
    shutting_down: AtomicBool,
}

impl App {
    /// Starts the workers (each calls `factory` once) and returns the app.
    ///
    /// `codecs` maps every known `unnorm_key` to its codec; a request naming another key gets
    /// 400. A request naming `default_key` (or none) gets the policy's own action; another key
    /// re-decodes the same tokens with that key's codec.
    pub fn new(
        factory: BackendFactory,
        settings: ServerConfig,
        codecs: Codecs,
        default_key: Option<String>,
        label: String,
    ) -> Result<Arc<App>, ServerError> {
        App::with_proprio(factory, settings, codecs, default_key, label, None)
    }

    /// Like [`App::new`], for a target that takes a robot state: `proprio` = (the model's
    /// name, its manifest's `proprio`). Every request must then carry a `"proprio"` of
    /// `proprio.dim` finite numbers, checked before it is queued (400 otherwise). Without it
    /// ([`App::new`]) a request's `proprio` is passed to the policy as given.
    pub fn with_proprio(
        factory: BackendFactory,
        settings: ServerConfig,
        codecs: Codecs,
        default_key: Option<String>,
        label: String,
        proprio: Option<(String, ProprioSpec)>,
    ) -> Result<Arc<App>, ServerError> {
        let checks = EdgeChecks {
            proprio,
            ..EdgeChecks::default()
        };
        App::with_checks(factory, settings, codecs, default_key, label, checks)
    }

    /// Like [`App::new`], with everything the edge checks requests against ([`EdgeChecks`]:
    /// the robot state, the model's tokenizer and positions, its input image size).
    pub fn with_checks(
        factory: BackendFactory,
        settings: ServerConfig,
        codecs: Codecs,
        default_key: Option<String>,
        label: String,
        checks: EdgeChecks,
    ) -> Result<Arc<App>, ServerError> {
        settings.validate().map_err(ServerError::Config)?;
        let metrics = Arc::new(Metrics::new(settings.workers, settings.queue));
        let pool = Pool::start(
            factory,
            settings.workers,
            settings.queue,
            Duration::from_millis(settings.simulate_delay_ms),
            metrics.clone(),
        )
        .map_err(ServerError::Worker)?;
        let sessions = Sessions::new(
            settings.max_sessions,
            settings.session_idle(),
            metrics.clone(),
        );
        Ok(Arc::new(App {
            pool,
            metrics,
            settings,
            codecs,
            default_key,
            label,
            checks,
            sessions,
            shutting_down: AtomicBool::new(false),
        }))
    }

    /// The robot state the model takes (`proprio` of its manifest), if any.
    pub fn proprio(&self) -> Option<&ProprioSpec> {
        self.checks.proprio.as_ref().map(|(_, p)| p)
    }

    /// Does the policy keep episode state (then every `/act` must name a `session`)?
    pub fn stateful(&self) -> bool {
        self.pool.stateful()
    }

    /// Is the policy lossless (its actions are the target's greedy ones)?
    pub fn lossless(&self) -> bool {
        self.pool.lossless()
    }

    /// The open sessions.
    pub fn sessions(&self) -> &Sessions {
        &self.sessions
    }

    /// The config's label.
    pub fn label(&self) -> &str {
        &self.label
    }

    /// Values per action (the default codec's `action_dim`; 7 when no codec is known).
    pub fn action_dim(&self) -> usize {
        self.default_key
            .as_ref()
            .and_then(|k| self.codecs.get(k))
            .or_else(|| self.codecs.values().next())
            .map_or(7, |c| c.action_dim())
    }

    pub(crate) fn checks(&self) -> &EdgeChecks {
        &self.checks
    }

    pub(crate) fn pool(&self) -> &Pool {
        &self.pool
    }

    /// The metrics.
    pub fn metrics(&self) -> &Metrics {
        &self.metrics
    }

    /// The metrics, shared.
    pub fn metrics_arc(&self) -> Arc<Metrics> {
        self.metrics.clone()
    }

    /// The settings in force.
    pub fn settings(&self) -> &ServerConfig {
        &self.settings
    }

    /// The axum router (`POST /act`, `POST /act_with_stats`, `GET /health`, `GET /metrics`).
    pub fn router(self: &Arc<Self>) -> Router {
        Router::new()
            .route("/act", post(act))
            .route("/act_with_stats", post(act_with_stats))
            .route("/session/reset", post(crate::routes::session_reset))
            .route("/session/end", post(crate::routes::session_end))
            .route("/", get(crate::openpi::upgrade))
            .route("/healthz", get(crate::openpi::healthz))
            .route("/health", get(health))
            .route("/metrics", get(metrics))
            .fallback(not_found)
            .with_state(self.clone())
    }

    /// Serves on `listener` until `shutdown` resolves; then stops accepting, finishes every
    /// in-flight request, and stops the workers.
    pub async fn serve(
        self: Arc<Self>,
        listener: tokio::net::TcpListener,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> std::io::Result<()> {
        // Idle sessions also expire without traffic (lookups expire them too).
        let period = (self.settings.session_idle() / 2)
            .clamp(Duration::from_secs(1), Duration::from_secs(60));
        let app = self.clone();
        let sweeper = tokio::spawn(async move {
            let mut tick = tokio::time::interval(period);
            loop {
                tick.tick().await;
                app.sessions.expire_idle();
            }
        });
        let app = self.clone();
        let r = axum::serve(listener, self.router())
            .with_graceful_shutdown(async move {
                shutdown.await;
                app.shutting_down.store(true, Ordering::SeqCst);
            })
            .await;
        sweeper.abort();
        let app = self.clone();
        let _ = tokio::task::spawn_blocking(move || app.pool.shutdown()).await;
        r
    }
}

fn error(status: StatusCode, msg: impl Into<String>) -> Response {
    let body = json!({ "error": msg.into() }).to_string();
    (
        status,
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/json"),
        )],
        body,
    )
        .into_response()
}

impl App {
    /// Counts an error of `kind` and answers it; every 503 carries `Retry-After`.
    pub(crate) fn fail(&self, kind: &str, status: StatusCode, msg: impl Into<String>) -> Response {
        self.metrics.error(kind);
        let mut resp = error(status, msg);
        if status == StatusCode::SERVICE_UNAVAILABLE {
            self.metrics.rejected_503.fetch_add(1, Ordering::Relaxed);
            resp.headers_mut().insert(
                header::RETRY_AFTER,
                HeaderValue::from(self.settings.retry_after_s),
            );
        }
        resp
    }
}

async fn not_found(State(app): State<Arc<App>>) -> Response {
    app.fail(
        "not_found",
        StatusCode::NOT_FOUND,
        "no such route (POST /act, POST /act?stats=1, POST /act_with_stats, POST /session/reset, \
         POST /session/end, GET /health, GET /metrics, GET / (openpi websocket), GET /healthz)",
    )
}

async fn health(State(app): State<Arc<App>>) -> Response {
    let body = json!({
        "status": if app.shutting_down.load(Ordering::SeqCst) { "shutting_down" } else { "ok" },
        "config": app.label,
        "workers": app.settings.workers,
        "queue_capacity": app.settings.queue,
        "unnorm_keys": app.codecs.keys().collect::<Vec<_>>(),
        "default_unnorm_key": app.default_key,
        "proprio": app.proprio().map(|p| json!({ "dim": p.dim, "name": p.name })),
        "stateful": app.stateful(),
        "lossless": app.lossless(),
        "sessions_open": app.sessions.open(),
        "max_sessions": app.settings.max_sessions,
        "min_image_side": app.checks.min_side(&app.settings),
        "batching": app.settings.batching.then(|| json!({
            "window_ms": app.settings.batch_window_ms,
            "max_batch": app.settings.batch_max,
        })),
    });
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/json"),
        )],
        body.to_string(),
    )
        .into_response()
}

async fn metrics(State(app): State<Arc<App>>) -> Response {
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static(crate::metrics::CONTENT_TYPE),
        )],
        app.metrics.render(),
    )
        .into_response()
}

async fn act(
    State(app): State<Arc<App>>,
    RawQuery(q): RawQuery,
    headers: HeaderMap,
    body: Body,
) -> Response {
    let stats = q.as_deref().is_some_and(|q| {
        q.split('&')
            .any(|kv| matches!(kv, "stats" | "stats=1" | "stats=true"))
    });
    handle(app, stats, headers, body).await
}

async fn act_with_stats(State(app): State<Arc<App>>, headers: HeaderMap, body: Body) -> Response {
    handle(app, true, headers, body).await
}

/// Reads the body up to `limit`; past it keeps draining (bounded) and returns `Err(bytes seen)`.
pub(crate) async fn read_body(body: Body, limit: usize) -> Result<Bytes, Result<usize, String>> {
    let mut body = body;
    let mut buf: Vec<u8> = Vec::new();
    let mut seen = 0usize;
    while let Some(frame) = body.frame().await {
        let frame = frame.map_err(|e| Err(format!("cannot read the body: {e}")))?;
        if let Ok(data) = frame.into_data() {
            seen += data.len();
            if seen <= limit {
                buf.extend_from_slice(&data);
            } else {
                buf = Vec::new();
                if seen > limit.saturating_mul(DRAIN_FACTOR) {
                    return Err(Ok(seen));
                }
            }
        }
    }
    if seen > limit {
        return Err(Ok(seen));
    }
    Ok(Bytes::from(buf))
}

/// The query statistics as JSON (the same fields as `wasd act --json`).
pub fn stats_json(s: &QueryStats) -> serde_json::Value {
    let t = &s.times;
    let us = |d: Duration| d.as_secs_f64() * 1e6;
    json!({
        "target_passes": s.target_passes,
        "drafter_calls": s.drafter_calls,
        "drafter_passes": s.drafter_passes,
        "rounds": s.rounds,
        "skipped_rounds": s.skipped_rounds,
        "accepted_per_round": s.accepted_per_round,
        "accepted_per_position": s.accepted_per_position,
        "similarity_per_round": s.similarity_per_round,
        "mean_accepted_length": s.mean_accepted_length(),
        "draft_tokens": s.draft_tokens,
        "filled_tokens": s.filled_tokens,
        "reused_prefill_rows": s.reused_prefill_rows,
        "modes": s.modes.iter().map(|m| format!("{m:?}")).collect::<Vec<_>>(),
        "time_us": {
            "vision": us(t.vision), "world_bias": us(t.world_bias), "prefill": us(t.prefill),
            "draft": us(t.draft), "score": us(t.score), "verify": us(t.verify),
            "commit": us(t.commit), "decode": us(t.decode), "glue": us(t.glue()),
            "total": us(t.total),
        }
    })
}
