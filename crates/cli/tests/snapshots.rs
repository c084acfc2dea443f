//! Snapshots of the `wasd` binary's human-readable output (`insta`): the help of every command,
//! what `inspect` prints for the tiny fixture, a resolved bundled config, and the bench table
//! with its timings redacted. After an intended change regenerate with
//! `INSTA_UPDATE=always cargo test -p wasd --test snapshots` and review `tests/snapshots/`.

use std::path::PathBuf;
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn wasd_stdout(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_wasd"))
        .args(args)
        .current_dir(root())
        .env("COLUMNS", "100")
        .output()
        .expect("run wasd");
    assert!(
        out.status.success(),
        "wasd {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("utf-8")
}

#[test]
fn help_of_every_command() {
    insta::assert_snapshot!("help", wasd_stdout(&["--help"]));
    for cmd in ["act", "bench", "inspect", "serve", "loadtest", "demo"] {
        insta::assert_snapshot!(format!("help_{cmd}"), wasd_stdout(&[cmd, "--help"]));
    }
}

#[test]
fn inspect_of_the_tiny_fixture() {
    insta::assert_snapshot!("inspect_tiny", wasd_stdout(&["inspect", "fixtures/tiny"]));
}

#[test]
fn a_bundled_config_resolved_with_every_default() {
    let cfg = wasd_adapters::PolicyConfig::load(
        &root().join("configs/libero-object-wa-specdec-rho10-chain2.toml"),
    )
    .unwrap();
    insta::assert_snapshot!(
        "resolved_wa_specdec_chain2",
        toml::to_string_pretty(&cfg).unwrap()
    );
}

/// Every number with a decimal point, and every percentage, becomes `#`, and runs of spaces become one (column widths
/// follow the numbers): timings, rates and ratios vary run to run, the structure, the rows and
/// the integer counts must not.
fn redact_decimals(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let chars: Vec<char> = text.chars().collect();
    let mut i = 0;
    while i < chars.len() {
        let after_word = i > 0 && (chars[i - 1].is_ascii_alphanumeric() || chars[i - 1] == '_');
        let signed = chars[i] == '-' && chars.get(i + 1).is_some_and(|c| c.is_ascii_digit());
        let starts_number = (chars[i].is_ascii_digit() || signed) && !after_word;
        if starts_number {
            let mut j = i + usize::from(signed);
            while j < chars.len() && (chars[j].is_ascii_digit() || chars[j] == '.') {
                j += 1;
            }
            let number: String = chars[i + usize::from(signed)..j].iter().collect();
            let percent = chars.get(j) == Some(&'%');
            if (number.contains('.') && !number.ends_with('.')) || percent {
                out.push('#');
            } else {
                out.extend(&chars[i..j]);
            }
            i = j;
        } else {
            out.push(chars[i]);
            i += 1;
        }
    }
    out.lines()
        .map(|l| l.split_whitespace().collect::<Vec<_>>().join(" "))
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn bench_table_with_timings_redacted() {
    let text = wasd_stdout(&[
        "bench",
        "--config",
        "configs/tiny-ar.toml",
        "configs/tiny-exact-chain.toml",
        "--repeat",
        "1",
    ]);
    insta::assert_snapshot!("bench_tiny", redact_decimals(&text));
}
