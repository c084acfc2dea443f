//! The bench's printed tables: latency, stages, the target's run time, the decoder ceiling, the
//! adaptive shape's plan and the drafters' agreement.

use super::agreement::AgreementMode;
use super::{Row, STAGES};

fn label(r: &Row) -> String {
    format!("{}{}", r.name, if r.lossless { "" } else { " (lossy)" })
}

/// The name column fits the longest label, so long config names keep the columns aligned.
fn name_width(rows: &[Row]) -> usize {
    rows.iter()
        .map(|r| label(r).len())
        .max()
        .unwrap_or(0)
        .max(40)
}

pub(super) fn print_latency(rows: &[Row]) {
    let w = name_width(rows);
    let rw = rows
        .iter()
        .map(|r| r.deviation_reference.len())
        .max()
        .unwrap_or(0)
        .max(9);
    println!(
        "\n{:<w$} {:>9} {:>8} {:>7} {:>8} {:>7} {:<rw$} {:>8} {:>8} {:>9} {:>9} {:>10}",
        "config",
        "median ms",
        "p90 ms",
        "Hz",
        "speedup",
        "paired",
        "reference",
        "vs first",
        "passes",
        "acc.len",
        "tok!=ref",
        "max|da|"
    );
    for r in rows {
        println!(
            "{:<w$} {:>9.3} {:>8.3} {:>7.1} {:>7.2}x {:>6.2}x {:<rw$} {:>7.2}x {:>8.2} {:>9.2} {:>8.1}% {:>10.4}",
            label(r),
            r.median_ms,
            r.p90_ms,
            r.hz,
            r.speedup_vs_baseline,
            r.speedup_paired,
            r.deviation_reference,
            r.speedup_vs_first,
            r.target_passes_per_action,
            r.accepted_length,
            100.0 * r.tokens_differing_from_baseline,
            r.max_abs_action_diff
        );
    }
    println!(
        "speedup: median latency of the reference (the AR run of the same target and world bias) \
         over this config's, same run; paired: the median of that ratio per frame, the configs \
         taking turns on each frame; vs first: the same against the first config. tok!=ref / \
         max|da|: tokens and action values that differ from the reference (last timed pass)."
    );
    if rows.iter().any(|r| r.added_reference) {
        println!(
            "[AR reference] rows were added by the bench: no AR config of that target was given."
        );
    }
}

pub(super) fn print_stages(rows: &[Row]) {
    let w = name_width(rows);
    println!("\nper-stage medians per query (ms):");
    print!("{:<w$}", "config");
    for s in STAGES {
        print!(" {s:>8}");
    }
    println!();
    for r in rows {
        print!("{:<w$}", r.name);
        for (_, v) in &r.stage_median_ms {
            print!(" {v:>8.3}");
        }
        println!();
    }
}

pub(super) fn print_target(rows: &[Row]) {
    let w = name_width(rows);
    println!(
        "\ntarget: time inside Session::run, and what the target adds around it: marshalling + cache \
         handling (as % of Session::run), and image preprocessing + tokenization:"
    );
    for r in rows {
        println!(
            "{:<w$} onnx {:>7.3} ms/query, marshalling+cache {:>5.1}%, preprocess {:.3} ms/query, KV gathers/query {:.2}",
            r.name,
            r.onnx_run_ms_per_query,
            r.target_host_overhead_pct,
            r.preprocess_ms_per_query,
            r.kv_gathers_per_query
        );
    }
}

/// The decoder-side ceiling of every speculative row, from its reference's prefill and AR step.
pub(super) fn print_ceiling(rows: &[Row]) {
    let w = name_width(rows);
    let mut header = false;
    for r in rows.iter().filter(|r| !r.autoregressive) {
        let Some(b) = rows
            .iter()
            .find(|b| b.autoregressive && b.name == r.deviation_reference)
            .filter(|b| b.rounds_per_action >= 5.0)
        else {
            continue;
        };
        if !header {
            println!(
                "\ndecoder ceiling (P + 6D) / (P + 2V): P = prefill, D = AR decode step (both from the \
                 reference), V = this config's verify pass:"
            );
            header = true;
        }
        let (p, d, v) = (b.prefill_ms, b.score_ms_per_round, r.score_ms_per_round);
        let ceiling = (p + 6.0 * d) / (p + 2.0 * v);
        println!(
            "{:<w$} P = {p:.3} ms, D = {d:.3} ms, V = {v:.3} ms, ceiling {ceiling:.2}x, measured {:.2}x = {:.0}% of it",
            r.name,
            r.speedup_vs_baseline,
            100.0 * r.speedup_vs_baseline / ceiling
        );
    }
}

pub(super) fn print_auto(rows: &[Row]) {
    let w = name_width(rows);
    let auto: Vec<&Row> = rows.iter().filter(|r| r.auto_gamma.is_some()).collect();
    if auto.is_empty() {
        return;
    }
    println!(
        "\nadaptive shape (shape = \"auto\"): chain length chosen at 1..H-1 decided tokens (0 = AR \
         from there on):"
    );
    for r in auto {
        let (plan, ar) = r.auto_expected_ms.unwrap_or((f64::NAN, f64::NAN));
        println!(
            "{:<w$} {:?}: model {plan:.3} ms of rounds per action vs AR {ar:.3} ms",
            r.name,
            r.auto_gamma.as_deref().unwrap_or(&[])
        );
        let fmt = |v: &[f64]| {
            v.iter()
                .map(|x| format!("{x:.2}"))
                .collect::<Vec<_>>()
                .join(" ")
        };
        let rounds = r.auto_round_ms.as_deref().unwrap_or(&[]);
        let first: Vec<f64> = rounds.iter().map(|c| c.0).collect();
        let later: Vec<f64> = rounds.iter().map(|c| c.1).collect();
        println!(
            "{:<w$}   round ms by chain 0..: first [{}], later [{}]; acceptance by position 1..: [{}]",
            "",
            fmt(&first),
            fmt(&later),
            fmt(r.auto_acceptance.as_deref().unwrap_or(&[]))
        );
        let stages = r.auto_stage_ms.as_deref().unwrap_or(&[]);
        let col = |f: fn(&(f64, f64, f64)) -> f64| stages.iter().map(f).collect::<Vec<f64>>();
        println!(
            "{:<w$}   later rounds by chain 0..: draft [{}], score [{}], verify+commit [{}]",
            "",
            fmt(&col(|c| c.0)),
            fmt(&col(|c| c.1)),
            fmt(&col(|c| c.2))
        );
    }
}

/// `--agreement`: each drafter's agreement with its AR reference per action position.
pub(super) fn print_agreement(rows: &[Row], mode: Option<&AgreementMode>) {
    let Some(mode) = mode else {
        return;
    };
    let w = name_width(rows);
    let what = match mode {
        AgreementMode::Native => "native (proposals unchanged)".to_string(),
        AgreementMode::Imposed(r) => format!("imposed at {r:?}"),
    };
    println!(
        "\ndrafter agreement with the AR reference's token, by action position 1.. (given a \
         correct draft prefix; timed passes), {what}:"
    );
    let fmt = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:.3}"))
            .collect::<Vec<_>>()
            .join(" ")
    };
    for r in rows {
        if let (Some(n), Some(d)) = (&r.agreement_native, &r.agreement_delivered) {
            println!(
                "{:<w$} drafter [{}], delivered [{}]",
                r.name,
                fmt(n),
                fmt(d)
            );
        }
    }
}
