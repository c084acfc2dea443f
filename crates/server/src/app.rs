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
        "sessions_open": app.sessions.open(),
        "max_sessions": app.settings.max_sessions,
        "min_image_side": app.checks.min_side(&app.settings),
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

/// One `/act` request: read, decode and check it, lock its session, queue it, wait for the
/// worker, encode the answer. Every step's failure is already the error answer.
async fn handle(app: Arc<App>, with_stats: bool, headers: HeaderMap, body: Body) -> Response {
    match handle_steps(&app, with_stats, headers, body).await {
        Ok(resp) | Err(resp) => resp,
    }
}

/// The steps of [`handle`], `Err` being the error answer of the step that failed.
async fn handle_steps(
    app: &App,
    with_stats: bool,
    headers: HeaderMap,
    body: Body,
) -> Result<Response, Response> {
    let t0 = Instant::now();
    let deadline = tokio::time::Instant::from_std(t0 + app.settings.timeout());
    app.metrics.requests.fetch_add(1, Ordering::Relaxed);
    let bytes = read_limited(app, &headers, body, deadline).await?;
    let td = Instant::now();
    let req = decode_checked(app, bytes)?;
    let decode_time = td.elapsed();
    let key = req.unnorm_key.clone();
    let encoded = req.encoded;
    let (session, opened) = lock_session(app, &req, deadline).await?;
    let rx = enqueue(app, req, session)?;
    let done = wait_done(app, rx, deadline).await?;
    let out = policy_output(app, &done)?;
    let te = Instant::now();
    let body = encode_body(app, key, encoded, with_stats, out, done.step)?;
    let encode_time = te.elapsed();
    let parts = (decode_time, encode_time, opened);
    Ok(answer(app, t0, body, out, &done, parts))
}

/// Decodes the body (dropped right after) and runs the edge checks: request limits, a known
/// `unnorm_key`, a session for a stateful config.
fn decode_checked(app: &App, bytes: Bytes) -> Result<crate::codec::ActRequest, Response> {
    let req = decode_request(&bytes)
        .map_err(|e| app.fail("bad_request", StatusCode::BAD_REQUEST, e.to_string()))?;
    drop(bytes);
    if let Err((kind, status, msg)) = app.checks.check(&app.settings, &req) {
        return Err(app.fail(kind, status, msg));
    }
    if let Some(k) = &req.unnorm_key {
        if !app.codecs.contains_key(k) {
            let known = app.codecs.keys().cloned().collect::<Vec<_>>().join(", ");
            return Err(app.fail(
                "unknown_unnorm_key",
                StatusCode::BAD_REQUEST,
                format!("unknown unnorm_key `{k}` (the model has: {known})"),
            ));
        }
    }
    if req.session.session.is_none() && app.stateful() {
        return Err(app.fail(
            "session_required",
            StatusCode::BAD_REQUEST,
            format!(
                "config `{}` keeps episode state (its verifier or drafter remembers earlier \
                 actions): name the episode with \"session\": \"<id>\" (ASCII letters, digits, \
                 -_.:), one id per robot episode; add \"reset\": true on an episode's first \
                 request, or POST /session/reset {{\"session\": \"<id>\"}}; \"step\": n is \
                 optional (default: the session's next step)",
                app.label
            ),
        ));
    }
    Ok(req)
}

/// Queues the request for a worker (503 when the queue is full or the server stops).
fn enqueue(
    app: &App,
    req: crate::codec::ActRequest,
    session: Option<crate::session::SessionGuard>,
) -> Result<tokio::sync::oneshot::Receiver<JobDone>, Response> {
    let (tx, rx) = tokio::sync::oneshot::channel();
    let job = Job {
        req,
        enqueued: Instant::now(),
        reply: tx,
        session,
    };
    match app.pool.submit(job) {
        Ok(()) => Ok(rx),
        Err(SubmitError::Full) => Err(app.fail(
            "queue_full",
            StatusCode::SERVICE_UNAVAILABLE,
            format!(
                "server busy: all {} workers busy and {} requests queued; retry later",
                app.settings.workers, app.settings.queue
            ),
        )),
        Err(SubmitError::Closed) => Err(app.fail(
            "shutting_down",
            StatusCode::SERVICE_UNAVAILABLE,
            "server is shutting down",
        )),
    }
}

/// Waits for the worker's answer until the deadline (504 past it).
async fn wait_done(
    app: &App,
    rx: tokio::sync::oneshot::Receiver<JobDone>,
    deadline: tokio::time::Instant,
) -> Result<JobDone, Response> {
    match tokio::time::timeout_at(deadline, rx).await {
        Err(_) => Err(app.fail(
            "timeout",
            StatusCode::GATEWAY_TIMEOUT,
            format!(
                "no action within the {} ms request timeout (timeout_ms)",
                app.settings.timeout_ms
            ),
        )),
        Ok(Err(_)) => Err(app.fail(
            "policy",
            StatusCode::INTERNAL_SERVER_ERROR,
            "the worker stopped",
        )),
        Ok(Ok(d)) => Ok(d),
    }
}

/// The policy's output, or its error as the answer (the input errors with their own status).
fn policy_output<'a>(app: &App, done: &'a JobDone) -> Result<&'a ActionOutput, Response> {
    match &done.result {
        Ok(o) => Ok(o),
        Err(ActError::Input {
            status,
            kind,
            message,
        }) => {
            let status = StatusCode::from_u16(*status).unwrap_or(StatusCode::BAD_REQUEST);
            Err(app.fail(kind, status, message.clone()))
        }
        Err(ActError::Failed(e)) => Err(app.fail(
            "policy",
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("policy failed: {e}"),
        )),
    }
}

