//! The `wasd` command line: `act`, `bench`, `inspect`, `demo`, `serve`, `loadtest`.
//!
//! `wasd demo` runs the generic speculative loop on the synthetic test doubles of
//! `wasd-spec-loop` (no model files needed) and prints, for the autoregressive baseline and for
//! each speculative configuration side by side, target passes, accepted length and deviation
//! from AR. It shows what the statistics mean; latency numbers here are host-side only.

mod bench;
mod loadtest;
mod obs;
mod serve;

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use wasd_spec_loop::test_support::{
    test_image, DraftBehavior, DraftShape, SyntheticDrafter, SyntheticTarget,
};
use wasd_spec_loop::{
    Eagle2Config, ImageView, NoWorldBias, Observation, Policy, QueryStats, Verifier,
};
use wasd_verifiers::{Exact, Rho};

#[derive(Parser)]
#[command(
    name = "wasd",
    version,
    about = "World-aware speculative decoding for VLA policies"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Decode one action for an image and an instruction; print it and its statistics.
    Act(ActArgs),
    /// AR vs speculative configurations side by side on recorded observations.
    Bench(bench::BenchArgs),
    /// Show a model directory's manifest and every ONNX input/output, checked against it.
    Inspect(InspectArgs),
    /// Decode actions with synthetic test-double models: AR vs speculative configurations.
    Demo(DemoArgs),
    /// Serve a policy over HTTP, wire-compatible with OpenVLA's deploy.py (POST /act).
    Serve(serve::ServeArgs),
    /// Bounded loopback load test: single worker vs a pool, then past capacity (503s).
    Loadtest(loadtest::LoadtestArgs),
}

#[derive(clap::Args)]
struct ActArgs {
    /// Policy config (TOML).
    #[arg(long)]
    config: PathBuf,
    /// RGB PNG image.
    #[arg(long)]
    image: PathBuf,
    /// Task instruction.
    #[arg(long)]
    instruction: String,
    /// Control step within the episode.
    #[arg(long, default_value_t = 0)]
    step: usize,
    /// Robot state for a target that declares `proprio` in its manifest, comma-separated
    /// (e.g. `--proprio 0.039,-0.039`); ignored by other targets.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    proprio: Vec<f32>,
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args)]
struct InspectArgs {
    /// Model directory (with manifest.json), or a set of them (e.g. `models/libero_object`):
    /// then every sub-directory with a manifest is inspected.
    dir: PathBuf,
    /// Instead of the checks, print the prompt token ids the runtime builds for this
    /// instruction (BOS, the template, the append rule), one JSON line per `--prompt-ids`.
    #[arg(long = "prompt-ids", value_name = "INSTRUCTION")]
    prompt_ids: Vec<String>,
}

