//! `wasd bench`: AR and speculative configurations side by side on recorded observations.
//!
//! Every configuration decodes every observation `repeat` times, interleaved round-robin (rep →
//! config → observation) so that machine noise falls on all of them alike. Printed: per-query
//! latency (median, p90), control rate, speedup against the first configuration measured in the
//! same run, target passes, accepted length, deviation from the first configuration, per-stage
//! medians, the time spent inside ONNX Runtime versus around it, the decoder-side ceiling
//! `(P + 6D) / (P + 2V)` from the measured prefill `P`, AR decode step `D` and verify pass `V`,
//! and resident memory.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use serde::Serialize;
use wasd_adapters::{OnnxPolicy, PolicyConfig};
use wasd_spec_loop::{ImageView, Observation};

use crate::obs::{load_set, Recorded};

#[derive(clap::Args)]
pub struct BenchArgs {
    /// Policy configs; the first is the baseline (normally the AR target).
    #[arg(long = "config", required = true, num_args = 1..)]
    configs: Vec<PathBuf>,
    /// Folder with observations.json and its PNGs.
    #[arg(long, default_value = "fixtures/observations/tiny")]
    observations: PathBuf,
    /// Passes over the observations per configuration (after one warm-up pass).
    #[arg(long, default_value_t = 20)]
    repeat: usize,
    /// Also write the results as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Default, Serialize)]
struct Row {
    name: String,
    config: String,
    lossless: bool,
    queries: usize,
    median_ms: f64,
    p90_ms: f64,
    hz: f64,
    speedup_vs_baseline: f64,
    target_passes_per_action: f64,
    rounds_per_action: f64,
    accepted_length: f64,
    tokens_differing_from_baseline: f64,
    deviation_reference: String,
    autoregressive: bool,
    max_abs_action_diff: f64,
    stage_median_ms: Vec<(String, f64)>,
    onnx_run_ms_per_query: f64,
    target_host_overhead_pct: f64,
    preprocess_ms_per_query: f64,
    kv_gathers_per_query: f64,
    prefill_ms: f64,
    score_ms_per_round: f64,
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn p90(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[((v.len() as f64 * 0.9).ceil() as usize).min(v.len()) - 1]
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn rss() -> (f64, f64) {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let get = |k: &str| {
        s.lines()
            .find(|l| l.starts_with(k))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse::<f64>().ok())
            .map(|kb| kb / 1024.0)
            .unwrap_or(f64::NAN)
    };
    (get("VmRSS:"), get("VmHWM:"))
}

struct Run {
    cfg: PolicyConfig,
    policy: OnnxPolicy,
    lat: Vec<f64>,
    stages: Vec<[f64; 8]>,
    passes: u64,
    rounds: u64,
    accepted: u64,
    tokens: Vec<Vec<u32>>,
    actions: Vec<Vec<f64>>,
    prefill: Vec<f64>,
    score_per_round: Vec<f64>,
}

/// Decodes one recorded frame as the first action of its own episode (the episode state of
/// KERV / the HeiSD hybrid drafter is reset first), as `wasd act` does: recorded frames of
/// different tasks and steps are not one episode, so none carries state into the next.
fn act(policy: &mut OnnxPolicy, o: &Recorded) -> Result<wasd_spec_loop::ActionOutput> {
    policy.reset_episode();
    let obs = Observation {
        image: ImageView::new(o.image.height, o.image.width, 3, &o.image.data)?,
        instruction: &o.instruction,
        step: o.step,
        proprio: &o.proprio,
    };
    Ok(policy.act(&obs)?)
}

pub fn run(args: BenchArgs) -> Result<()> {
    let set = load_set(&args.observations)?;
    anyhow::ensure!(
        !set.is_empty(),
        "no observations in {}",
        args.observations.display()
    );
    let mut runs = Vec::new();
    for path in &args.configs {
        let cfg = PolicyConfig::load(path)?;
        let policy = cfg
            .build_onnx()
            .with_context(|| format!("building {}", path.display()))?;
        if let Some(p) = policy.target().proprio() {
            let model = &policy.target().manifest().name;
            for o in &set {
                p.check(model, &o.proprio).with_context(|| {
                    format!(
                        "{}: the target takes a robot state, and recorded observation {} in \
                         {} does not fit it (add \"proprio\": [{} numbers] to its entry)",
                        path.display(),
                        o.path.display(),
                        args.observations.join("observations.json").display(),
                        p.dim
                    )
                })?;
            }
        }
        runs.push(Run {
            cfg,
            policy,
            lat: vec![],
            stages: vec![],
            passes: 0,
            rounds: 0,
            accepted: 0,
            tokens: vec![],
            actions: vec![],
            prefill: vec![],
            score_per_round: vec![],
        });
    }
    let (rss_loaded, _) = rss();
    println!(
        "wasd bench: {} configs x {} observations ({}) x {} repeats, 1 warm-up pass; ONNX Runtime, 1 intra-op thread",
        runs.len(),
        set.len(),
        args.observations.display(),
        args.repeat
    );
    for r in &mut runs {
        for o in &set {
            let out = act(&mut r.policy, o)?;
            r.tokens.push(out.tokens);
            r.actions.push(out.action);
        }
        r.policy.target_mut().reset_times();
    }
    for _ in 0..args.repeat {
        for r in &mut runs {
            for o in &set {
                let out = act(&mut r.policy, o)?;
                let s = &out.stats;
                let t = &s.times;
                r.lat.push(ms(t.total));
                r.stages.push([
                    ms(t.vision),
                    ms(t.world_bias),
                    ms(t.prefill),
                    ms(t.draft),
                    ms(t.score),
                    ms(t.verify),
                    ms(t.commit),
                    ms(t.glue() + t.decode),
                ]);
                r.passes += s.target_passes as u64;
                r.rounds += s.rounds as u64;
                r.accepted += s.accepted_tokens() as u64;
                r.prefill.push(ms(t.prefill));
                if s.rounds > 0 {
                    r.score_per_round.push(ms(t.score) / s.rounds as f64);
                }
            }
        }
    }
    let (rss_end, hwm) = rss();
    let n = (args.repeat * set.len()) as f64;
    let base_median = median(&mut runs[0].lat.clone());
    // Deviation is measured against the AR run of the same target and world bias when the
    // bench has one (the lossless reference), else against the first configuration.
    let reference: Vec<usize> = runs
        .iter()
        .map(|r| {
            runs.iter()
                .position(|b| b.policy.is_autoregressive() && b.cfg.same_model_as(&r.cfg))
                .unwrap_or(0)
        })
        .collect();
    let labels: Vec<String> = runs.iter().map(|r| r.cfg.label()).collect();
    let all_tokens: Vec<Vec<Vec<u32>>> = runs.iter().map(|r| r.tokens.clone()).collect();
    let all_actions: Vec<Vec<Vec<f64>>> = runs.iter().map(|r| r.actions.clone()).collect();
    let stage_names = [
        "vision", "wab", "prefill", "draft", "score", "verify", "commit", "glue",
    ];
    let mut rows = Vec::new();
    for (ri, r) in runs.iter_mut().enumerate() {
        let base_tokens = &all_tokens[reference[ri]];
        let base_actions = &all_actions[reference[ri]];
        let med = median(&mut r.lat.clone());
        let differing: usize = r
            .tokens
            .iter()
            .zip(base_tokens)
            .map(|(a, b)| a.iter().zip(b).filter(|(x, y)| x != y).count())
            .sum();
        let max_diff = r
            .actions
            .iter()
            .zip(base_actions)
            .flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs()))
            .fold(0.0, f64::max);
        let rt = r.policy.target().run_times();
        let onnx = ms(rt.decoder_run + rt.embed_run + rt.vision_run);
        let total = ms(rt.total);
        let (gathers, _) = r.policy.target().cache_ops();
        let mut stage_median = Vec::new();
        for (i, name) in stage_names.iter().enumerate() {
            let mut v: Vec<f64> = r.stages.iter().map(|s| s[i]).collect();
            stage_median.push((name.to_string(), median(&mut v)));
        }
        let rounds = r.rounds as f64;
        rows.push(Row {
            name: r.cfg.label(),
            config: r.cfg.path.display().to_string(),
            lossless: r.policy.is_lossless(),
            queries: r.lat.len(),
            median_ms: med,
            p90_ms: p90(&mut r.lat.clone()),
            hz: 1e3 / med,
            speedup_vs_baseline: base_median / med,
            target_passes_per_action: r.passes as f64 / n,
            rounds_per_action: rounds / n,
            accepted_length: if rounds > 0.0 {
                1.0 + r.accepted as f64 / rounds
            } else {
                1.0
            },
            tokens_differing_from_baseline: differing as f64 / (base_tokens.len() * 7) as f64,
            deviation_reference: labels[reference[ri]].clone(),
            autoregressive: r.policy.is_autoregressive(),
            max_abs_action_diff: max_diff,
            stage_median_ms: stage_median,
            onnx_run_ms_per_query: onnx / n,
            target_host_overhead_pct: 100.0 * (total - onnx - ms(rt.preprocess)) / onnx,
            preprocess_ms_per_query: ms(rt.preprocess) / n,
            kv_gathers_per_query: gathers as f64 / (n + set.len() as f64),
            prefill_ms: median(&mut r.prefill.clone()),
            score_ms_per_round: median(&mut r.score_per_round.clone()),
        });
    }

