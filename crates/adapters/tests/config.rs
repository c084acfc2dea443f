//! Config-driven assembly of every verifier kind on the tiny fixture.

use std::path::PathBuf;

use wasd_adapters::PolicyConfig;
use wasd_spec_loop::{ImageView, Observation};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

#[test]
fn kerv_and_heisd_are_config_edits() {
    let img = vec![77u8; 64 * 64 * 3];
    let o = Observation {
        image: ImageView::new(64, 64, 3, &img).unwrap(),
        instruction: "pick up the ketchup and place it in the basket",
        step: 0,
    };
    let mut kerv = PolicyConfig::load(&root().join("configs/tiny-kerv-tree.toml"))
        .unwrap()
        .build()
        .unwrap();
    for step in 0..6 {
        let o = Observation { step, ..o };
        assert_eq!(kerv.act(&o).unwrap().tokens.len(), 7);
    }
    let text = format!(
        "[target]\ndir = \"{}\"\n[drafter]\nkind = \"eagle\"\ndir = \"{}\"\nshape = \"chain\"\n\
         [verifier]\nkind = \"heisd\"\n[verifier.heisd]\n",
        root().join("fixtures/tiny").display(),
        root().join("fixtures/tiny/drafter").display()
    );
    let mut heisd = PolicyConfig::parse(&text).unwrap().build().unwrap();
    assert_eq!(heisd.act(&o).unwrap().tokens.len(), 7);
}

#[test]
fn retrieval_drafters_need_a_store() {
    let text = format!(
        "[target]\ndir = \"{}\"\n[drafter]\nkind = \"retrieval\"\n[verifier]\nkind = \"heisd\"\n",
        root().join("fixtures/tiny").display()
    );
    let e = PolicyConfig::parse(&text)
        .unwrap()
        .build()
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("drafter.store"), "{e}");
    let text = text.replace(
        "kind = \"retrieval\"",
        "kind = \"retrieval\"\nstore = \"/no/such.wret\"",
    );
    let e = PolicyConfig::parse(&text)
        .unwrap()
        .build()
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("/no/such.wret"), "{e}");
}

#[test]
fn heisd_retrieval_runs_from_a_store_built_from_demonstrations() {
    let mut p = PolicyConfig::load(&root().join("configs/tiny-heisd.toml"))
        .unwrap()
        .build()
        .unwrap();
    let img = vec![120u8; 64 * 64 * 3];
    let o = Observation {
        image: ImageView::new(64, 64, 3, &img).unwrap(),
        instruction: "pick up the alphabet soup and place it in the basket",
        step: 0,
    };
    let out = p.act(&o).unwrap();
    assert_eq!(out.tokens.len(), 7);
    use wasd_spec_loop::RoundMode;
    assert!(
        out.stats
            .modes
            .iter()
            .any(|m| matches!(m, RoundMode::Retrieval | RoundMode::Skipped)),
        "{:?}",
        out.stats.modes
    );
    assert_eq!(
        out.stats.target_passes,
        1 + out.stats.rounds - out.stats.skipped_rounds
    );
}

/// Every bundled config parses, names parts that exist, and builds a working policy (so a typo
/// in one of the LIBERO configs fails here, not in the middle of a closed-loop run).
#[test]
fn every_bundled_config_builds() {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(root().join("configs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    paths.sort();
    assert!(paths.len() >= 20, "{paths:?}");
    for p in &paths {
        let cfg = PolicyConfig::load(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        if let Err(e) = cfg.build() {
            panic!("{}: {e}", p.display());
        }
    }
}
