//! The openpi websocket policy protocol (what `openpi-client`'s `WebsocketClientPolicy` speaks),
//! on the same port as the REST routes: `GET /` upgrades to a websocket, `GET /healthz` answers
//! `OK`.
//!
//! On connect the server sends its metadata (a msgpack map). Then every binary message from the
//! client is one observation, a msgpack map with numpy arrays in openpi's `msgpack_numpy` form
//! (`{b"__ndarray__": true, b"data": <bytes>, b"dtype": "<f4", b"shape": [..]}`):
//!
//! * the image: `"observation/image"` or `"image"`, `uint8 [H, W, 3]`;
//! * the instruction: `"prompt"` or `"instruction"`;
//! * the robot state, for a target that takes one: `"proprio"`, or `"observation/state"` when
//!   its length is the target's `proprio.dim`;
//! * optionally `"reset": true` (a new episode) and `"step"`.
//!
//! The answer is a msgpack map: `"actions"` (`float64 [n, action_dim]`: one row per action, a
//! whole chunk for chunk codecs), `"tokens"`, `"step"` and `"server_timing"` (`infer_ms`,
//! `queue_ms`, `total_ms`). A bad observation or a failure is answered with a text message
//! holding the error (the client raises it) and the connection stays open.
//!
//! Each connection is one session: its episode state (KERV, the HeiSD hybrid drafter, prefill reuse) is kept
//! between its observations and dropped when it closes.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::response::{IntoResponse, Response};
use rmpv::Value;

use crate::app::App;
use crate::codec::{ActRequest, MAX_SIDE};
use crate::pool::{ActError, Job, SubmitError};
use crate::session::SessionFields;

/// msgpack nesting deeper than this is refused (an observation is two levels deep).
const MAX_DEPTH: usize = 16;

static CONNECTIONS: AtomicU64 = AtomicU64::new(0);

/// `GET /healthz`.
pub(crate) async fn healthz() -> &'static str {
    "OK\n"
}

/// `GET /`: the websocket upgrade.
pub(crate) async fn upgrade(State(app): State<Arc<App>>, ws: WebSocketUpgrade) -> Response {
    let limit = app.settings().max_body_bytes;
    ws.max_message_size(limit)
        .max_frame_size(limit)
        .on_upgrade(move |socket| serve_socket(app, socket))
        .into_response()
}

fn key(k: &str) -> Value {
    Value::String(k.into())
}

fn ndarray_f64(data: &[f64], shape: &[usize]) -> Value {
    let bytes: Vec<u8> = data.iter().flat_map(|x| x.to_le_bytes()).collect();
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(bytes)),
        (Value::Binary(b"dtype".to_vec()), key("<f8")),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

fn pack(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut out, v);
    out
}

/// The server's metadata, sent on connect.
fn metadata(app: &App) -> Value {
    Value::Map(vec![
        (key("server"), key("wasd")),
        (key("protocol"), key("openpi-websocket/msgpack-numpy")),
        (key("config"), key(app.label())),
        (key("stateful"), Value::Boolean(app.stateful())),
        (key("action_dim"), Value::from(app.action_dim() as u64)),
        (
            key("proprio_dim"),
            app.proprio()
                .map_or(Value::Nil, |p| Value::from(p.dim as u64)),
        ),
    ])
}

async fn serve_socket(app: Arc<App>, mut socket: WebSocket) {
    let id = format!("openpi-{}", CONNECTIONS.fetch_add(1, Ordering::Relaxed));
    if socket
        .send(Message::Binary(pack(&metadata(&app)).into()))
        .await
        .is_err()
    {
        return;
    }
    while let Some(Ok(msg)) = socket.recv().await {
        let reply = match msg {
            Message::Binary(b) => {
                app.metrics().requests.fetch_add(1, Ordering::Relaxed);
                match infer(&app, &id, &b).await {
                    Ok(v) => Message::Binary(pack(&v).into()),
                    Err(e) => Message::Text(e.into()),
                }
            }
            Message::Text(_) => Message::Text(
                "send observations as binary msgpack messages (openpi-client's msgpack_numpy)"
                    .into(),
            ),
            Message::Close(_) => break,
            _ => continue,
        };
        if socket.send(reply).await.is_err() {
            break;
        }
    }
    app.sessions().end(&id);
}

