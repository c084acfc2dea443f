//! The session endpoints: `POST /session/reset` and `POST /session/end`, both with a JSON body
//! `{"session": "<id>"}`.

use std::sync::Arc;

use axum::body::Body;
use axum::extract::State;
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde_json::{json, Value};

use crate::app::{read_body, App};
use crate::session::check_session_id;

/// Session bodies are tiny: anything past this is refused.
const SESSION_BODY_LIMIT: usize = 4096;

fn ok(v: Value) -> Response {
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/json"),
        )],
        v.to_string(),
    )
        .into_response()
}

/// The `session` of a session endpoint's body, or the error answer.
async fn session_id(app: &App, body: Body) -> Result<String, Response> {
    let bytes = match read_body(body, SESSION_BODY_LIMIT).await {
        Ok(b) => b,
        Err(Ok(n)) => {
            return Err(app.fail(
                "too_large",
                StatusCode::PAYLOAD_TOO_LARGE,
                format!("session request of {n} bytes (at most {SESSION_BODY_LIMIT})"),
            ))
        }
        Err(Err(e)) => return Err(app.fail("bad_session", StatusCode::BAD_REQUEST, e)),
    };
    let id = serde_json::from_slice::<Value>(&bytes)
        .ok()
        .and_then(|v| v.get("session").and_then(Value::as_str).map(str::to_string));
    let Some(id) = id else {
        return Err(app.fail(
            "bad_session",
            StatusCode::BAD_REQUEST,
            "expected a JSON body {\"session\": \"<id>\"}",
        ));
    };
    check_session_id(&id)
        .map_err(|e| app.fail("bad_session", StatusCode::BAD_REQUEST, e.to_string()))?;
    Ok(id)
}

/// `POST /session/reset`: the session's next request starts a new episode at step 0 (waits
/// for its running request). Opens the session when it is not open.
pub(crate) async fn session_reset(State(app): State<Arc<App>>, body: Body) -> Response {
    let id = match session_id(&app, body).await {
        Ok(id) => id,
        Err(r) => return r,
    };
    let lock = match app.sessions().get_or_open(&id) {
        Ok((l, _)) => l,
        Err(e) => {
            return app.fail(
                "sessions_full",
                StatusCode::SERVICE_UNAVAILABLE,
                e.to_string(),
            )
        }
    };
    let wait = app.settings().timeout();
    match tokio::time::timeout(wait, lock.lock_owned()).await {
        Ok(mut g) => {
            g.reset();
            ok(json!({ "session": id, "reset": true, "step": 0 }))
        }
        Err(_) => app.fail(
            "timeout",
            StatusCode::GATEWAY_TIMEOUT,
            format!("session `{id}` stayed busy past the request timeout"),
        ),
    }
}

/// `POST /session/end`: forgets the session (a running request finishes first; the id may be
/// used again for a new episode).
pub(crate) async fn session_end(State(app): State<Arc<App>>, body: Body) -> Response {
    let id = match session_id(&app, body).await {
        Ok(id) => id,
        Err(r) => return r,
    };
    let ended = app.sessions().end(&id);
    ok(json!({ "session": id, "ended": ended }))
}
