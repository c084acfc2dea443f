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
        proprio: &[],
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
        proprio: &[],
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

/// `[drafter.retrieval] scope = "task"`: the fixture store's entries put in one task collection
/// (a version-2 store) are retrieved for that task's instruction only; another instruction is
/// an error that names it, and a store without collections is refused when the config is built.
#[test]
fn task_scoped_retrieval_through_a_config() {
    let instr = "pick up the alphabet soup and place it in the basket";
    let v1 = wasd_verifiers::RetrievalStore::load(
        root().join("fixtures/stores/tiny-alphabet-soup.wret"),
    )
    .unwrap();
    let mut v2 = wasd_verifiers::RetrievalStore::new(
        v1.key_dim(),
        v1.tokens_per_action(),
        v1.lookahead(),
        v1.feature_dim(),
    )
    .unwrap();
    let c = v2.add_collection(instr).unwrap();
    for i in 0..v1.len() {
        let e = v1.entry(i).unwrap();
        v2.push_to(c, e.key, e.tokens, e.lookahead, e.feature)
            .unwrap();
    }
    let path = std::env::temp_dir().join(format!("wasd-task-store-{}.wret", std::process::id()));
    v2.save(&path).unwrap();
    let base = root().join("configs/tiny-heisd.toml");
    let scoped = format!(
        "[drafter]\nstore = \"{}\"\n[drafter.retrieval]\nscope = \"task\"\n",
        path.display()
    );
    let mut p = PolicyConfig::load_with_overrides(&base, &scoped)
        .unwrap()
        .build()
        .unwrap();
    let img = vec![120u8; 64 * 64 * 3];
    let act = |p: &mut wasd_adapters::DynPolicy, instruction: &str| {
        let o = Observation {
            image: ImageView::new(64, 64, 3, &img).unwrap(),
            instruction,
            step: 0,
            proprio: &[],
        };
        p.act(&o).map(|out| out.tokens)
    };
    // One collection holding every entry: the same drafts, so the same action, as scope "all".
    let mut all = PolicyConfig::load(&base).unwrap().build().unwrap();
    assert_eq!(act(&mut p, instr).unwrap(), act(&mut all, instr).unwrap());
    let e = act(&mut p, "put the bowl on the plate")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("put the bowl on the plate") && e.contains("1 task collections"),
        "{e}"
    );
    let e = PolicyConfig::load_with_overrides(&base, "[drafter.retrieval]\nscope = \"task\"")
        .unwrap()
        .build()
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("needs a store with task collections"), "{e}");
    std::fs::remove_file(&path).unwrap();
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

/// `load_with_overrides` merges TOML over the file: nested tables key by key (the file's other
/// keys stay), scalars replaced; an override the schema does not know, or bad TOML, is an
/// error naming the file.
#[test]
fn overrides_merge_over_the_file_and_are_checked() {
    let path = root().join("configs/tiny-heisd.toml");
    let base = PolicyConfig::load(&path).unwrap();
    let cfg = PolicyConfig::load_with_overrides(
        &path,
        "name = \"calibration\"\n[verifier.heisd.skip]\nenabled = false\n\
         [drafter.retrieval]\ntop_k = 1\n",
    )
    .unwrap();
    assert_eq!(cfg.name.as_deref(), Some("calibration"));
    let h = cfg.verifier.heisd.as_ref().unwrap();
    assert!(!h.skip.enabled);
    assert_eq!(
        h.skip.threshold,
        base.verifier.heisd.as_ref().unwrap().skip.threshold
    );
    let r = cfg.drafter.retrieval.as_ref().unwrap();
    assert_eq!(r.top_k, 1);
    // The file's own key in the same table survives the merge.
    assert_eq!(
        r.skip_feature,
        base.drafter.retrieval.as_ref().unwrap().skip_feature
    );
    assert_eq!(cfg.drafter.store, base.drafter.store);
    assert_eq!(cfg.base, base.base);
    // No overrides: the same config as `load`.
    assert_eq!(PolicyConfig::load_with_overrides(&path, "").unwrap(), base);

    let e = PolicyConfig::load_with_overrides(&path, "[verifier]\nkindd = \"exact\"")
        .unwrap_err()
        .to_string();
    assert!(e.contains("kindd") && e.contains("tiny-heisd.toml"), "{e}");
    let e = PolicyConfig::load_with_overrides(&path, "[verifier")
        .unwrap_err()
        .to_string();
    assert!(e.contains("overrides"), "{e}");
}

