//! `wasd bench`: AR and speculative configurations side by side on recorded observations.
//!
//! Every configuration decodes every observation `repeat` times, interleaved round-robin (rep →
//! observation → config: the configs take turns on each frame) so that machine noise falls on
//! all of them alike; the paired speedup is the median over those turns of the reference's
//! latency over the config's on the same frame moments apart. Each configuration is
//! compared with the AR run of its own target and world bias (its *reference*; when the bench
//! has none, one is built from the config with the drafter removed and appended as an extra
//! row). Printed: per-query latency (median, p90), control rate, speedup against the reference
//! (named) and against the first configuration, target passes, accepted length, deviation from
//! the reference, per-stage medians, the time spent inside ONNX Runtime versus around it, the
//! decoder-side ceiling `(P + 6D) / (P + 2V)` from the reference's prefill `P` and AR decode step
//! `D` and the config's verify pass `V`, the adaptive shape's plan, and resident memory.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, Result};
use serde::Serialize;
use wasd_adapters::config::{DrafterConfig, VerifierConfig};
use wasd_adapters::{OnnxPolicy, PolicyConfig};
use wasd_spec_loop::{ImageView, Observation};

use crate::obs::{load_set, Recorded};

mod agreement;
mod print;

use agreement::{AgreeingDrafter, AgreementCounts, AgreementMode, ReferenceTokens};
use print::{
    print_agreement, print_auto, print_ceiling, print_latency, print_stages, print_target,
};

#[derive(clap::Args)]
pub struct BenchArgs {
    /// Policy configs; each is compared with the AR config of its own target and world bias
    /// (added when missing). The first is also the "vs first" column's baseline.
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
    /// Measuring instrument for lossless chain configs (not a decoding method): `native` counts
    /// how often each drafter's proposal equals its AR reference's token per action position;
    /// a comma list of rates (action positions 1, 2, ...; the last repeats) replaces every
    /// proposal by the reference's token with that probability, so acceptance is held at a
    /// chosen rate whatever the drafter (the scaling study's random-weight models).
    #[arg(long, value_parser = AgreementMode::parse)]
    agreement: Option<AgreementMode>,
    /// Seed of the imposed agreement's per-frame outcomes.
    #[arg(long, default_value_t = 0)]
    agreement_seed: u64,
    /// Decode the observations in file order as episodes (a new one wherever the instruction
    /// changes or the step does not increase), carrying each policy's episode state from frame
    /// to frame, as a robot would: what prefill drafting and KERV / HeiSD history need. Without
    /// it every frame is the first action of its own episode.
    #[arg(long)]
    episodes: bool,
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
    /// Against the AR run of the same target and world bias (`deviation_reference`).
    speedup_vs_baseline: f64,
    /// The median over timed queries of the reference's latency over this config's on the same
    /// frame in the same turn (robust to load that changes between turns).
    speedup_paired: f64,
    /// Against the first configuration.
    speedup_vs_first: f64,
    target_passes_per_action: f64,
    rounds_per_action: f64,
    accepted_length: f64,
    tokens_differing_from_baseline: f64,
    deviation_reference: String,
    /// Whether this row's reference was added by the bench (not among the given configs).
    added_reference: bool,
    autoregressive: bool,
    max_abs_action_diff: f64,
    stage_median_ms: Vec<(String, f64)>,
    onnx_run_ms_per_query: f64,
    target_host_overhead_pct: f64,
    preprocess_ms_per_query: f64,
    kv_gathers_per_query: f64,
    prefill_ms: f64,
    score_ms_per_round: f64,
    /// `shape = "auto"`: the chain length chosen for each count of decided tokens (1..H-1).
    auto_gamma: Option<Vec<usize>>,
    /// `shape = "auto"`: the cost model's expected decoding ms per action (plan, AR).
    auto_expected_ms: Option<(f64, f64)>,
    /// `shape = "auto"`: measured median round ms by chain length (first round, later rounds).
    auto_round_ms: Option<Vec<(f64, f64)>>,
    /// `shape = "auto"`: measured ms by chain length of later rounds: (draft, score, rest).
    auto_stage_ms: Option<Vec<(f64, f64, f64)>>,
    /// `shape = "auto"`: acceptance estimate per action position.
    auto_acceptance: Option<Vec<f64>>,
    /// `--agreement`: the real drafter's agreement with the reference per action position 1..
    agreement_native: Option<Vec<f64>>,
    /// `--agreement`: the agreement of the proposals the verifier saw, per position 1..
    agreement_delivered: Option<Vec<f64>>,
}

