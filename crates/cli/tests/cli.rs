//! The `wasd` binary end to end on the bundled tiny fixture.

use std::path::PathBuf;
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn wasd(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_wasd"))
        .args(args)
        .current_dir(root())
        .output()
        .expect("run wasd")
}

#[test]
fn act_prints_the_reference_action_as_json() {
    let out = wasd(&[
        "act",
        "--config",
        "configs/tiny-exact-tree.toml",
        "--image",
        "fixtures/observations/tiny/obs_00.png",
        "--instruction",
        "pick up the alphabet soup and place it in the basket",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // fixtures/tiny/reference.json: ar_tokens (PyTorch greedy decode of the same image).
    assert_eq!(
        v["tokens"],
        serde_json::json!([456, 420, 325, 335, 469, 352, 511])
    );
    assert_eq!(v["action"].as_array().unwrap().len(), 7);
    assert_eq!(v["lossless"], true);
    assert!(v["stats"]["target_passes"].as_u64().unwrap() < 7);
}

#[test]
fn act_reports_a_missing_image_without_panicking() {
    let out = wasd(&[
        "act",
        "--config",
        "configs/tiny-ar.toml",
        "--image",
        "no/such.png",
        "--instruction",
        "x",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("no/such.png") && !err.contains("panicked"),
        "{err}"
    );
}

#[test]
fn inspect_checks_the_contract() {
    let out = wasd(&["inspect", "fixtures/tiny"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("ok: matches the manifest") && text.contains("target loads"),
        "{text}"
    );
    let out = wasd(&["inspect", "fixtures"]);
    assert!(!out.status.success());
}

#[test]
fn bench_runs_side_by_side() {
    let out = wasd(&[
        "bench",
        "--config",
        "configs/tiny-ar.toml",
        "configs/tiny-exact-chain.toml",
        "--repeat",
        "1",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("WA AR") && text.contains("speedup") && text.contains("resident memory"),
        "{text}"
    );
}