fn act(args: ActArgs) -> Result<()> {
    let cfg = wasd_adapters::PolicyConfig::load(&args.config)?;
    let mut policy = cfg.build()?;
    let img = obs::load_png(&args.image)?;
    let o = Observation {
        image: ImageView::new(img.height, img.width, 3, &img.data)?,
        instruction: &args.instruction,
        step: args.step,
        proprio: &args.proprio,
    };
    let out = policy.act(&o)?;
    let s = &out.stats;
    let t = &s.times;
    let us = |d: std::time::Duration| d.as_secs_f64() * 1e6;
    if args.json {
        let v = serde_json::json!({
            "action": out.action,
            "tokens": out.tokens,
            "lossless": policy.is_lossless(),
            "stats": wasd_server::app::stats_json(s),
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "config   {} ({})",
            cfg.label(),
            if policy.is_lossless() {
                "lossless"
            } else {
                "lossy"
            }
        );
        println!("action   {:?}", out.action);
        println!("tokens   {:?}", out.tokens);
        println!(
            "passes   {} target ({} rounds, {} skipped), {} drafter calls; accepted length {:.2}; per round {:?}",
            s.target_passes, s.rounds, s.skipped_rounds, s.drafter_calls, s.mean_accepted_length(), s.accepted_per_round
        );
        println!(
            "time µs  total {:.0}: vision {:.0}, world bias {:.0}, prefill {:.0}, draft {:.0}, score {:.0}, verify {:.0}, commit {:.0}, glue {:.0}",
            us(t.total), us(t.vision), us(t.world_bias), us(t.prefill), us(t.draft), us(t.score), us(t.verify), us(t.commit), us(t.glue() + t.decode)
        );
    }
    Ok(())
}

fn inspect(args: InspectArgs) -> Result<()> {
    if !args.prompt_ids.is_empty() {
        return print_prompt_ids(&args.dir, &args.prompt_ids);
    }
    if args.dir.join("manifest.json").is_file() {
        return inspect_model(&args.dir);
    }
    let models = model_dirs_in(&args.dir)?;
    if models.is_empty() {
        bail!(
            "{}: no manifest.json here or in any sub-directory: not a model directory or a set of them",
            args.dir.display()
        );
    }
    println!("{}: a set of {} models", args.dir.display(), models.len());
    let mut failed = Vec::new();
    for dir in &models {
        println!("\n== {}", dir.display());
        if let Err(e) = inspect_model(dir) {
            println!("ERROR: {e:#}");
            failed.push(dir.display().to_string());
        }
    }
    if !failed.is_empty() {
        bail!(
            "{} of {} models fail: {}",
            failed.len(),
            models.len(),
            failed.join(", ")
        );
    }
    println!("\nall {} models fit the contract", models.len());
    Ok(())
}

/// `wasd inspect DIR --prompt-ids TEXT`: the target's prompt ids for each instruction, as the
/// runtime tokenizes them (for comparing with another tokenizer).
fn print_prompt_ids(dir: &std::path::Path, instructions: &[String]) -> Result<()> {
    use wasd_onnx::manifest::Manifest;
    let m = Manifest::load(dir)?;
    let spec = m.section(&m.prompt, "prompt")?.clone();
    let prompter = wasd_adapters::Prompter::load(&m.require_file("tokenizer")?, spec)?;
    for instruction in instructions {
        let ids = prompter.prompt_ids(instruction)?;
        println!(
            "{}",
            serde_json::json!({"instruction": instruction, "ids": ids})
        );
    }
    Ok(())
}

/// The immediate sub-directories of `dir` that hold a `manifest.json`, sorted by name.
fn model_dirs_in(dir: &std::path::Path) -> Result<Vec<PathBuf>> {
    let entries =
        std::fs::read_dir(dir).with_context(|| format!("cannot read {}", dir.display()))?;
    let mut models = Vec::new();
    for entry in entries {
        let path = entry?.path();
        if path.join("manifest.json").is_file() {
            models.push(path);
        }
    }
    models.sort();
    Ok(models)
}

fn inspect_model(dir: &std::path::Path) -> Result<()> {
    use wasd_onnx::manifest::Manifest;
    let m = Manifest::load(dir)?;
    println!(
        "{} `{}` ({}), hidden {}",
        m.kind, m.name, m.format, m.hidden_size
    );
    if let Some(d) = &m.decoder {
        println!(
            "decoder  {} layers, {} KV heads x {}, vocab {}, attention {}, hidden_states {}",
            d.num_layers, d.num_kv_heads, d.head_dim, d.vocab_size, d.attention, d.hidden_states
        );
    }
    if let Some(i) = &m.image {
        println!(
            "image    {}x{}x{} {} mean {:?} std {:?}",
            i.height, i.width, i.channels, i.layout, i.mean, i.std
        );
    }
    if let Some(p) = &m.prompt {
        println!(
            "prompt   {:?} (lowercase {}, bos {}, append {:?}, layout {:?})",
            p.template, p.lowercase, p.bos_token_id, p.append_token_id, p.layout
        );
    }
    if let Some(p) = &m.proprio {
        println!(
            "proprio  {} (vision_encoder input `proprio` [batch, {}]){}",
            p.describe(),
            p.dim,
            p.source
                .as_deref()
                .map(|s| format!(": {s}"))
                .unwrap_or_default()
        );
    }
    if let Some(a) = &m.action {
        println!(
            "action   {} base {:?} bins {:?} dims {}, stats {:?} (default {:?})",
            a.codec,
            a.vocab_base,
            a.bins,
            a.dims,
            a.norm_stats.keys().collect::<Vec<_>>(),
            a.default_unnorm_key
        );
    }
    let mut failures = 0;
    for (role, file) in &m.files {
        if !file.ends_with(".onnx") {
            let ok = m.dir.join(file).is_file();
            println!(
                "\n{role}: {file} {}",
                if ok { "(present)" } else { "MISSING" }
            );
            failures += usize::from(!ok);
            continue;
        }
        println!("\n{role}: {file}");
        let declared = m.tensors_of(role);
        match wasd_onnx::Model::load(&m.dir.join(file), role, declared, &Default::default()) {
            Ok(model) => {
                for line in model.describe() {
                    println!("  {line}");
                }
                println!(
                    "  {}",
                    if declared.is_some() {
                        "ok: matches the manifest"
                    } else {
                        "ok (the manifest declares no tensors for it)"
                    }
                );
            }
            Err(e) => {
                failures += 1;
                println!("  ERROR: {e}");
            }
        }
    }
    if m.kind == "target" && failures == 0 {
        wasd_adapters::OnnxTarget::load(dir, &Default::default())?;
        println!(
            "\ntarget loads: tokenizer, vision encoder, embeddings and decoder fit the contract"
        );
    }
    if failures > 0 {
        bail!("{failures} file(s) do not match the contract");
    }
    Ok(())
}

#[derive(clap::Args)]
struct DemoArgs {
    /// Actions (control queries) to decode per configuration.
    #[arg(long, default_value_t = 200)]
    actions: usize,
    /// Seed of the synthetic target.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Drafter behaviour: perfect, off-by:K, random, adversarial:RHO.
    #[arg(long, default_value = "off-by:3")]
    drafter: String,
    /// Draft shape: chain:GAMMA or tree:TOTAL,DEPTH,TOPK.
    #[arg(long, default_value = "tree:50,4,8")]
    shape: String,
    /// Tolerances to run the Spec-VLA verifier with (0 = lossless).
    #[arg(long, value_delimiter = ',', default_value = "0,5,10,15,20")]
    rho: Vec<f64>,
    /// Largest bin step between consecutive reference tokens (smooth synthetic "trajectories").
    #[arg(long, default_value_t = 6)]
    smoothness: u32,
}

fn parse_behavior(s: &str, seed: u64) -> Result<DraftBehavior> {
    Ok(match s.split_once(':') {
        None if s == "perfect" => DraftBehavior::Perfect,
        None if s == "random" => DraftBehavior::Random(seed),
        Some(("off-by", k)) => {
            DraftBehavior::OffBy(k.parse().context("off-by:K needs an integer")?)
        }
        Some(("adversarial", r)) => {
            DraftBehavior::Adversarial(r.parse().context("adversarial:RHO needs an integer")?)
        }
        _ => bail!("unknown drafter `{s}` (perfect, off-by:K, random, adversarial:RHO)"),
    })
}

fn parse_shape(s: &str) -> Result<DraftShape> {
    match s.split_once(':') {
        Some(("chain", g)) => Ok(DraftShape::Chain(g.parse().context("chain:GAMMA")?)),
        Some(("tree", spec)) => {
            let v: Vec<usize> = spec
                .split(',')
                .map(|x| x.parse())
                .collect::<Result<_, _>>()
                .context("tree:TOTAL,DEPTH,TOPK")?;
            if v.len() != 3 {
                bail!("tree:TOTAL,DEPTH,TOPK needs three numbers");
            }
            Ok(DraftShape::Tree(Eagle2Config {
                total_tokens: v[0],
                depth: v[1],
                top_k: v[2],
            }))
        }
        _ => bail!("unknown shape `{s}` (chain:GAMMA or tree:TOTAL,DEPTH,TOPK)"),
    }
}

struct Summary {
    name: String,
    passes: f64,
    mal: f64,
    deviation: f64,
    host_us: f64,
}

fn run<V: Verifier>(
    name: String,
    target: &SyntheticTarget,
    drafter: Option<SyntheticDrafter>,
    verifier: V,
    args: &DemoArgs,
    reference: Option<&[Vec<u32>]>,
) -> Result<(Summary, Vec<Vec<u32>>)> {
    let mut policy = Policy::new(
        target.clone(),
        drafter,
        verifier,
        NoWorldBias,
        Box::new(target.codec()),
    )?;
    let mut all = Vec::with_capacity(args.actions);
    let mut agg = QueryStats::default();
    let mut differing = 0usize;
    for i in 0..args.actions {
        let pixels = test_image(args.seed ^ i as u64, 8, 8);
        let obs = Observation {
            image: ImageView::new(8, 8, 3, &pixels)?,
            instruction: "put the black bowl on the plate",
            step: i,
            proprio: &[],
        };
        let out = policy.act(&obs)?;
        if let Some(r) = reference {
            differing += out.tokens.iter().zip(&r[i]).filter(|(a, b)| a != b).count();
        }
        agg.target_passes += out.stats.target_passes;
        agg.rounds += out.stats.rounds;
        agg.accepted_per_round
            .extend_from_slice(&out.stats.accepted_per_round);
        agg.times.add(&out.stats.times);
        all.push(out.tokens);
    }
    let n = args.actions.max(1) as f64;
    Ok((
        Summary {
            name,
            passes: agg.target_passes as f64 / n,
            mal: agg.mean_accepted_length(),
            deviation: differing as f64 / (n * 7.0),
            host_us: agg.times.total.as_secs_f64() * 1e6 / n,
        },
        all,
    ))
}

fn demo(args: DemoArgs) -> Result<()> {
    let behavior = parse_behavior(&args.drafter, args.seed)?;
    let shape = parse_shape(&args.shape)?;
    let mut target = SyntheticTarget::new(args.seed, 512);
    target.f.max_step = args.smoothness;
    println!(
        "wasd demo — synthetic test-double target and drafter (no model files); drafter {} / {}, {} actions",
        args.drafter, args.shape, args.actions
    );
    let (ar, reference) = run(
        "AR".into(),
        &target,
        None::<SyntheticDrafter>,
        Exact,
        &args,
        None,
    )?;
    let mut rows = vec![ar];
    let drafter = || Some(SyntheticDrafter::new(&target, behavior, shape));
    rows.push(
        run(
            "exact".into(),
            &target,
            drafter(),
            Exact,
            &args,
            Some(&reference),
        )?
        .0,
    );
    for &rho in &args.rho {
        rows.push(
            run(
                format!("rho={rho}{}", if rho > 0.0 { " (lossy)" } else { "" }),
                &target,
                drafter(),
                Rho::new(rho),
                &args,
                Some(&reference),
            )?
            .0,
        );
    }
    println!(
        "{:<18} {:>14} {:>16} {:>14} {:>12}",
        "config", "passes/action", "accepted length", "tokens != AR", "host µs"
    );
    for r in rows {
        println!(
            "{:<18} {:>14.2} {:>16.2} {:>13.1}% {:>12.1}",
            r.name,
            r.passes,
            r.mal,
            100.0 * r.deviation,
            r.host_us
        );
    }
    Ok(())
}

/// Restore the default SIGPIPE action, so `wasd ... | head` ends quietly when the reader
/// closes the pipe instead of panicking in `println!` (Rust ignores SIGPIPE by default).
fn die_quietly_on_closed_stdout() {
    #[cfg(unix)]
    // SAFETY: called first thing in main, before any thread exists; SIG_DFL is a valid action.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn main() -> Result<()> {
    die_quietly_on_closed_stdout();
    match Cli::parse().command {
        Command::Act(args) => act(args),
        Command::Bench(args) => bench::run(args),
        Command::Inspect(args) => inspect(args),
        Command::Demo(args) => demo(args),
        Command::Serve(args) => serve::run(args),
        Command::Loadtest(args) => loadtest::run(args),
    }
}