fn get<'a>(obs: &'a [(Value, Value)], names: &[&str]) -> Option<&'a Value> {
    names.iter().find_map(|n| {
        obs.iter()
            .find(|(k, _)| k.as_str() == Some(n) || k.as_slice() == Some(n.as_bytes()))
            .map(|(_, v)| v)
    })
}

/// A `msgpack_numpy` array: (dtype, shape, data).
fn ndarray(v: &Value) -> Option<(&str, Vec<usize>, &[u8])> {
    let m = v.as_map()?;
    let field = |n: &str| get(m, &[n]);
    field("__ndarray__")?.as_bool().filter(|&b| b)?;
    let dtype = field("dtype")?.as_str()?;
    let shape = field("shape")?
        .as_array()?
        .iter()
        .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
        .collect::<Option<Vec<_>>>()?;
    let data = field("data")?.as_slice()?;
    Some((dtype, shape, data))
}

fn floats(v: &Value) -> Result<Vec<f32>, String> {
    if let Some(a) = v.as_array() {
        return a
            .iter()
            .map(|x| x.as_f64().map(|f| f as f32))
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| "proprio: a list of numbers expected".to_string());
    }
    let (dtype, shape, data) =
        ndarray(v).ok_or("proprio: a 1-D float32/float64 array or a list of numbers expected")?;
    let n: usize = shape.iter().product();
    let out: Vec<f32> = match dtype {
        "<f4" if data.len() == n * 4 => data
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        "<f8" if data.len() == n * 8 => data
            .chunks_exact(8)
            .map(|c| {
                let mut b = [0u8; 8];
                b.copy_from_slice(c);
                f64::from_le_bytes(b) as f32
            })
            .collect(),
        _ => return Err(format!("proprio: dtype {dtype} with {} bytes for shape {shape:?} (float32 or float64 expected)", data.len())),
    };
    if out.iter().any(|x| !x.is_finite()) {
        return Err("proprio: every value must be finite".into());
    }
    Ok(out)
}

/// An openpi observation as an `/act` request.
fn request(app: &App, id: &str, bytes: &[u8]) -> Result<ActRequest, String> {
    let v = rmpv::decode::read_value_with_max_depth(&mut &bytes[..], MAX_DEPTH)
        .map_err(|e| format!("the observation is not msgpack: {e}"))?;
    let obs = v
        .as_map()
        .ok_or("the observation must be a msgpack map (a dict)")?;
    let image = get(obs, &["observation/image", "image"])
        .ok_or("missing \"observation/image\" (or \"image\"): a uint8 [H, W, 3] array")?;
    let (dtype, shape, data) =
        ndarray(image).ok_or("the image must be a numpy array (msgpack_numpy)")?;
    if !matches!(dtype, "|u1" | "<u1" | "u1") {
        return Err(format!("image dtype {dtype} is not uint8"));
    }
    let (height, width) = match shape[..] {
        [h, w, 3] if (1..=MAX_SIDE).contains(&h) && (1..=MAX_SIDE).contains(&w) => (h, w),
        _ => return Err(format!("image shape {shape:?} is not [H, W, 3]")),
    };
    if data.len() != height * width * 3 {
        return Err(format!(
            "image data has {} bytes, shape {shape:?} needs {}",
            data.len(),
            height * width * 3
        ));
    }
    let instruction = get(obs, &["prompt", "instruction"])
        .and_then(Value::as_str)
        .ok_or("missing \"prompt\" (or \"instruction\"): the task as a string")?
        .to_string();
    let proprio = match (
        get(obs, &["proprio"]),
        get(obs, &["observation/state"]),
        app.proprio(),
    ) {
        (Some(p), _, _) => floats(p)?,
        (None, Some(s), Some(spec)) => {
            let s = floats(s)?;
            if s.len() == spec.dim {
                s
            } else {
                Vec::new()
            }
        }
        _ => Vec::new(),
    };
    let reset = get(obs, &["reset"])
        .and_then(Value::as_bool)
        .unwrap_or(false);
    let step = match get(obs, &["step"]) {
        None | Some(Value::Nil) => None,
        Some(s) => Some(
            s.as_u64()
                .and_then(|s| usize::try_from(s).ok())
                .ok_or("\"step\" must be a non-negative integer")?,
        ),
    };
    Ok(ActRequest {
        height,
        width,
        pixels: data.to_vec(),
        instruction,
        unnorm_key: None,
        proprio,
        encoded: false,
        session: SessionFields {
            session: Some(id.to_string()),
            step,
            reset,
        },
    })
}

