//! # wasd-server
//!
//! An HTTP server for wasd policies, wire-compatible with OpenVLA's `vla-scripts/deploy.py`:
//!
//! * `POST /act`: `{"image": <json-numpy uint8 [H, W, 3]>, "instruction": str,
//!   "unnorm_key": optional str, "proprio": optional [float]}` or the double-encoded
//!   `{"encoded": "<json>"}`; answers the action as a json-numpy `float64` `[7]` (a JSON string
//!   holding it for the encoded form). `proprio` (a wasd extension) is the robot state of a
//!   target that declares one in its manifest: required there (`proprio.dim` finite numbers),
//!   ignored otherwise.
//! * `POST /act?stats=1` and `POST /act_with_stats`: `{"action", "tokens", "stats"}` as JSON.
//! * `GET /health`, `GET /metrics` (Prometheus text).
//! * openpi's websocket policy protocol on `GET /` (msgpack-numpy observations in, `actions`
//!   out; one connection = one session) and `GET /healthz`, for `openpi-client`.
//! * Sessions (a wasd extension, [`session`]): `"session": "<id>"` (and optionally `"step"`,
//!   `"reset": true`) in `/act` names the robot episode a request belongs to; the server keeps
//!   that episode's state (KERV's history, the HeiSD hybrid drafter's window) and step between
//!   requests, whichever worker runs them; `POST /session/reset`, `POST /session/end`. A config
//!   whose plug-ins keep episode state needs one (400 otherwise); stateless configs do not.
//!
//! Requests are checked at the edge ([`checks`]) before they are queued: an instruction too
//! long for the model's positions is a 413 (before it is tokenized when its bytes already
//! say so), an empty one, a tiny or elongated image a 400; every 503 carries `Retry-After`.
//!
//! Requests go to a pool of workers ([`pool`]), each with its own policy, behind a bounded
//! queue: a full queue answers 503 at once, a request past its timeout 504, a bad request a
//! 4xx with `{"error": "..."}`. [`App::serve`] shuts down gracefully: in-flight requests finish.

pub mod app;
pub mod batching;
pub mod checks;
pub mod client;
pub mod codec;
pub mod config;
pub mod metrics;
mod openpi;
pub mod pool;
mod routes;
pub mod session;

use std::collections::BTreeMap;
use std::future::Future;
use std::sync::Arc;

pub use app::App;
pub use checks::EdgeChecks;
pub use config::ServerConfig;
pub use pool::{ActError, Backend, BackendFactory};
use wasd_adapters::PolicyConfig;
use wasd_spec_loop::ActionCodec;

