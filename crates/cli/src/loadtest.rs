//! `wasd loadtest`: a bounded load test on loopback. It starts `wasd serve` child processes
//! on free 127.0.0.1 ports and drives each with closed-loop clients:
//!
//! 1. one worker, `clients` clients (the single-worker rate);
//! 2. `workers` workers, same clients (queue >= clients: no 503 may happen);
//! 3. past capacity: `overload-clients` clients against a queue of `overload-queue` (503s
//!    expected, any other failure is an error).
//!
//! With `--batching-sweep 1,4,8,16` it runs instead, in one run, batching off and on (one
//! server each, `loadtest/sweep.rs`) at each of those client counts.
//!
//! It prints throughput, p50 / p99 latency, errors, lost responses, the server overhead per
//! request (decode + queue + encode, from the `x-wasd-overhead-us` header) and the server's RSS
//! (from /proc) before and after each phase, and exits non-zero when a phase misbehaves.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use wasd_server::client::Client;

mod sweep;

/// `wasd loadtest` flags.
#[derive(clap::Args)]
pub struct LoadtestArgs {
    /// Policy config to serve.
    #[arg(long, default_value = "configs/tiny-exact-tree.toml")]
    config: PathBuf,
    /// Workers of the pool phase.
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Concurrent closed-loop clients (phases 1 and 2).
    #[arg(long, default_value_t = 8)]
    clients: usize,
    /// Requests per client (phases 1 and 2).
    #[arg(long, default_value_t = 25)]
    requests: usize,
    /// Clients of the past-capacity phase (0 skips it).
    #[arg(long, default_value_t = 32)]
    overload_clients: usize,
    /// Requests per client of the past-capacity phase.
    #[arg(long, default_value_t = 10)]
    overload_requests: usize,
    /// Queue capacity of the past-capacity phase.
    #[arg(long, default_value_t = 2)]
    overload_queue: usize,
    /// Image sent with every request (RGB PNG).
    #[arg(long, default_value = "fixtures/observations/tiny/obs_00.png")]
    image: PathBuf,
    /// Instruction sent with every request.
    #[arg(
        long,
        default_value = "pick up the alphabet soup and place it in the basket"
    )]
    instruction: String,
    /// Client-side timeout per request in seconds.
    #[arg(long, default_value_t = 60)]
    client_timeout_s: u64,
    /// Instead of the three phases: batching off vs on at each of these client counts
    /// (comma-separated, e.g. `1,4,8,16`), `--requests` per client.
    #[arg(long)]
    batching_sweep: Option<String>,
    /// Workers of the batching-on server (0: the largest client count of the sweep).
    #[arg(long, default_value_t = 0)]
    batch_workers: usize,
    /// `batch_max` of the batching-on server.
    #[arg(long, default_value_t = 8)]
    batch_max: usize,
    /// `batch_window_ms` of the batching-on server.
    #[arg(long, default_value_t = 8.0)]
    batch_window_ms: f64,
    /// A recorded observation set (a folder with `observations.json`): client `i` sends its
    /// frames in turn, starting at frame `i`, instead of `--image` / `--instruction`.
    #[arg(long)]
    frames: Option<PathBuf>,
}

struct Server {
    child: Child,
    addr: SocketAddr,
}

fn start(config: &PathBuf, workers: usize, queue: usize, extra: &[String]) -> Result<Server> {
    let exe = std::env::current_exe().context("cannot find the wasd binary")?;
    let mut child = Command::new(exe)
        .args(["serve", "--config"])
        .arg(config)
        .args(["--host", "127.0.0.1", "--port", "0"])
        .args([
            "--workers",
            &workers.to_string(),
            "--queue",
            &queue.to_string(),
        ])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .context("cannot start wasd serve")?;
    let out = child.stdout.take().expect("piped");
    let mut line = String::new();
    BufReader::new(out).read_line(&mut line)?;
    let addr = line
        .split("http://")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|a| a.parse().ok());
    match addr {
        Some(addr) => Ok(Server { child, addr }),
        None => {
            let _ = child.kill();
            bail!("wasd serve did not report its address (got {line:?})")
        }
    }
}

