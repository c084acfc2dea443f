//! `wasd serve`: the OpenVLA-compatible REST server (crate `wasd-server`).

use std::io::Write as _;
use std::path::PathBuf;

use anyhow::{Context, Result};
use wasd_server::ServerConfig;

/// `wasd serve` flags; each overrides the config's `[server]` key of the same name.
#[derive(clap::Args)]
pub struct ServeArgs {
    /// Policy config (TOML), optionally with a `[server]` section.
    #[arg(long)]
    pub config: PathBuf,
    /// Bind address [default: 127.0.0.1].
    #[arg(long)]
    pub host: Option<String>,
    /// Port (0: a free one, printed) [default: 8000].
    #[arg(long)]
    pub port: Option<u16>,
    /// Policy workers, each with its own ONNX Runtime sessions [default: 1].
    #[arg(long)]
    pub workers: Option<usize>,
    /// Requests that may wait for a worker; past it: 503 [default: 16].
    #[arg(long)]
    pub queue: Option<usize>,
    /// Per-request timeout in ms; past it: 504 [default: 30000].
    #[arg(long)]
    pub timeout_ms: Option<u64>,
    /// Largest request body in bytes; past it: 413 [default: 8 MiB].
    #[arg(long)]
    pub max_body_bytes: Option<usize>,
    /// Cross-request batching of equal-shape ONNX Runtime calls: on or off [default: off].
    #[arg(long, value_parser = clap::builder::BoolishValueParser::new())]
    pub batching: Option<bool>,
    /// The longest a call waits for others to join its batch, in ms [default: 8].
    #[arg(long)]
    pub batch_window_ms: Option<f64>,
    /// The most requests in one batched call [default: 8].
    #[arg(long)]
    pub batch_max: Option<usize>,
    /// Artificial delay per policy call in ms (tests and load-shedding demos only).
    #[arg(long, hide = true)]
    pub simulate_delay_ms: Option<u64>,
}

/// The `[server]` section with the flags applied.
pub fn settings(cfg: &wasd_adapters::PolicyConfig, a: &ServeArgs) -> Result<ServerConfig> {
    let mut s = ServerConfig::from_table(cfg.server.as_ref())
        .map_err(|e| anyhow::anyhow!("config {}: {e}", cfg.path.display()))?;
    if let Some(v) = &a.host {
        s.host = v.clone();
    }
    macro_rules! over {
        ($($f:ident),*) => { $( if let Some(v) = a.$f { s.$f = v; } )* };
    }
    over!(
        port,
        workers,
        queue,
        timeout_ms,
        max_body_bytes,
        simulate_delay_ms,
        batching,
        batch_window_ms,
        batch_max
    );
    s.validate().map_err(anyhow::Error::msg)?;
    Ok(s)
}

/// Runs the server until SIGINT / SIGTERM; in-flight requests finish before it exits.
pub fn run(args: ServeArgs) -> Result<()> {
    let cfg = wasd_adapters::PolicyConfig::load(&args.config)?;
    let s = settings(&cfg, &args)?;
    let listener = std::net::TcpListener::bind((s.host.as_str(), s.port))
        .with_context(|| format!("cannot bind {}:{}", s.host, s.port))?;
    let (workers, queue, timeout, limit) = (s.workers, s.queue, s.timeout_ms, s.max_body_bytes);
    let batching = if s.batching {
        format!(
            ", batching: window {} ms, max {}",
            s.batch_window_ms, s.batch_max
        )
    } else {
        String::new()
    };
    eprintln!(
        "wasd serve: building {workers} worker(s) for `{}`",
        cfg.label()
    );
    let app = wasd_server::app_for_config(&cfg, s)?;
    wasd_server::run_blocking(
        app,
        listener,
        |addr| {
            println!(
                "wasd serve: listening on http://{addr} ({workers} workers, queue {queue}, timeout {timeout} ms, body limit {limit} bytes{batching})"
            );
            let _ = std::io::stdout().flush();
        },
        async {
            wasd_server::shutdown_signal().await;
            eprintln!("wasd serve: shutting down (finishing in-flight requests)");
        },
    )?;
    eprintln!("wasd serve: stopped");
    Ok(())
}