/// The answer's body: the action (re-decoded with another `unnorm_key`'s codec when the
/// request named one), with the tokens and statistics for `?stats`.
fn encode_body(
    app: &App,
    key: Option<String>,
    encoded: bool,
    with_stats: bool,
    out: &ActionOutput,
    step: usize,
) -> Result<String, Response> {
    let action = match key.as_deref() {
        Some(k) if Some(k) != app.default_key.as_deref() => {
            app.codecs[k].decode(&out.tokens).map_err(|e| {
                app.fail(
                    "policy",
                    StatusCode::INTERNAL_SERVER_ERROR,
                    format!("decoding with `{k}`: {e}"),
                )
            })?
        }
        _ => out.action.clone(),
    };
    Ok(if with_stats {
        json!({
            "action": action,
            "tokens": out.tokens,
            "unnorm_key": key.or_else(|| app.default_key.clone()),
            "step": step,
            "stats": stats_json(&out.stats),
        })
        .to_string()
    } else {
        encode_answer(&action, encoded)
    })
}

/// Reads the body within `max_body_bytes` (413 past it, 504 past the deadline).
async fn read_limited(
    app: &App,
    headers: &HeaderMap,
    body: Body,
    deadline: tokio::time::Instant,
) -> Result<Bytes, Response> {
    let limit = app.settings.max_body_bytes;
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<usize>().ok());
    let too_large = |n: usize| {
        format!("request body of {n} bytes exceeds the limit of {limit} bytes (max_body_bytes)")
    };
    if let Some(n) = declared.filter(|&n| n > limit.saturating_mul(DRAIN_FACTOR)) {
        return Err(app.fail("too_large", StatusCode::PAYLOAD_TOO_LARGE, too_large(n)));
    }
    match tokio::time::timeout_at(deadline, read_body(body, limit)).await {
        Err(_) => Err(app.fail(
            "timeout",
            StatusCode::GATEWAY_TIMEOUT,
            "timed out reading the request body",
        )),
        Ok(Err(Ok(n))) => Err(app.fail(
            "too_large",
            StatusCode::PAYLOAD_TOO_LARGE,
            too_large(declared.unwrap_or(n)),
        )),
        Ok(Err(Err(e))) => Err(app.fail("bad_request", StatusCode::BAD_REQUEST, e)),
        Ok(Ok(b)) => Ok(b),
    }
}

/// The request's session, opened if new and locked (its earlier requests finish first);
/// reset first when the request asks. `(None, false)` without a session.
async fn lock_session(
    app: &App,
    req: &crate::codec::ActRequest,
    deadline: tokio::time::Instant,
) -> Result<(Option<crate::session::SessionGuard>, bool), Response> {
    let Some(id) = &req.session.session else {
        return Ok((None, false));
    };
    let (lock, opened) = app.sessions.get_or_open(id).map_err(|e| {
        app.fail(
            "sessions_full",
            StatusCode::SERVICE_UNAVAILABLE,
            e.to_string(),
        )
    })?;
    let mut guard = tokio::time::timeout_at(deadline, lock.lock_owned())
        .await
        .map_err(|_| {
            app.fail(
                "timeout",
                StatusCode::GATEWAY_TIMEOUT,
                format!(
                    "session `{id}` was still busy with earlier requests after the {} ms \
                     request timeout (timeout_ms)",
                    app.settings.timeout_ms
                ),
            )
        })?;
    if req.session.reset {
        guard.reset();
    }
    Ok((Some(guard), opened))
}

/// Counts an answered request and builds its response with the timing headers.
fn answer(
    app: &App,
    t0: Instant,
    body: String,
    out: &ActionOutput,
    done: &JobDone,
    (decode_time, encode_time, opened): (Duration, Duration, bool),
) -> Response {
    let m = &app.metrics;
    m.ok.fetch_add(1, Ordering::Relaxed);
    m.target_passes
        .fetch_add(u64::from(out.stats.target_passes), Ordering::Relaxed);
    m.rounds
        .fetch_add(u64::from(out.stats.rounds), Ordering::Relaxed);
    m.accepted_length.observe(out.stats.mean_accepted_length());
    m.record_parts(decode_time, done.queue_wait, done.policy_time, encode_time);
    m.latency.observe(t0.elapsed().as_secs_f64());
    let us = |d: Duration| HeaderValue::from(d.as_micros().min(u64::MAX as u128) as u64);
    let mut resp = (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/json"),
        )],
        body,
    )
        .into_response();
    let h = resp.headers_mut();
    h.insert("x-wasd-decode-us", us(decode_time));
    h.insert("x-wasd-queue-us", us(done.queue_wait));
    h.insert("x-wasd-policy-us", us(done.policy_time));
    h.insert("x-wasd-encode-us", us(encode_time));
    h.insert(
        "x-wasd-overhead-us",
        us(decode_time + done.queue_wait + encode_time),
    );
    h.insert("x-wasd-step", HeaderValue::from(done.step as u64));
    if opened {
        h.insert("x-wasd-session-opened", HeaderValue::from_static("1"));
    }
    resp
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
        "modes": s.modes.iter().map(|m| format!("{m:?}")).collect::<Vec<_>>(),
        "time_us": {
            "vision": us(t.vision), "world_bias": us(t.world_bias), "prefill": us(t.prefill),
            "draft": us(t.draft), "score": us(t.score), "verify": us(t.verify),
            "commit": us(t.commit), "decode": us(t.decode), "glue": us(t.glue()),
            "total": us(t.total),
        }
    })
}