impl Server {
    fn rss_kib(&self) -> u64 {
        std::fs::read_to_string(format!("/proc/{}/status", self.child.id()))
            .ok()
            .and_then(|s| {
                s.lines()
                    .find(|l| l.starts_with("VmRSS:"))
                    .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
            })
            .unwrap_or(0)
    }

    fn stop(mut self) -> Result<()> {
        let pid = self.child.id().to_string();
        let ok = Command::new("kill")
            .args(["-TERM", &pid])
            .status()?
            .success();
        if !ok {
            let _ = self.child.kill();
        }
        let st = self.child.wait()?;
        if !st.success() {
            bail!("wasd serve exited with {st} after SIGTERM");
        }
        Ok(())
    }
}

#[derive(Default)]
struct Phase {
    sent: usize,
    ok: usize,
    busy: usize,
    failed: usize,
    lost: usize,
    lat_ok: Vec<f64>,
    overhead_us: Vec<f64>,
    codec_us: Vec<f64>,
    queue_us: Vec<f64>,
    policy_us: Vec<f64>,
    elapsed: f64,
    first_failure: Option<String>,
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let i = ((v.len() as f64 - 1.0) * p).round() as usize;
    v[i]
}

/// The request body of client `i`: a stateful config's clients each run their own session (one
/// robot each, steps in order), a stateless config's send the plain OpenVLA body.
fn client_body(body: &[u8], stateful: bool, phase: &str, i: usize) -> Vec<u8> {
    if !stateful {
        return body.to_vec();
    }
    let plain = std::str::from_utf8(body).expect("the encoder writes UTF-8 JSON");
    let session = format!("loadtest-{}-{i}", phase.replace(' ', "-"));
    wasd_server::codec::with_session(plain, &session, None, false).into_bytes()
}

/// Closed-loop clients, one per entry of `bodies`: client `i` sends `requests` requests, its
/// bodies in turn.
fn drive(addr: SocketAddr, bodies: &[Vec<Vec<u8>>], requests: usize, timeout: Duration) -> Phase {
    let t0 = Instant::now();
    let results: Vec<Phase> = std::thread::scope(|s| {
        let hs: Vec<_> = bodies
            .iter()
            .map(|body| {
                s.spawn(move || {
                    let mut c = Client::new(addr, timeout);
                    let mut p = Phase::default();
                    for k in 0..requests {
                        p.sent += 1;
                        let t = Instant::now();
                        match c.post("/act", body[k % body.len()].as_slice()) {
                            Err(e) => {
                                p.lost += 1;
                                p.first_failure.get_or_insert(e.to_string());
                            }
                            Ok(r) if r.status == 200 => {
                                p.ok += 1;
                                p.lat_ok.push(t.elapsed().as_secs_f64());
                                let h = |n: &str| r.header(n).and_then(|v| v.parse::<f64>().ok());
                                if let Some(v) = h("x-wasd-overhead-us") {
                                    p.overhead_us.push(v);
                                }
                                if let (Some(d), Some(e)) =
                                    (h("x-wasd-decode-us"), h("x-wasd-encode-us"))
                                {
                                    p.codec_us.push(d + e);
                                }
                                if let Some(v) = h("x-wasd-queue-us") {
                                    p.queue_us.push(v);
                                }
                                if let Some(v) = h("x-wasd-policy-us") {
                                    p.policy_us.push(v);
                                }
                            }
                            Ok(r) if r.status == 503 => p.busy += 1,
                            Ok(r) => {
                                p.failed += 1;
                                p.first_failure
                                    .get_or_insert(format!("{} {}", r.status, r.text()));
                            }
                        }
                    }
                    p
                })
            })
            .collect();
        hs.into_iter()
            .map(|h| h.join().unwrap_or_default())
            .collect()
    });
    let mut all = Phase {
        elapsed: t0.elapsed().as_secs_f64(),
        ..Default::default()
    };
    for p in results {
        all.sent += p.sent;
        all.ok += p.ok;
        all.busy += p.busy;
        all.failed += p.failed;
        all.lost += p.lost;
        all.lat_ok.extend(p.lat_ok);
        all.overhead_us.extend(p.overhead_us);
        all.codec_us.extend(p.codec_us);
        all.queue_us.extend(p.queue_us);
        all.policy_us.extend(p.policy_us);
        if all.first_failure.is_none() {
            all.first_failure = p.first_failure;
        }
    }
    all
}