/// Every round records its proposal's similarity: retrieval rounds carry the top-1 key
/// similarity (a cosine), AR and drafter rounds none.
#[test]
fn stats_record_the_similarity_of_each_round() {
    let img = vec![120u8; 64 * 64 * 3];
    let o = Observation {
        image: ImageView::new(64, 64, 3, &img).unwrap(),
        instruction: "pick up the alphabet soup and place it in the basket",
        step: 0,
        proprio: &[],
    };
    let path = root().join("configs/tiny-heisd.toml");
    let mut p = PolicyConfig::load_with_overrides(&path, "[verifier.heisd.skip]\nenabled = false")
        .unwrap()
        .build()
        .unwrap();
    let out = p.act(&o).unwrap();
    let s = &out.stats;
    assert_eq!(s.similarity_per_round.len(), s.rounds as usize);
    assert_eq!(s.skipped_rounds, 0);
    for x in &s.similarity_per_round {
        let x = x.expect("retrieval rounds carry a similarity");
        assert!((-1.0001..=1.0001).contains(&x), "{x}");
    }
    let mut ar = PolicyConfig::load(&root().join("configs/tiny-ar.toml"))
        .unwrap()
        .build()
        .unwrap();
    let out = ar.act(&o).unwrap();
    assert_eq!(
        out.stats.similarity_per_round.len(),
        out.stats.rounds as usize
    );
    assert!(out.stats.similarity_per_round.iter().all(Option::is_none));
}

/// A misspelt key inside a verifier's or drafter's own table is an error, not a default
/// silently used (`thresholdd` would otherwise leave `T_skip` at its default).
#[test]
fn typos_in_nested_tables_are_errors() {
    let path = root().join("configs/tiny-heisd.toml");
    for (over, key) in [
        ("[verifier.heisd.skip]\nthresholdd = 0.5", "thresholdd"),
        ("[verifier.heisd]\nper_tokenn = 3", "per_tokenn"),
        ("[drafter.retrieval]\ntopk = 2", "topk"),
    ] {
        let e = PolicyConfig::load_with_overrides(&path, over)
            .unwrap_err()
            .to_string();
        assert!(e.contains(key), "{over}: {e}");
    }
    let kerv = std::fs::read_to_string(root().join("configs/tiny-kerv-tree.toml")).unwrap();
    let text = kerv.replace("[verifier.kerv]", "[verifier.kerv]\nrhoo = 4");
    let e = PolicyConfig::parse(&text).unwrap_err();
    assert!(e.contains("rhoo"), "{e}");
}

/// Two configs name the same model when their target and world-bias directories are the same
/// directories, however each file spells them relative to itself; the world-bias kind counts.
#[test]
fn same_model_compares_resolved_directories_not_their_spelling() {
    let ar = PolicyConfig::load(&root().join("configs/tiny-ar.toml")).unwrap();
    let tree = PolicyConfig::load(&root().join("configs/tiny-exact-tree.toml")).unwrap();
    assert!(ar.same_model_as(&tree) && tree.same_model_as(&ar));
    let dir = std::env::temp_dir().join(format!("wasd-same-model-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("deeper")).unwrap();
    let elsewhere = dir.join("deeper/ar.toml");
    let abs = std::fs::canonicalize(root().join("fixtures/tiny")).unwrap();
    let spell = |target: &str, wb: &str| {
        std::fs::write(
            &elsewhere,
            format!("[target]\ndir = \"{target}\"\n[world_bias]\nkind = \"{wb}\"\n"),
        )
        .unwrap();
        PolicyConfig::load(&elsewhere).unwrap()
    };
    let absolute = spell(abs.to_str().unwrap(), "onnx");
    assert!(
        absolute.same_model_as(&ar),
        "an absolute spelling of fixtures/tiny"
    );
    let dotted = format!("{}/../tiny", abs.display());
    assert!(
        spell(&dotted, "onnx").same_model_as(&tree),
        "a spelling through .."
    );
    assert!(
        !spell(abs.to_str().unwrap(), "none").same_model_as(&ar),
        "another world bias"
    );
    let other = format!("{}/drafter", abs.display());
    assert!(
        !spell(&other, "onnx").same_model_as(&ar),
        "another directory"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
