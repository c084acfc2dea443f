//! `wasd loadtest --batching-sweep`: batching off and on in one run, on the LIBERO-Object AR
//! config with its recorded frames; every answer must come back (no error, no 503, no loss),
//! and the batching-on rows must show groups of more than one call.

use std::path::PathBuf;
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

#[test]
fn batching_sweep_runs_off_and_on_in_one_run() {
    let out = Command::new(env!("CARGO_BIN_EXE_wasd"))
        .args([
            "loadtest",
            "--config",
            "configs/libero-object-ar.toml",
            "--batching-sweep",
            "1,4",
            "--requests",
            "3",
            "--frames",
            "fixtures/observations/libero_object",
            "--batch-window-ms",
            "50",
        ])
        .current_dir(root())
        .output()
        .expect("run wasd");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains("ok: no errors, no lost responses, no 503"),
        "{text}"
    );
    let rows: Vec<Vec<&str>> = text
        .lines()
        .map(|l| l.split_whitespace().collect::<Vec<_>>())
        .filter(|w| w.len() == 12 && (w[0] == "on" || w[0] == "off"))
        .collect();
    assert_eq!(rows.len(), 4, "{text}");
    // At 4 clients the batcher ran groups of more than one call (mean group size > 1).
    let on4 = rows
        .iter()
        .find(|w| w[0] == "on" && w[2] == "4")
        .expect("on, 4 clients");
    let (v, d) = on4[11].split_once('/').expect("v/d");
    assert!(
        v.parse::<f64>().unwrap() > 1.0 && d.parse::<f64>().unwrap() > 1.0,
        "{text}"
    );
    assert!(text.contains(" 4 clients: on "), "{text}");
}