    // the name column fits the longest label, so long config names keep the columns aligned
    let label = |r: &Row| format!("{}{}", r.name, if r.lossless { "" } else { " (lossy)" });
    let w = rows
        .iter()
        .map(|r| label(r).len())
        .max()
        .unwrap_or(0)
        .max(40);
    println!(
        "\n{:<w$} {:>9} {:>8} {:>7} {:>8} {:>8} {:>9} {:>9} {:>10}",
        "config", "median ms", "p90 ms", "Hz", "speedup", "passes", "acc.len", "tok!=AR", "max|da|"
    );
    for r in &rows {
        println!(
            "{:<w$} {:>9.3} {:>8.3} {:>7.1} {:>7.2}x {:>8.2} {:>9.2} {:>8.1}% {:>10.4}",
            label(r),
            r.median_ms,
            r.p90_ms,
            r.hz,
            r.speedup_vs_baseline,
            r.target_passes_per_action,
            r.accepted_length,
            100.0 * r.tokens_differing_from_baseline,
            r.max_abs_action_diff
        );
    }
    println!(
        "speedup: against the first config, same run. tok!=AR / max|da|: tokens and action values \
         that differ from the AR run of the same target and world bias (the lossless reference)."
    );
    println!("\nper-stage medians per query (ms):");
    print!("{:<w$}", "config");
    for s in stage_names {
        print!(" {s:>8}");
    }
    println!();
    for r in &rows {
        print!("{:<w$}", r.name);
        for (_, v) in &r.stage_median_ms {
            print!(" {v:>8.3}");
        }
        println!();
    }
    println!(
        "\ntarget: time inside Session::run, and what the target adds around it: marshalling + cache \
         handling (as % of Session::run), and image preprocessing + tokenization:"
    );
    for r in &rows {
        println!(
            "{:<w$} onnx {:>7.3} ms/query, marshalling+cache {:>5.1}%, preprocess {:.3} ms/query, KV gathers/query {:.2}",
            r.name,
            r.onnx_run_ms_per_query,
            r.target_host_overhead_pct,
            r.preprocess_ms_per_query,
            r.kv_gathers_per_query
        );
    }
    let (p, d) = (rows[0].prefill_ms, rows[0].score_ms_per_round);
    if rows[0].rounds_per_action >= 5.0 {
        println!(
            "\ndecoder ceiling (P + 6D) / (P + 2V) with P = {p:.3} ms, D = {d:.3} ms (from {}):",
            rows[0].name
        );
        for r in rows.iter().skip(1).filter(|r| !r.autoregressive) {
            let v = r.score_ms_per_round;
            let ceiling = (p + 6.0 * d) / (p + 2.0 * v);
            println!(
                "{:<w$} V = {v:.3} ms, ceiling {ceiling:.2}x, measured {:.2}x = {:.0}% of it",
                r.name,
                r.speedup_vs_baseline,
                100.0 * r.speedup_vs_baseline / ceiling
            );
        }
    }
    println!(
        "\nresident memory: {rss_loaded:.1} MiB after loading all configs, {rss_end:.1} MiB at the end (peak {hwm:.1} MiB)"
    );
    if let Some(path) = args.json {
        std::fs::write(&path, serde_json::to_string_pretty(&rows)?)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}