/// The median; NaN when empty. NaNs sort last (`total_cmp`), so they never panic.
fn median(v: &[f64]) -> f64 {
    quantile(v, |n| n / 2)
}

/// The 90th percentile (nearest rank); NaN when empty.
fn p90(v: &[f64]) -> f64 {
    quantile(v, |n| ((n as f64 * 0.9).ceil() as usize).clamp(1, n) - 1)
}

fn quantile(v: &[f64], index: impl Fn(usize) -> usize) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[index(s.len())]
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

const STAGES: [&str; 8] = [
    "vision", "wab", "prefill", "draft", "score", "verify", "commit", "glue",
];

struct Run {
    cfg: PolicyConfig,
    policy: OnnxPolicy,
    /// Added by the bench as the AR reference of another config.
    added: bool,
    lat: Vec<f64>,
    stages: Vec<[f64; 8]>,
    passes: u64,
    rounds: u64,
    accepted: u64,
    tokens: Vec<Vec<u32>>,
    actions: Vec<Vec<f64>>,
    prefill: Vec<f64>,
    score_per_round: Vec<f64>,
    /// `--agreement` counts of this run's drafter.
    agreement: Option<Arc<Mutex<AgreementCounts>>>,
}

impl Run {
    fn new(cfg: PolicyConfig, policy: OnnxPolicy, added: bool) -> Run {
        Run {
            cfg,
            policy,
            added,
            lat: vec![],
            stages: vec![],
            passes: 0,
            rounds: 0,
            accepted: 0,
            tokens: vec![],
            actions: vec![],
            prefill: vec![],
            score_per_round: vec![],
            agreement: None,
        }
    }

    /// Records one timed query.
    fn record(&mut self, out: &wasd_spec_loop::ActionOutput) {
        let s = &out.stats;
        let t = &s.times;
        self.lat.push(ms(t.total));
        self.stages.push([
            ms(t.vision),
            ms(t.world_bias),
            ms(t.prefill),
            ms(t.draft),
            ms(t.score),
            ms(t.verify),
            ms(t.commit),
            ms(t.glue() + t.decode),
        ]);
        self.passes += s.target_passes as u64;
        self.rounds += s.rounds as u64;
        self.accepted += s.accepted_tokens() as u64;
        self.prefill.push(ms(t.prefill));
        if s.rounds > 0 {
            self.score_per_round.push(ms(t.score) / s.rounds as f64);
        }
    }
}

/// Decodes one recorded frame; `new_episode`: reset the episode state (KERV's history, the
/// HeiSD hybrid drafter's window, the prefill draft) first, as `wasd act` does for every frame.
fn act(
    policy: &mut OnnxPolicy,
    o: &Recorded,
    new_episode: bool,
) -> Result<wasd_spec_loop::ActionOutput> {
    if new_episode {
        policy.reset_episode();
    }
    Ok(policy.act(&recorded_observation(o)?)?)
}

/// Which frames start an episode: every frame, or (`--episodes`) the first, and any whose
/// instruction differs from the previous frame's or whose step does not exceed it.
fn episode_starts(set: &[Recorded], episodes: bool) -> Vec<bool> {
    (0..set.len())
        .map(|i| {
            !episodes
                || i == 0
                || set[i].instruction != set[i - 1].instruction
                || set[i].step <= set[i - 1].step
        })
        .collect()
}