/// One observation through the same checks, session and pool as `POST /act`.
async fn infer(app: &App, id: &str, bytes: &[u8]) -> Result<Value, String> {
    let t0 = Instant::now();
    let fail = |kind: &str, msg: String| {
        app.metrics().error(kind);
        msg
    };
    let req = request(app, id, bytes).map_err(|e| fail("bad_request", e))?;
    if let Err((kind, _, msg)) = app.checks().check(app.settings(), &req) {
        return Err(fail(kind, msg));
    }
    let (lock, _) = app
        .sessions()
        .get_or_open(id)
        .map_err(|e| fail("sessions_full", e.to_string()))?;
    let deadline = tokio::time::Instant::from_std(t0 + app.settings().timeout());
    let mut guard = tokio::time::timeout_at(deadline, lock.lock_owned())
        .await
        .map_err(|_| {
            fail(
                "timeout",
                "the previous observation is still running".into(),
            )
        })?;
    if req.session.reset {
        guard.reset();
    }
    let (tx, rx) = tokio::sync::oneshot::channel();
    let job = Job {
        req,
        enqueued: Instant::now(),
        reply: tx,
        session: Some(guard),
    };
    match app.pool().submit(job) {
        Ok(()) => {}
        Err(SubmitError::Full) => return Err(fail("queue_full", "server busy: retry".into())),
        Err(SubmitError::Closed) => {
            return Err(fail("shutting_down", "server is shutting down".into()))
        }
    }
    let done = match tokio::time::timeout_at(deadline, rx).await {
        Err(_) => return Err(fail("timeout", "no action within timeout_ms".into())),
        Ok(Err(_)) => return Err(fail("policy", "the worker stopped".into())),
        Ok(Ok(d)) => d,
    };
    let out = match &done.result {
        Ok(o) => o,
        Err(ActError::Input { kind, message, .. }) => return Err(fail(kind, message.clone())),
        Err(ActError::Failed(e)) => return Err(fail("policy", format!("policy failed: {e}"))),
    };
    app.metrics().ok.fetch_add(1, Ordering::Relaxed);
    let dim = app.action_dim().max(1);
    let rows = out.action.len() / dim;
    let ms = |d: std::time::Duration| Value::F64(d.as_secs_f64() * 1e3);
    Ok(Value::Map(vec![
        (key("actions"), ndarray_f64(&out.action, &[rows, dim])),
        (
            key("tokens"),
            Value::Array(out.tokens.iter().map(|&t| Value::from(t)).collect()),
        ),
        (key("step"), Value::from(done.step as u64)),
        (
            key("server_timing"),
            Value::Map(vec![
                (key("infer_ms"), ms(done.policy_time)),
                (key("queue_ms"), ms(done.queue_wait)),
                (key("total_ms"), ms(t0.elapsed())),
            ]),
        ),
    ]))
}
