//! The `[server]` section of a policy config, and its defaults.

use std::time::Duration;

use serde::{Deserialize, Serialize};

/// `[server]` of a policy config (every key optional; command-line flags override them).
///
/// ```toml
/// [server]
/// host = "127.0.0.1"        # bind address
/// port = 8000
/// workers = 2               # policy workers; each builds its own policy (own ORT sessions)
/// queue = 16                # requests waiting for a worker; past it: 503 at once
/// timeout_ms = 30000        # per request, from arrival; past it: 504
/// max_body_bytes = 8388608  # larger bodies: 413
/// max_instruction_bytes = 16384  # longer instructions: 413 before tokenizing
/// min_image_side = 0        # smaller images: 400 (0: a quarter of the model's input side)
/// max_aspect_ratio = 8.0    # longer side / shorter side above it: 400
/// retry_after_s = 1         # `Retry-After` of every 503
/// max_sessions = 256        # open sessions; a new one past it: 503
/// session_idle_s = 600      # a session unused this long expires
/// batching = false          # cross-request batching of equal-shape ONNX Runtime calls
/// batch_window_ms = 8.0     # the longest a call waits for others to join its batch
/// batch_max = 8             # the most requests in one batched call
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServerConfig {
    /// Bind address.
    pub host: String,
    /// TCP port (0: any free port, printed at start).
    pub port: u16,
    /// Policy workers.
    pub workers: usize,
    /// Queue capacity (requests waiting for a worker).
    pub queue: usize,
    /// Per-request timeout in milliseconds.
    pub timeout_ms: u64,
    /// Largest accepted request body.
    pub max_body_bytes: usize,
    /// Artificial delay added to every policy call, in milliseconds (tests and load-shedding
    /// demonstrations only; 0 in production).
    pub simulate_delay_ms: u64,
    /// Longest accepted instruction in bytes, checked before it is tokenized (the model's
    /// positions bound it further: 413 either way).
    pub max_instruction_bytes: usize,
    /// Smallest accepted image side in pixels (0: a quarter of the model's input side).
    pub min_image_side: usize,
    /// Largest accepted ratio of an image's longer side to its shorter one.
    pub max_aspect_ratio: f64,
    /// Seconds a client is told to wait (`Retry-After`) with every 503.
    pub retry_after_s: u64,
    /// Most sessions open at once; a request opening another one gets 503.
    pub max_sessions: usize,
    /// Seconds after its last request that a session expires.
    pub session_idle_s: u64,
    /// Cross-request batching: the workers' vision-encoder and decoder calls of equal shapes
    /// run as one ONNX Runtime call (bit-identical to running each alone). Workers are the
    /// requests decoded at once, so set `workers` to at least `batch_max`.
    pub batching: bool,
    /// The longest a call waits for other requests' calls to join its batch, in milliseconds.
    pub batch_window_ms: f64,
    /// The most calls run as one.
    pub batch_max: usize,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            host: "127.0.0.1".into(),
            port: 8000,
            workers: 1,
            queue: 16,
            timeout_ms: 30_000,
            max_body_bytes: 8 << 20,
            simulate_delay_ms: 0,
            max_instruction_bytes: 16 << 10,
            min_image_side: 0,
            max_aspect_ratio: 8.0,
            retry_after_s: 1,
            max_sessions: 256,
            session_idle_s: 600,
            batching: false,
            batch_window_ms: 8.0,
            batch_max: 8,
        }
    }
}

impl ServerConfig {
    /// Reads a `[server]` table (`None`: all defaults).
    pub fn from_table(t: Option<&toml::Table>) -> Result<Self, String> {
        match t {
            None => Ok(ServerConfig::default()),
            Some(t) => ServerConfig::deserialize(toml::Value::Table(t.clone()))
                .map_err(|e| format!("[server]: {e}")),
        }
    }

    /// Checks the values.
    pub fn validate(&self) -> Result<(), String> {
        if self.workers == 0 {
            return Err("[server] workers must be >= 1".into());
        }
        if self.timeout_ms == 0 {
            return Err("[server] timeout_ms must be >= 1".into());
        }
        if self.max_body_bytes == 0 {
            return Err("[server] max_body_bytes must be >= 1".into());
        }
        if self.max_instruction_bytes == 0 {
            return Err("[server] max_instruction_bytes must be >= 1".into());
        }
        if self.max_aspect_ratio.is_nan() || self.max_aspect_ratio < 1.0 {
            return Err("[server] max_aspect_ratio must be a number >= 1".into());
        }
        if self.max_sessions == 0 {
            return Err("[server] max_sessions must be >= 1".into());
        }
        if self.session_idle_s == 0 {
            return Err("[server] session_idle_s must be >= 1".into());
        }
        if !(self.batch_window_ms.is_finite() && (0.0..=1000.0).contains(&self.batch_window_ms)) {
            return Err("[server] batch_window_ms must be a number from 0 to 1000".into());
        }
        if self.batch_max == 0 || self.batch_max > 256 {
            return Err("[server] batch_max must be from 1 to 256".into());
        }
        Ok(())
    }

    /// The per-request timeout.
    pub fn timeout(&self) -> Duration {
        Duration::from_millis(self.timeout_ms)
    }

    /// The batcher's settings.
    pub fn batch_settings(&self) -> wasd_adapters::BatchSettings {
        wasd_adapters::BatchSettings {
            window: Duration::from_secs_f64(self.batch_window_ms / 1000.0),
            max_batch: self.batch_max,
        }
    }

    /// How long an unused session lives.
    pub fn session_idle(&self) -> Duration {
        Duration::from_secs(self.session_idle_s)
    }
}