struct Row {
    name: String,
    workers: usize,
    clients: usize,
    queue: usize,
    p: Phase,
    rss: (u64, u64),
    /// Mean `x-wasd-overhead-us` of the phase's answers (set by `print_table`).
    overhead_mean_us: f64,
}

fn phase(
    a: &LoadtestArgs,
    (body, stateful): (&[u8], bool),
    name: &str,
    (workers, clients, queue, requests): (usize, usize, usize, usize),
) -> Result<Row> {
    let srv = start(&a.config, workers, queue, &[])?;
    let timeout = Duration::from_secs(a.client_timeout_s);
    // Warm-up: every worker decodes a few actions before the clock starts.
    let mut c = Client::new(srv.addr, timeout);
    let warm_up = client_body(body, stateful, &format!("{name}-warm-up"), 0);
    for _ in 0..workers * 2 {
        let r = c.post("/act", &warm_up)?;
        if r.status != 200 {
            bail!("warm-up request failed: {} {}", r.status, r.text());
        }
    }
    drop(c);
    let before = srv.rss_kib();
    let bodies: Vec<Vec<Vec<u8>>> = (0..clients)
        .map(|i| vec![client_body(body, stateful, name, i)])
        .collect();
    let p = drive(srv.addr, &bodies, requests, timeout);
    let after = srv.rss_kib();
    srv.stop()?;
    Ok(Row {
        name: name.into(),
        workers,
        clients,
        queue,
        p,
        rss: (before, after),
        overhead_mean_us: 0.0,
    })
}

/// Runs the three phases and prints the table.
pub fn run(a: LoadtestArgs) -> Result<()> {
    let img = crate::obs::load_png(&a.image)?;
    // A target that takes a robot state gets a fixed one (zeros: the load, not the action, is
    // measured here).
    let cfg = wasd_adapters::PolicyConfig::load(&a.config)?;
    let proprio = cfg
        .target_proprio()?
        .map(|p| vec![0.0f32; p.dim])
        .unwrap_or_default();
    // A config with episode state (KERV, HeiSD's hybrid drafter) is served per session.
    let stateful = cfg.build()?.has_episode_state();
    let body = wasd_server::codec::encode_request_with_proprio(
        img.height,
        img.width,
        &img.data,
        &a.instruction,
        None,
        &proprio,
        false,
    )
    .into_bytes();
    let what = match (&a.batching_sweep, &a.frames) {
        (Some(_), Some(dir)) => format!("the frames of {}", dir.display()),
        _ => format!(
            "body {} bytes ({}x{} image {})",
            body.len(),
            img.width,
            img.height,
            a.image.display()
        ),
    };
    let clients = match &a.batching_sweep {
        Some(list) => format!("clients {list}"),
        None => format!("{} clients", a.clients),
    };
    println!(
        "wasd loadtest: {} on 127.0.0.1; {clients} x {} requests; {what}{}",
        a.config.display(),
        a.requests,
        if stateful {
            "; stateful config: one session per client"
        } else {
            ""
        }
    );
    if let Some(list) = &a.batching_sweep {
        let frames = match &a.frames {
            Some(dir) => sweep::frame_bodies(dir, &cfg)?,
            None => vec![body],
        };
        return sweep::run(&a, list, &frames, stateful);
    }
    let mut rows = run_phases(&a, (&body, stateful))?;
    let problems = print_table(&mut rows);
    print_summary(&a, &rows);
    if !problems.is_empty() {
        bail!("load test failed:\n  {}", problems.join("\n  "));
    }
    println!("ok: no errors and no lost responses below capacity; past capacity only 503s");
    Ok(())
}

