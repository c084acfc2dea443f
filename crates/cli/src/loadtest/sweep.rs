//! `wasd loadtest --batching-sweep 1,4,8,16`: batching off and on in one run. One server per
//! mode (off: `--workers` workers; on: `--batch-workers` workers sharing a batcher), both up
//! at once; at every client count closed-loop clients drive off, on, on, off, half of
//! `--requests` per client each time (both modes side by side in time). The table
//! has throughput, p50 / p99 latency, failures, and the batcher's mean group size per stage
//! (from `/metrics`) for each point; the summary compares on with off per client count.

use std::path::Path;
use std::time::Duration;

use anyhow::{bail, Result};
use wasd_server::client::Client;

use super::{client_body, drive, pct, start, LoadtestArgs, Phase};

/// One measured point.
struct Point {
    batching: bool,
    workers: usize,
    clients: usize,
    p: Phase,
    /// Mean calls per batched group (vision, decoder) during the point; NaN when off.
    mean_batch: (f64, f64),
}

/// The request bodies of a recorded observation set (one per frame; its robot state where
/// the target takes one, zeros when the recording has none).
pub(super) fn frame_bodies(dir: &Path, cfg: &wasd_adapters::PolicyConfig) -> Result<Vec<Vec<u8>>> {
    let dim = cfg.target_proprio()?.map_or(0, |p| p.dim);
    let set = crate::obs::load_set(dir)?;
    if set.is_empty() {
        bail!("{}: no observations", dir.display());
    }
    Ok(set
        .iter()
        .map(|r| {
            let proprio = if dim == 0 {
                Vec::new()
            } else if r.proprio.len() == dim {
                r.proprio.clone()
            } else {
                vec![0.0; dim]
            };
            wasd_server::codec::encode_request_with_proprio(
                r.image.height,
                r.image.width,
                &r.image.data,
                &r.instruction,
                None,
                &proprio,
                false,
            )
            .into_bytes()
        })
        .collect())
}

