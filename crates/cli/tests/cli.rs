//! The `wasd` binary end to end on the bundled tiny fixture.

use std::path::PathBuf;
use std::process::Command;

use wasd_adapters::PolicyConfig;
use wasd_onnx::manifest::Manifest;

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

/// `wasd bench ARGS --repeat 1 --json DIR/NAME`: asserts it succeeded, returns the JSON rows.
fn bench_rows(args: &[&str], json: &std::path::Path) -> serde_json::Value {
    let mut cmd = vec!["bench"];
    cmd.extend_from_slice(args);
    cmd.extend(["--repeat", "1", "--json", json.to_str().unwrap()]);
    let out = wasd(&cmd);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap()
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
    // A directory of model directories is a set: each model is inspected.
    let out = wasd(&["inspect", "fixtures"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains("a set of 2 models") && text.contains("all 2 models fit the contract"),
        "{text}"
    );
    // Neither a model nor a set: an error that says so.
    let out = wasd(&["inspect", "fixtures/observations"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("no manifest.json here or in any sub-directory"),
        "{err}"
    );
}

#[test]
fn a_closed_stdout_is_not_a_panic() {
    use std::io::Read;
    use std::process::Stdio;
    let mut child = Command::new(env!("CARGO_BIN_EXE_wasd"))
        .args(["inspect", "fixtures"])
        .current_dir(root())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run wasd");
    let mut first = [0u8; 16];
    child.stdout.take().unwrap().read_exact(&mut first).unwrap();
    // stdout is dropped here, while wasd still loads models and has lines to print: the reader
    // is gone, as with `wasd inspect fixtures | head -c 16`.
    let mut err = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    child.wait().unwrap();
    assert!(!err.contains("panicked"), "{err}");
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

/// The lossless reference of a speculative config is the AR config of the same target and world
/// bias even when the two files live in different directories and spell the paths differently:
/// an exact tree config written elsewhere still deviates by 0 % from the WA AR run, not from the
/// first (plain) config.
#[test]
fn bench_pairs_configs_with_their_ar_run_across_directories() {
    let dir = std::env::temp_dir().join(format!("wasd-bench-ref-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("a/b")).unwrap();
    let tiny = std::fs::canonicalize(root().join("fixtures/tiny")).unwrap();
    let plain = dir.join("plain-ar.toml");
    std::fs::write(
        &plain,
        format!(
            "name = \"plain AR\"\n[target]\ndir = \"{}\"\n[world_bias]\nkind = \"none\"\n",
            tiny.display()
        ),
    )
    .unwrap();
    let exact = dir.join("a/b/exact-tree.toml");
    // the same target and drafter, spelled as absolute paths from another directory
    let text = std::fs::read_to_string(root().join("configs/tiny-exact-tree.toml"))
        .unwrap()
        .replace("../fixtures/tiny", tiny.to_str().unwrap());
    std::fs::write(&exact, text).unwrap();
    let rows = bench_rows(
        &[
            "--config",
            plain.to_str().unwrap(),
            "configs/tiny-ar.toml",
            exact.to_str().unwrap(),
        ],
        &dir.join("bench.json"),
    );
    let exact_row = &rows[2];
    assert_eq!(exact_row["deviation_reference"], "WA AR", "{exact_row}");
    assert_eq!(
        exact_row["tokens_differing_from_baseline"], 0.0,
        "{exact_row}"
    );
    assert_eq!(rows[1]["deviation_reference"], "WA AR");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The bundled prompt-window drafters (`models/<suite>/drafter_{ar,wa}_w8`, used by the
/// `configs/libero-<suite>-*-rho10-chain2.toml` configs) declare `prompt_window = 8`, and the
/// same configs under exact verification reproduce their target's AR tokens on every recorded
/// frame of their suite (`fixtures/observations/libero_<suite>`): the window changes proposals,
/// never what exact verification commits.
#[test]
fn bundled_windowed_drafters_are_lossless_under_exact_verification() {
    let dir = std::env::temp_dir().join(format!("wasd-bench-window-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for suite in ["object", "spatial"] {
        let mut args = vec![
            format!("configs/libero-{suite}-ar.toml"),
            format!("configs/libero-{suite}-wa-ar.toml"),
        ];
        for fast in ["specvla-rho10-chain2", "wa-specdec-rho10-chain2"] {
            let mut cfg =
                PolicyConfig::load(&root().join(format!("configs/libero-{suite}-{fast}.toml")))
                    .unwrap();
            let drafter = cfg.base.join(cfg.drafter.dir.as_ref().unwrap());
            let manifest = Manifest::load(&drafter).unwrap();
            assert_eq!(manifest.prompt_window, Some(8), "{}", drafter.display());
            // the same config under exact verification, written elsewhere (paths made absolute)
            cfg.target.dir = cfg.target_dir();
            cfg.drafter.dir = Some(drafter);
            cfg.verifier.kind = "exact".into();
            cfg.verifier.rho = None;
            let path = dir.join(format!("{suite}-{fast}-exact.toml"));
            std::fs::write(&path, toml::to_string(&cfg).unwrap()).unwrap();
            args.push(path.to_str().unwrap().to_string());
        }
        let observations = format!("fixtures/observations/libero_{suite}");
        let mut cmd = vec!["--config"];
        cmd.extend(args.iter().map(String::as_str));
        cmd.extend(["--observations", &observations]);
        let rows = bench_rows(&cmd, &dir.join(format!("{suite}.json")));
        // the exact Spec-VLA row is paired with the AR run, the exact WA-SpecDec row with WA AR
        for (row, reference) in [(2, 0), (3, 1)] {
            let r = &rows[row];
            assert_eq!(
                r["deviation_reference"], rows[reference]["name"],
                "{suite}: {r}"
            );
            assert_eq!(r["tokens_differing_from_baseline"], 0.0, "{suite}: {r}");
            assert!(r["accepted_length"].as_f64().unwrap() > 1.0, "{suite}: {r}");
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A scratch folder with an AR config on `fixtures/tiny-proprio` (`proprio.toml`) and a copy of
/// the tiny recording whose entries carry `proprio` when `with_proprio` (`obs/`).
fn proprio_scratch(tag: &str, with_proprio: bool) -> PathBuf {
    let d = std::env::temp_dir().join(format!("wasd-cli-proprio-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(d.join("obs")).unwrap();
    let target = root().join("fixtures/tiny-proprio");
    std::fs::write(
        d.join("proprio.toml"),
        format!(
            "name = \"proprio AR\"\n[target]\ndir = {:?}\n",
            target.to_str().unwrap()
        ),
    )
    .unwrap();
    let src = root().join("fixtures/observations/tiny");
    let mut set: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("observations.json")).unwrap())
            .unwrap();
    let entries = set["observations"].as_array_mut().unwrap();
    entries.truncate(2);
    for (i, e) in entries.iter_mut().enumerate() {
        let png = e["image"].as_str().unwrap().to_string();
        std::fs::copy(src.join(&png), d.join("obs").join(&png)).unwrap();
        if with_proprio {
            let q = if i == 0 { 0.039 } else { 0.0005 };
            e["proprio"] = serde_json::json!([q, -q]);
        }
    }
    std::fs::write(d.join("obs/observations.json"), set.to_string()).unwrap();
    d
}

#[test]
fn act_and_bench_feed_the_robot_state_to_a_proprio_target() {
    let d = proprio_scratch("ok", true);
    let cfg = d.join("proprio.toml");
    let act = |extra: &[&str]| {
        let mut a = vec![
            "act",
            "--config",
            cfg.to_str().unwrap(),
            "--image",
            "fixtures/observations/tiny/obs_00.png",
            "--instruction",
            "pick up the alphabet soup and place it in the basket",
            "--json",
        ];
        a.extend_from_slice(extra);
        wasd(&a)
    };
    let out = act(&["--proprio", "0.039,-0.039"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // fixtures/tiny-proprio/reference.json: ar_tokens.open (same image, same prompt).
    assert_eq!(
        v["tokens"],
        serde_json::json!([456, 420, 325, 335, 469, 352, 511])
    );
    // Without the state: the model's own message, no panic.
    let out = act(&[]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("needs proprio gripper_qpos [2], got none"),
        "{err}"
    );
    assert!(
        err.contains("`--proprio a,b` (wasd act)"),
        "says how to pass it: {err}"
    );
    // bench reads `proprio` from the recording.
    let rows = bench_rows(
        &[
            "--config",
            cfg.to_str().unwrap(),
            "--observations",
            d.join("obs").to_str().unwrap(),
        ],
        &d.join("bench.json"),
    );
    assert_eq!(rows[0]["queries"], 2);
    // inspect shows the declaration.
    let out = wasd(&["inspect", "fixtures/tiny-proprio"]);
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("proprio  gripper_qpos [2]"));
    let _ = std::fs::remove_dir_all(d);
}

#[test]
fn bench_refuses_a_recording_without_the_state_a_target_needs() {
    let d = proprio_scratch("missing", false);
    let cfg = d.join("proprio.toml");
    let obs = d.join("obs");
    let out = wasd(&[
        "bench",
        "--config",
        cfg.to_str().unwrap(),
        "--observations",
        obs.to_str().unwrap(),
        "--repeat",
        "1",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("obs_00.png")
            && err.contains("\"proprio\"")
            && err.contains("needs proprio gripper_qpos [2], got none"),
        "{err}"
    );
    // The same recording still serves a target without proprio (the format is unchanged).
    bench_rows(
        &[
            "--config",
            "configs/tiny-ar.toml",
            "--observations",
            obs.to_str().unwrap(),
        ],
        &d.join("bench.json"),
    );
    let _ = std::fs::remove_dir_all(d);
}

#[test]
fn loadtest_runs_a_stateful_config_with_one_session_per_client() {
    let out = wasd(&[
        "loadtest",
        "--config",
        "configs/tiny-kerv-tree.toml",
        "--clients",
        "2",
        "--requests",
        "2",
        "--overload-clients",
        "0",
    ]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains("stateful config: one session per client")
            && text.contains("ok: no errors and no lost responses"),
        "{text}"
    );
}

/// `--agreement`: imposed rates set the acceptance of a lossless chain without changing a token
/// (rate 1: every draft accepted; rate 0: none), and relaxed configs are refused.
#[test]
fn bench_agreement_holds_acceptance_and_keeps_actions_exact() {
    let dir = std::env::temp_dir().join(format!("wasd-bench-agree-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let chain = "configs/tiny-exact-chain.toml";
    // the chain's row of `bench --config AR CHAIN --agreement MODE`
    let chain_row = |mode: &str, file: &str| {
        let rows = bench_rows(
            &[
                "--config",
                "configs/tiny-ar.toml",
                chain,
                "--agreement",
                mode,
            ],
            &dir.join(file),
        );
        rows.as_array().unwrap()[1].clone()
    };
    let (all, none) = (chain_row("1", "one.json"), chain_row("0", "zero.json"));
    let native = chain_row("native", "native.json");
    for row in [&all, &none, &native] {
        assert_eq!(row["tokens_differing_from_baseline"], 0.0, "{row}");
        assert_eq!(row["max_abs_action_diff"], 0.0, "{row}");
    }
    // chain 4 on 7 tokens: prefill + 2 rounds (4 + bonus, then the last token) when all agree
    assert!(all["accepted_length"].as_f64().unwrap() > 2.5, "{all}");
    assert_eq!(none["accepted_length"], 1.0, "{none}");
    // positions never drafted (the bonus token's) are NaN, written as null
    let delivered = |row: &serde_json::Value| -> Vec<f64> {
        let v: Vec<Option<f64>> =
            serde_json::from_value(row["agreement_delivered"].clone()).unwrap();
        v.into_iter().flatten().collect()
    };
    assert!(delivered(&all).len() >= 4, "{all}");
    assert!(delivered(&all).iter().all(|&r| r == 1.0), "{all}");
    assert_eq!(delivered(&none), vec![0.0; 6], "{none}");
    // native: proposals untouched, so what was delivered is what the drafter proposed
    assert_eq!(native["agreement_native"], native["agreement_delivered"]);
    let out = wasd(&[
        "bench",
        "--config",
        "configs/tiny-rho10-tree.toml",
        "--repeat",
        "1",
        "--agreement",
        "0.5",
    ]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("relaxed verifier"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `--episodes` replays a recording as episodes: a prefill-drafting config drafts from the
/// previous frame's action there (fewer passes, AR's tokens), and never without the flag.
#[test]
fn bench_episodes_carry_the_prefill_draft_from_frame_to_frame() {
    let dir = std::env::temp_dir().join(format!("wasd-bench-episodes-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let tiny = std::fs::canonicalize(root().join("fixtures/tiny")).unwrap();
    let frames = std::fs::canonicalize(root().join("fixtures/observations/tiny")).unwrap();
    // One episode: frames 0, 0, 1, 1 of the tiny set (repeats make the previous action right).
    let entries: Vec<String> = [0, 0, 1, 1]
        .iter()
        .enumerate()
        .map(|(step, i)| {
            format!(
                r#"{{"image": "{}", "instruction": "pick up the alphabet soup and place it in the basket", "step": {step}}}"#,
                frames.join(format!("obs_{i:02}.png")).display()
            )
        })
        .collect();
    std::fs::write(
        dir.join("observations.json"),
        format!(
            r#"{{"format": "wasd-observations/1", "observations": [{}]}}"#,
            entries.join(", ")
        ),
    )
    .unwrap();
    let drafting = dir.join("prefill-draft.toml");
    std::fs::write(
        &drafting,
        format!(
            "name = \"WA AR + prefill draft\"\n[target]\ndir = \"{}\"\n[world_bias]\nkind = \"onnx\"\n\
             [drafter]\nprefill_draft = \"previous-action\"\n",
            tiny.display()
        ),
    )
    .unwrap();
    let obs = dir.to_str().unwrap();
    let run = |extra: &[&str], name: &str| {
        let mut args = vec![
            "--config",
            "configs/tiny-ar.toml",
            drafting.to_str().unwrap(),
            "--observations",
            obs,
        ];
        args.extend_from_slice(extra);
        bench_rows(&args, &dir.join(name))
    };
    let apart = run(&[], "apart.json");
    assert_eq!(apart[1]["target_passes_per_action"], 7.0, "{}", apart[1]);
    let episode = run(&["--episodes"], "episode.json");
    let row = &episode[1];
    assert!(
        row["target_passes_per_action"].as_f64().unwrap() < 7.0,
        "{row}"
    );
    assert_eq!(row["tokens_differing_from_baseline"], 0.0, "{row}");
    assert_eq!(row["deviation_reference"], "WA AR", "{row}");
}