fn recorded_observation(o: &Recorded) -> Result<Observation<'_>> {
    Ok(Observation {
        image: ImageView::new(o.image.height, o.image.width, 3, &o.image.data)?,
        instruction: &o.instruction,
        step: o.step,
        proprio: &o.proprio,
    })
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
        runs.push(load_run(cfg, false, &set, &args)?);
    }
    add_missing_references(&mut runs, &set, &args)?;
    let (rss_loaded, _) = rss();
    println!(
        "wasd bench: {} configs x {} observations ({}) x {} repeats, 1 warm-up pass; ONNX Runtime, 1 intra-op thread",
        runs.len(),
        set.len(),
        args.observations.display(),
        args.repeat
    );
    let starts = episode_starts(&set, args.episodes);
    if args.episodes {
        println!(
            "episodes: {} (frames decoded in order, episode state carried)",
            starts.iter().filter(|&&s| s).count()
        );
    }
    match &args.agreement {
        None => warm_up(&mut runs, &set, &starts, |_| true)?,
        Some(mode) => {
            warm_up(&mut runs, &set, &starts, |r| r.policy.is_autoregressive())?;
            instrument_drafters(&mut runs, &set, mode, args.agreement_seed)?;
            warm_up(&mut runs, &set, &starts, |r| !r.policy.is_autoregressive())?;
            for c in runs.iter().filter_map(|r| r.agreement.as_ref()) {
                *c.lock()
                    .map_err(|_| anyhow::anyhow!("agreement counts poisoned"))? =
                    AgreementCounts::default();
            }
        }
    }
    measure(&mut runs, &set, &starts, args.repeat)?;
    let (rss_end, hwm) = rss();
    let rows = summarize(&mut runs, args.repeat * set.len(), set.len());
    print_latency(&rows);
    print_stages(&rows);
    print_target(&rows);
    print_ceiling(&rows);
    print_auto(&rows);
    print_agreement(&rows, args.agreement.as_ref());
    println!(
        "\nresident memory: {rss_loaded:.1} MiB after loading all configs, {rss_end:.1} MiB at the end (peak {hwm:.1} MiB)"
    );
    if let Some(path) = args.json {
        std::fs::write(&path, serde_json::to_string_pretty(&rows)?)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

/// Builds a config's policy and checks that the recording fits its target.
fn load_run(cfg: PolicyConfig, added: bool, set: &[Recorded], args: &BenchArgs) -> Result<Run> {
    let path = cfg.path.clone();
    let policy = cfg
        .build_onnx()
        .with_context(|| format!("building {}", path.display()))?;
    if let Some(p) = policy.target().proprio() {
        let model = &policy.target().manifest().name;
        for o in set {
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
    Ok(Run::new(cfg, policy, added))
}

/// Can `run` be another run's reference: plain AR of an exact target (no prefill reuse)?
fn is_reference(run: &Run) -> bool {
    run.policy.is_autoregressive() && run.policy.is_lossless()
}

/// Appends the AR run of every target + world bias that has speculative configs but no AR one:
/// the same config with the drafter and verifier removed.
fn add_missing_references(runs: &mut Vec<Run>, set: &[Recorded], args: &BenchArgs) -> Result<()> {
    let mut i = 0;
    while i < runs.len() {
        let cfg = &runs[i].cfg;
        let has_reference = runs
            .iter()
            .any(|b| is_reference(b) && b.cfg.same_model_as(cfg));
        if !has_reference {
            let mut ar = cfg.clone();
            ar.drafter = DrafterConfig::default();
            ar.verifier = VerifierConfig::default();
            ar.target.prefill_reuse = None;
            ar.name = Some(format!("{} [AR reference]", cfg.label()));
            let run = load_run(ar, true, set, args)?;
            runs.push(run);
        }
        i += 1;
    }
    Ok(())
}

/// One untimed pass per config that `which` selects (sessions warm, the adaptive shapes
/// calibrate).
fn warm_up(
    runs: &mut [Run],
    set: &[Recorded],
    starts: &[bool],
    which: impl Fn(&Run) -> bool,
) -> Result<()> {
    for r in runs.iter_mut().filter(|r| which(r)) {
        for (o, &start) in set.iter().zip(starts) {
            let out = act(&mut r.policy, o, start)?;
            r.tokens.push(out.tokens);
            r.actions.push(out.action);
        }
        r.policy.target_mut().reset_times();
    }
    Ok(())
}

/// `--agreement`: wraps the drafter of every speculative run in an [`AgreeingDrafter`] reading
/// the tokens its AR reference decoded in the warm-up. Lossless chain configs only: a relaxed
/// verifier would accept the imposed wrong drafts, and a tree is not a single proposal.
fn instrument_drafters(
    runs: &mut [Run],
    set: &[Recorded],
    mode: &AgreementMode,
    seed: u64,
) -> Result<()> {
    let reference = references(runs);
    let tokens: Vec<Vec<Vec<u32>>> = runs.iter().map(|r| r.tokens.clone()).collect();
    for (i, r) in runs.iter_mut().enumerate() {
        if r.policy.is_autoregressive() {
            continue;
        }
        let name = r.cfg.label();
        anyhow::ensure!(
            r.policy.is_lossless(),
            "--agreement: `{name}` has a relaxed verifier; the instrument is for lossless configs"
        );
        anyhow::ensure!(
            matches!(r.cfg.drafter.shape.as_str(), "chain" | "auto")
                && r.cfg.drafter.kind == "eagle",
            "--agreement: `{name}` is not an eagle chain (shape = \"chain\" or \"auto\")"
        );
        let mut truth = ReferenceTokens::default();
        for (o, t) in set.iter().zip(&tokens[reference[i]]) {
            truth.insert(&recorded_observation(o)?, t.clone());
        }
        let counts = Arc::new(Mutex::new(AgreementCounts::default()));
        let (truth, vocab) = (
            Arc::new(truth),
            wasd_spec_loop::TargetModel::info(r.policy.target()).vocab_size,
        );
        let c = counts.clone();
        r.policy.map_drafter(|inner| {
            Box::new(AgreeingDrafter::new(inner, truth, mode, seed, vocab, c))
        });
        r.agreement = Some(counts);
    }
    Ok(())
}

/// The timed passes, round-robin over configs. The tokens and actions compared between configs
/// are those of the last pass (an adaptive shape's steady state; the warm-up pass's when
/// `repeat = 0`).
fn measure(runs: &mut [Run], set: &[Recorded], starts: &[bool], repeat: usize) -> Result<()> {
    for rep in 0..repeat {
        for (i, o) in set.iter().enumerate() {
            for r in runs.iter_mut() {
                let out = act(&mut r.policy, o, starts[i])?;
                r.record(&out);
                if rep + 1 == repeat {
                    r.tokens[i] = out.tokens;
                    r.actions[i] = out.action;
                }
            }
        }
    }
    Ok(())
}

/// The AR run of the same target and world bias for every run (its own index if it is one).
fn references(runs: &[Run]) -> Vec<usize> {
    runs.iter()
        .map(|r| {
            runs.iter()
                .position(|b| is_reference(b) && b.cfg.same_model_as(&r.cfg))
                .unwrap_or(0)
        })
        .collect()
}

/// One row per run.
fn summarize(runs: &mut [Run], queries: usize, frames: usize) -> Vec<Row> {
    let n = queries as f64;
    let reference = references(runs);
    let medians: Vec<f64> = runs.iter().map(|r| median(&r.lat)).collect();
    let latencies: Vec<Vec<f64>> = runs.iter().map(|r| r.lat.clone()).collect();
    let labels: Vec<String> = runs.iter().map(|r| r.cfg.label()).collect();
    let all_tokens: Vec<Vec<Vec<u32>>> = runs.iter().map(|r| r.tokens.clone()).collect();
    let all_actions: Vec<Vec<Vec<f64>>> = runs.iter().map(|r| r.actions.clone()).collect();
    let mut rows = Vec::new();
    for (ri, r) in runs.iter_mut().enumerate() {
        let base_tokens = &all_tokens[reference[ri]];
        let base_actions = &all_actions[reference[ri]];
        let med = medians[ri];
        let differing: usize = r
            .tokens
            .iter()
            .zip(base_tokens)
            .map(|(a, b)| a.iter().zip(b).filter(|(x, y)| x != y).count())
            .sum();
        let token_count: usize = base_tokens.iter().map(Vec::len).sum();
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
        let stage_median = STAGES
            .iter()
            .enumerate()
            .map(|(i, name)| {
                let v: Vec<f64> = r.stages.iter().map(|s| s[i]).collect();
                (name.to_string(), median(&v))
            })
            .collect();
        let rounds = r.rounds as f64;
        let horizon = r.policy.codec().tokens_per_action();
        let shape = r.policy.auto_shape();
        let auto = shape.map(|s| s.frozen_plan().cloned().unwrap_or_else(|| s.current_plan()));
        let agreement = r
            .agreement
            .as_ref()
            .and_then(|c| c.lock().ok().map(|c| c.clone()));
        rows.push(Row {
            name: r.cfg.label(),
            config: r.cfg.path.display().to_string(),
            lossless: r.policy.is_lossless(),
            queries: r.lat.len(),
            median_ms: med,
            p90_ms: p90(&r.lat),
            hz: 1e3 / med,
            speedup_vs_baseline: medians[reference[ri]] / med,
            speedup_paired: median(
                &latencies[reference[ri]]
                    .iter()
                    .zip(&r.lat)
                    .map(|(b, x)| b / x)
                    .collect::<Vec<f64>>(),
            ),
            speedup_vs_first: medians[0] / med,
            target_passes_per_action: r.passes as f64 / n,
            rounds_per_action: rounds / n,
            accepted_length: if rounds > 0.0 {
                1.0 + r.accepted as f64 / rounds
            } else {
                1.0
            },
            tokens_differing_from_baseline: differing as f64 / token_count.max(1) as f64,
            deviation_reference: labels[reference[ri]].clone(),
            added_reference: r.added,
            autoregressive: r.policy.is_autoregressive(),
            max_abs_action_diff: max_diff,
            stage_median_ms: stage_median,
            onnx_run_ms_per_query: onnx / n,
            target_host_overhead_pct: 100.0 * (total - onnx - ms(rt.preprocess)) / onnx,
            preprocess_ms_per_query: ms(rt.preprocess) / n,
            kv_gathers_per_query: gathers as f64 / (n + frames as f64),
            prefill_ms: median(&r.prefill),
            score_ms_per_round: median(&r.score_per_round),
            auto_gamma: auto.as_ref().map(|p| p.gamma[1..horizon].to_vec()),
            auto_expected_ms: auto
                .as_ref()
                .map(|p| (1e3 * p.expected, 1e3 * p.autoregressive)),
            auto_round_ms: shape.map(|s| {
                (0..=s.config().max_gamma)
                    .map(|g| {
                        let c = |first| s.cost(first, g).map_or(f64::NAN, |c| 1e3 * c);
                        (c(true), c(false))
                    })
                    .collect()
            }),
            auto_stage_ms: shape.map(|s| {
                (0..=s.config().max_gamma)
                    .map(|g| {
                        let (d, sc, r) = s.stage_costs(false, g);
                        let f = |x: Option<f64>| x.map_or(f64::NAN, |x| 1e3 * x);
                        (f(d), f(sc), f(r))
                    })
                    .collect()
            }),
            auto_acceptance: shape.map(|s| s.acceptance().by_position[1..horizon].to_vec()),
            agreement_native: agreement.as_ref().map(|c| c.native.rates(horizon)),
            agreement_delivered: agreement.as_ref().map(|c| c.delivered.rates(horizon)),
        });
    }
    rows
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_survive_nan_and_empty_input() {
        assert!(median(&[]).is_nan());
        assert!(p90(&[]).is_nan());
        assert_eq!(median(&[3.0, f64::NAN, 1.0, 2.0, 0.5]), 2.0);
        assert_eq!(
            p90(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0]),
            9.0
        );
        assert_eq!(p90(&[4.0]), 4.0);
    }
}