/// The single-worker, pool and (unless disabled) past-capacity phases, each on its own server.
fn run_phases(a: &LoadtestArgs, body: (&[u8], bool)) -> Result<Vec<Row>> {
    let mut rows = vec![phase(
        a,
        body,
        "single worker",
        (1, a.clients, a.clients, a.requests),
    )?];
    rows.push(phase(
        a,
        body,
        "pool",
        (a.workers, a.clients, a.clients, a.requests),
    )?);
    if a.overload_clients > 0 {
        rows.push(phase(
            a,
            body,
            "past capacity",
            (
                a.workers,
                a.overload_clients,
                a.overload_queue,
                a.overload_requests,
            ),
        )?);
    }
    Ok(rows)
}

/// Prints one line per phase; returns what went wrong (errors, lost responses, 503s below
/// capacity, counts that do not add up).
fn print_table(rows: &mut [Row]) -> Vec<String> {
    println!(
        "{:<14} {:>3} {:>7} {:>5} {:>5} {:>5} {:>4} {:>4} {:>4} {:>7} {:>7} {:>7} {:>17} {:>15} {:>15}",
        "phase", "wrk", "clients", "queue", "sent", "ok", "503", "fail", "lost", "req/s", "p50 ms", "p99 ms", "dec+enc µs m/p99", "queue µs m/p99", "RSS MiB bef→aft"
    );
    let mut problems = Vec::new();
    for r in rows.iter_mut() {
        let p = &mut r.p;
        let thr = p.ok as f64 / p.elapsed;
        let (p50, p99) = (
            pct(&mut p.lat_ok, 0.5) * 1e3,
            pct(&mut p.lat_ok, 0.99) * 1e3,
        );
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        let (cm, qm, om) = (mean(&p.codec_us), mean(&p.queue_us), mean(&p.overhead_us));
        let (c99, q99) = (pct(&mut p.codec_us, 0.99), pct(&mut p.queue_us, 0.99));
        println!(
            "{:<14} {:>3} {:>7} {:>5} {:>5} {:>5} {:>4} {:>4} {:>4} {:>7.1} {:>7.2} {:>7.2} {:>8.0}/{:<8.0} {:>7.0}/{:<7.0} {:>6.1}→{:<6.1}",
            r.name, r.workers, r.clients, r.queue, p.sent, p.ok, p.busy, p.failed, p.lost, thr, p50, p99, cm, c99, qm, q99,
            r.rss.0 as f64 / 1024.0, r.rss.1 as f64 / 1024.0
        );
        r.overhead_mean_us = om;
        if p.failed > 0 || p.lost > 0 {
            problems.push(format!(
                "{}: {} failed, {} lost (first: {:?})",
                r.name, p.failed, p.lost, p.first_failure
            ));
        }
        if r.name != "past capacity" && p.busy > 0 {
            problems.push(format!(
                "{}: {} requests got 503 below capacity",
                r.name, p.busy
            ));
        }
        if p.ok + p.busy + p.failed + p.lost != p.sent {
            problems.push(format!("{}: responses do not add up", r.name));
        }
    }
    problems
}

/// Scaling against the single worker, policy time and server overhead per request.
fn print_summary(a: &LoadtestArgs, rows: &[Row]) {
    let single = rows[0].p.ok as f64 / rows[0].p.elapsed;
    let pool = rows[1].p.ok as f64 / rows[1].p.elapsed;
    println!(
        "scaling: {} workers {:.1} req/s vs {} x single-worker {:.1} = {:.1} req/s ({:.0}% of linear; {} CPU cores on this machine)",
        a.workers, pool, a.workers, single, a.workers as f64 * single,
        100.0 * pool / (a.workers as f64 * single),
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    let mean_policy = |p: &Phase| p.policy_us.iter().sum::<f64>() / p.policy_us.len().max(1) as f64;
    println!(
        "policy time per request: {:.0} µs with 1 worker, {:.0} µs with {} (a CPU-bound pool on busy cores slows each call)",
        mean_policy(&rows[0].p), mean_policy(&rows[1].p), a.workers
    );
    for r in rows {
        println!(
            "server overhead per request ({}): {:.0} µs mean (decode + queue + encode; x-wasd-overhead-us)",
            r.name, r.overhead_mean_us
        );
    }
    if let Some(r) = rows.get(2) {
        if r.p.busy == 0 {
            println!("note: the past-capacity phase saw no 503 (the pool kept up); raise --overload-clients");
        }
    }
}
