//! The steps of one `/act` request, in order: read the body (bounded), decode and check it at the
//! edge, take the session's lock, queue the job, wait for it (bounded), turn the policy's output
//! into the answer's body, and answer with the timing headers. Each step returns the finished
//! error response as `Err`, so `handle_steps` reads as the sequence.

use super::*;

/// One `/act` request: read, decode and check it, lock its session, queue it, wait for the
/// worker, encode the answer. Every step's failure is already the error answer.
pub(super) async fn handle(
    app: Arc<App>,
    with_stats: bool,
    headers: HeaderMap,
    body: Body,
) -> Response {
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