/// Errors starting or running the server.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// Invalid settings.
    #[error("{0}")]
    Config(String),
    /// The policy config or model could not be loaded.
    #[error(transparent)]
    Adapter(#[from] wasd_adapters::AdapterError),
    /// The model manifest could not be read.
    #[error(transparent)]
    Onnx(#[from] wasd_onnx::OnnxError),
    /// A worker could not build its policy.
    #[error("worker: {0}")]
    Worker(String),
    /// Binding or serving failed.
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

/// Action codecs by `unnorm_key`.
pub type Codecs = BTreeMap<String, Arc<dyn ActionCodec>>;

/// The codec of every `unnorm_key` in the target's manifest, and the key the config uses.
pub fn codecs_for(cfg: &PolicyConfig) -> Result<(Codecs, Option<String>), ServerError> {
    let m = wasd_onnx::manifest::Manifest::load(&cfg.target_dir())?;
    let mut codecs = BTreeMap::new();
    let mut default = None;
    if let Some(a) = &m.action {
        for k in a.norm_stats.keys() {
            let c: Arc<dyn ActionCodec> =
                Arc::from(wasd_adapters::codec_from_manifest(&m, Some(k))?);
            codecs.insert(k.clone(), c);
        }
        default = cfg
            .target
            .unnorm_key
            .clone()
            .or_else(|| a.default_unnorm_key.clone());
    }
    Ok((codecs, default))
}

/// Builds the app for a policy config: `settings.workers` workers, each building its own
/// policy with [`PolicyConfig::build`] (with `settings.batching`, sharing one batcher:
/// [`batching`]). Requests are checked before they are queued
/// ([`EdgeChecks`]): the instruction against the target's tokenizer and positions (with the
/// codec's tokens per action kept free), the image against the model's input side, and the
/// `"proprio"` of a target that declares one.
pub fn app_for_config(cfg: &PolicyConfig, settings: ServerConfig) -> Result<Arc<App>, ServerError> {
    let (codecs, default) = codecs_for(cfg)?;
    let dir = cfg.target_dir();
    let m = wasd_onnx::manifest::Manifest::load(&dir)?;
    let horizon = default
        .as_ref()
        .and_then(|k| codecs.get(k))
        .or_else(|| codecs.values().next())
        .map_or(0, |c| c.tokens_per_action());
    let checks = EdgeChecks {
        prompt: Some(wasd_adapters::PromptLimit::load(&dir, horizon)?),
        input_side: m.image.as_ref().map(|i| (i.height, i.width)),
        proprio: m.proprio.map(|p| (m.name, p)),
    };
    if settings.batching {
        let (factory, metrics) = batching::batched_factory(cfg, &settings);
        let app = App::with_checks(factory, settings, codecs, default, cfg.label(), checks)?;
        let _ = metrics.set(app.metrics_arc());
        return Ok(app);
    }
    let c = cfg.clone();
    let factory: BackendFactory = Arc::new(move || {
        c.build()
            .map(|p| Box::new(p) as Box<dyn Backend>)
            .map_err(|e| e.to_string())
    });
    App::with_checks(factory, settings, codecs, default, cfg.label(), checks)
}

/// Runs `app` on a fresh multi-threaded Tokio runtime until `shutdown` resolves (blocking).
/// `on_bound` is called with the bound address before the first request is accepted.
pub fn run_blocking(
    app: Arc<App>,
    listener: std::net::TcpListener,
    on_bound: impl FnOnce(std::net::SocketAddr),
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServerError> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    listener.set_nonblocking(true)?;
    let addr = listener.local_addr()?;
    rt.block_on(async move {
        let l = tokio::net::TcpListener::from_std(listener)?;
        on_bound(addr);
        app.serve(l, shutdown).await
    })?;
    Ok(())
}

/// A future that resolves on SIGINT or SIGTERM (Ctrl-C only off Unix).
pub async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        let mut term = match signal(SignalKind::terminate()) {
            Ok(s) => s,
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
                return;
            }
        };
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// A server running on its own thread (tests, benchmarks): stop it with [`Running::stop`].
pub struct Running {
    /// The bound address.
    pub addr: std::net::SocketAddr,
    /// The app (metrics, settings).
    pub app: Arc<App>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<Result<(), ServerError>>>,
}

impl Running {
    /// Serves `app` on `127.0.0.1:0` from a background thread.
    pub fn spawn(app: Arc<App>) -> Result<Running, ServerError> {
        let listener = std::net::TcpListener::bind(("127.0.0.1", 0))?;
        let addr = listener.local_addr()?;
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let a = app.clone();
        let thread = std::thread::Builder::new()
            .name("wasd-server".into())
            .spawn(move || {
                run_blocking(a, listener, |_| {}, async move {
                    let _ = rx.await;
                })
            })?;
        Ok(Running {
            addr,
            app,
            stop: Some(tx),
            thread: Some(thread),
        })
    }

    /// Starts the graceful shutdown and waits for it (in-flight requests finish first).
    pub fn stop(mut self) -> Result<(), ServerError> {
        self.stop_inner()
    }

    fn stop_inner(&mut self) -> Result<(), ServerError> {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        match self.thread.take() {
            Some(t) => t
                .join()
                .map_err(|_| ServerError::Worker("the server thread panicked".into()))?,
            None => Ok(()),
        }
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.stop_inner();
    }
}