/// The batcher's (sum, count) of `wasd_batch_size` per stage (vision, decoder).
fn batch_counts(addr: std::net::SocketAddr) -> [(f64, f64); 2] {
    let text = Client::new(addr, Duration::from_secs(10))
        .get("/metrics")
        .map(|r| r.text())
        .unwrap_or_default();
    let read = |name: &str| {
        text.lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    ["vision", "decoder"].map(|s| {
        (
            read(&format!("wasd_batch_size_sum{{stage=\"{s}\"}}")),
            read(&format!("wasd_batch_size_count{{stage=\"{s}\"}}")),
        )
    })
}

/// Client `i`'s bodies: every frame, starting at frame `i` (a session per client for a
/// stateful config).
fn bodies(frames: &[Vec<u8>], stateful: bool, tag: &str, clients: usize) -> Vec<Vec<Vec<u8>>> {
    (0..clients)
        .map(|i| {
            (0..frames.len())
                .map(|k| client_body(&frames[(i + k) % frames.len()], stateful, tag, i))
                .collect()
        })
        .collect()
}

/// One server (batching off or on), warmed up.
struct Mode {
    srv: super::Server,
    batching: bool,
    workers: usize,
}

fn start_mode(
    a: &LoadtestArgs,
    most: usize,
    frames: &[Vec<u8>],
    stateful: bool,
    batching: bool,
) -> Result<Mode> {
    let workers = match (batching, a.batch_workers) {
        (false, _) => a.workers,
        (true, 0) => most,
        (true, w) => w,
    };
    let mut extra = vec![
        "--batching".to_string(),
        if batching { "on" } else { "off" }.into(),
    ];
    if batching {
        extra.extend([
            "--batch-max".into(),
            a.batch_max.to_string(),
            "--batch-window-ms".into(),
            a.batch_window_ms.to_string(),
        ]);
    }
    let srv = start(&a.config, workers, most.max(workers), &extra)?;
    let timeout = Duration::from_secs(a.client_timeout_s);
    let tag = if batching { "on" } else { "off" };
    // Warm-up: every worker decodes a few actions before the clock starts.
    let warm = drive(
        srv.addr,
        &bodies(frames, stateful, &format!("{tag}-warm-up"), workers),
        3,
        timeout,
    );
    if warm.ok != warm.sent {
        bail!("warm-up failed: {:?}", warm.first_failure);
    }
    // The batcher remembers the warm-up's burst of requests in flight for a quarter second
    // (its vision groups would wait for that many): let it pass before the clock starts.
    std::thread::sleep(Duration::from_millis(600));
    Ok(Mode {
        srv,
        batching,
        workers,
    })
}

/// `requests` per client from `c` clients against `m`; with the batcher's (sum, count) of
/// group sizes per stage over the run.
fn measure(
    a: &LoadtestArgs,
    m: &Mode,
    c: usize,
    requests: usize,
    frames: &[Vec<u8>],
    stateful: bool,
) -> (Phase, [(f64, f64); 2]) {
    let tag = if m.batching { "on" } else { "off" };
    let before = batch_counts(m.srv.addr);
    let p = drive(
        m.srv.addr,
        &bodies(frames, stateful, &format!("{tag}-{c}"), c),
        requests,
        Duration::from_secs(a.client_timeout_s),
    );
    let after = batch_counts(m.srv.addr);
    let d = |i: usize| (after[i].0 - before[i].0, after[i].1 - before[i].1);
    (p, [d(0), d(1)])
}

/// Two halves of one point as one.
fn merge(mut x: Phase, y: Phase) -> Phase {
    x.sent += y.sent;
    x.ok += y.ok;
    x.busy += y.busy;
    x.failed += y.failed;
    x.lost += y.lost;
    x.lat_ok.extend(y.lat_ok);
    x.elapsed += y.elapsed;
    if x.first_failure.is_none() {
        x.first_failure = y.first_failure;
    }
    x
}

/// Both servers up at once; at every client count off, on, on, off (half the requests each
/// time), so that both modes of a point are measured side by side and a drift of the
/// machine's load over the point weighs on both alike.
fn sweep(
    a: &LoadtestArgs,
    counts: &[usize],
    frames: &[Vec<u8>],
    stateful: bool,
) -> Result<Vec<Point>> {
    let most = counts.iter().copied().max().unwrap_or(1);
    let off = start_mode(a, most, frames, stateful, false)?;
    let on = start_mode(a, most, frames, stateful, true)?;
    let half = a.requests.div_ceil(2);
    let mut points = Vec::with_capacity(2 * counts.len());
    for &c in counts {
        let (off1, _) = measure(a, &off, c, half, frames, stateful);
        let (on1, g1) = measure(a, &on, c, half, frames, stateful);
        let (on2, g2) = measure(a, &on, c, half, frames, stateful);
        let (off2, _) = measure(a, &off, c, half, frames, stateful);
        let mean = |i: usize| {
            let (s, n) = (g1[i].0 + g2[i].0, g1[i].1 + g2[i].1);
            if n > 0.0 {
                s / n
            } else {
                f64::NAN
            }
        };
        points.push(Point {
            batching: false,
            workers: off.workers,
            clients: c,
            p: merge(off1, off2),
            mean_batch: (f64::NAN, f64::NAN),
        });
        points.push(Point {
            batching: true,
            workers: on.workers,
            clients: c,
            p: merge(on1, on2),
            mean_batch: (mean(0), mean(1)),
        });
    }
    off.srv.stop()?;
    on.srv.stop()?;
    Ok(points)
}

/// Runs both modes, prints the table and the comparison; fails on any error, lost response or
/// 503 (the queue holds every client).
pub(super) fn run(a: &LoadtestArgs, list: &str, frames: &[Vec<u8>], stateful: bool) -> Result<()> {
    let counts: Vec<usize> = list
        .split(',')
        .map(|s| s.trim().parse::<usize>())
        .collect::<Result<_, _>>()
        .map_err(|e| anyhow::anyhow!("--batching-sweep `{list}`: {e}"))?;
    if counts.is_empty() || counts.contains(&0) || counts.iter().any(|&c| c > 256) {
        bail!("--batching-sweep: client counts from 1 to 256, comma-separated");
    }
    println!(
        "batching sweep: clients {counts:?}; {} frame(s) per client in turn; off: {} workers; on: batch_max {}, window {} ms",
        frames.len(),
        a.workers,
        a.batch_max,
        a.batch_window_ms
    );
    let mut points = sweep(a, &counts, frames, stateful)?;
    let problems = table(&mut points);
    summary(&points, &counts);
    if !problems.is_empty() {
        bail!("load test failed:\n  {}", problems.join("\n  "));
    }
    println!("ok: no errors, no lost responses, no 503");
    Ok(())
}

/// Prints the points; returns what went wrong.
fn table(points: &mut [Point]) -> Vec<String> {
    println!(
        "{:<8} {:>3} {:>7} {:>5} {:>5} {:>4} {:>4} {:>4} {:>7} {:>7} {:>7} {:>16}",
        "batching",
        "wrk",
        "clients",
        "sent",
        "ok",
        "503",
        "fail",
        "lost",
        "req/s",
        "p50 ms",
        "p99 ms",
        "mean batch v/d"
    );
    let mut problems = Vec::new();
    for pt in points.iter_mut() {
        let p = &mut pt.p;
        let thr = p.ok as f64 / p.elapsed;
        let (p50, p99) = (
            pct(&mut p.lat_ok, 0.5) * 1e3,
            pct(&mut p.lat_ok, 0.99) * 1e3,
        );
        let mb = if pt.batching {
            format!("{:.2}/{:.2}", pt.mean_batch.0, pt.mean_batch.1)
        } else {
            "-".into()
        };
        println!(
            "{:<8} {:>3} {:>7} {:>5} {:>5} {:>4} {:>4} {:>4} {:>7.1} {:>7.2} {:>7.2} {:>16}",
            if pt.batching { "on" } else { "off" },
            pt.workers,
            pt.clients,
            p.sent,
            p.ok,
            p.busy,
            p.failed,
            p.lost,
            thr,
            p50,
            p99,
            mb
        );
        let name = format!(
            "batching {} at {} clients",
            if pt.batching { "on" } else { "off" },
            pt.clients
        );
        if p.failed > 0 || p.lost > 0 || p.busy > 0 {
            problems.push(format!(
                "{name}: {} failed, {} lost, {} 503 (first: {:?})",
                p.failed, p.lost, p.busy, p.first_failure
            ));
        }
        if p.ok + p.busy + p.failed + p.lost != p.sent {
            problems.push(format!("{name}: responses do not add up"));
        }
    }
    problems
}

/// On vs off per client count, and p99 against the single-client p50.
fn summary(points: &[Point], counts: &[usize]) {
    let find = |on: bool, c: usize| points.iter().find(|p| p.batching == on && p.clients == c);
    let rps = |p: &Point| p.p.ok as f64 / p.p.elapsed;
    let mut p50_single = None;
    if let Some(p) = find(false, 1) {
        let mut l = p.p.lat_ok.clone();
        p50_single = Some(pct(&mut l, 0.5));
    }
    for &c in counts {
        let (Some(off), Some(on)) = (find(false, c), find(true, c)) else {
            continue;
        };
        let mut l = on.p.lat_ok.clone();
        let p99 = pct(&mut l, 0.99);
        let vs_single = p50_single.map_or(String::new(), |s| {
            format!(
                "; p99 on {:.2} ms = {:.2} x the 1-client p50 off",
                p99 * 1e3,
                p99 / s
            )
        });
        println!(
            "{c:>3} clients: on {:.1} req/s vs off {:.1} req/s = {:.2}x{vs_single}",
            rps(on),
            rps(off),
            rps(on) / rps(off)
        );
    }
}
