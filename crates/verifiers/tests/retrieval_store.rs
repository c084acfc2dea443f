//! The HeiSD retrieval store: file round trips, bad input as typed errors, collections and
//! task-scoped queries (spec `docs/specs/verifiers.md` §3(a)).

use wasd_spec_loop::test_support::test_image;
use wasd_spec_loop::{ImageView, Observation, Proposal};
use wasd_verifiers::{
    KeySource, RetrievalConfig, RetrievalDrafter, RetrievalError, RetrievalScope, RetrievalStore,
};

#[test]
fn store_round_trips_and_rejects_bad_input() {
    let mut s = RetrievalStore::new(3, 7, 2, 4).unwrap();
    for i in 0..5u32 {
        let key = [i as f32 + 1.0, 2.0, -1.0];
        let toks: Vec<u32> = (0..7).map(|k| 256 + i * 7 + k).collect();
        let look: Vec<u32> = (0..14).map(|k| 300 + k).collect();
        s.push(&key, &toks, &look, Some(&[0.5, 0.25, 0.0, -1.0]))
            .unwrap();
    }
    let mut bytes = Vec::new();
    s.write_to(&mut bytes).unwrap();
    assert_eq!(bytes.len(), 36 + 5 * 4 * (3 + 21 + 4));
    let r = RetrievalStore::read_from(bytes.as_slice()).unwrap();
    assert_eq!(r, s);
    assert_eq!(r.entry(2).unwrap().lookahead.len(), 14);
    assert_eq!(
        r.entry(4).unwrap().feature,
        Some(&[0.5, 0.25, 0.0, -1.0][..])
    );
    // Errors, not panics.
    assert!(matches!(
        RetrievalStore::read_from(&b"NOTASTORE..."[..]),
        Err(RetrievalError::BadMagic)
    ));
    assert!(matches!(
        RetrievalStore::read_from(&bytes[..bytes.len() - 3]),
        Err(RetrievalError::Io(_))
    ));
    let mut v3 = bytes.clone();
    v3[8] = 3;
    assert!(matches!(
        RetrievalStore::read_from(v3.as_slice()),
        Err(RetrievalError::UnsupportedVersion(3))
    ));
    assert!(matches!(
        s.push(&[0.0; 3], &[256; 7], &[256; 14], Some(&[0.0; 4])),
        Err(RetrievalError::BadKey { .. })
    ));
    assert!(matches!(
        s.push(&[1.0; 2], &[256; 7], &[256; 14], Some(&[0.0; 4])),
        Err(RetrievalError::Dimension { .. })
    ));
    assert!(matches!(
        s.top_k(&[1.0; 4], 2, &mut Vec::new()),
        Err(RetrievalError::Dimension { .. })
    ));
    assert!(RetrievalStore::new(0, 7, 0, 0).is_err());
}

/// Two task collections whose keys are the same vectors: only the scope tells them apart.
fn two_task_store() -> RetrievalStore {
    let mut s = RetrievalStore::new(2, 7, 1, 0).unwrap();
    assert_eq!(s.add_collection("open the drawer").unwrap(), 0);
    assert_eq!(s.add_collection("close the drawer").unwrap(), 1);
    for (c, base) in [(0usize, 300u32), (1, 400), (0, 320), (1, 420)] {
        let key = if base % 100 == 0 {
            [1.0, 0.0]
        } else {
            [0.0, 1.0]
        };
        let toks: Vec<u32> = (0..7).map(|k| base + k).collect();
        s.push_to(c, &key, &toks, &toks, None).unwrap();
    }
    s
}

#[test]
fn store_collections_round_trip_and_scope_queries() {
    let s = two_task_store();
    assert_eq!(s.collections(), ["open the drawer", "close the drawer"]);
    assert_eq!(
        (s.collection_len(0), s.collection_len(1), s.collection_of(3)),
        (2, 2, Some(1))
    );
    // Names match with ASCII case and surrounding whitespace ignored, nothing looser.
    assert_eq!(s.collection_index("  Close the Drawer\n"), Some(1));
    assert_eq!(s.collection_index("close the drawers"), None);
    let mut bytes = Vec::new();
    s.write_to(&mut bytes).unwrap();
    assert_eq!(u32::from_le_bytes(bytes[8..12].try_into().unwrap()), 2);
    let names = 4 + (4 + 15) + (4 + 16);
    assert_eq!(bytes.len(), 36 + names + 4 * 4 * (1 + 2 + 14));
    let r = RetrievalStore::read_from(bytes.as_slice()).unwrap();
    assert_eq!(r, s);
    // The same key: all entries tie at 1.0; a scoped query sees only its own collection's.
    let mut hits = Vec::new();
    r.top_k(&[1.0, 0.0], 4, &mut hits).unwrap();
    assert_eq!(
        hits.iter().map(|h| h.index).collect::<Vec<_>>(),
        [0, 1, 2, 3]
    );
    r.top_k_in(&[1.0, 0.0], 4, Some(1), &mut hits).unwrap();
    assert_eq!(hits.iter().map(|h| h.index).collect::<Vec<_>>(), [1, 3]);
    assert_eq!(hits[0].similarity, 1.0);
    assert!(matches!(
        r.top_k_in(&[1.0, 0.0], 4, Some(2), &mut hits),
        Err(RetrievalError::Collection(_))
    ));
    // A store without collections still writes version 1.
    let mut plain = RetrievalStore::new(2, 7, 0, 0).unwrap();
    plain.push(&[1.0, 0.0], &[256; 7], &[], None).unwrap();
    let mut b1 = Vec::new();
    plain.write_to(&mut b1).unwrap();
    assert_eq!(u32::from_le_bytes(b1[8..12].try_into().unwrap()), 1);
}

#[test]
fn store_collection_errors_are_errors_not_panics() {
    let mut s = two_task_store();
    // An entry must name a collection the store has; collections come before entries.
    assert!(matches!(
        s.push(&[1.0, 0.0], &[256; 7], &[256; 7], None),
        Err(RetrievalError::Collection(_))
    ));
    assert!(matches!(
        s.push_to(2, &[1.0, 0.0], &[256; 7], &[256; 7], None),
        Err(RetrievalError::Collection(_))
    ));
    assert!(matches!(
        s.add_collection("lift the cup"),
        Err(RetrievalError::Collection(_))
    ));
    assert_eq!(s.len(), 4, "a refused entry is not half-added");
    assert_eq!(s.collection_len(0) + s.collection_len(1), 4);
    let mut empty = RetrievalStore::new(2, 7, 0, 0).unwrap();
    empty.add_collection("a").unwrap();
    assert!(matches!(
        empty.add_collection(" A "),
        Err(RetrievalError::Collection(_))
    ));
    // Corrupt files: an entry's collection out of range, a zero count, a huge or non-UTF-8 name.
    let mut bytes = Vec::new();
    two_task_store().write_to(&mut bytes).unwrap();
    let first_entry = 36 + 4 + (4 + 15) + (4 + 16);
    let mut bad = bytes.clone();
    bad[first_entry] = 7;
    assert!(matches!(
        RetrievalStore::read_from(bad.as_slice()),
        Err(RetrievalError::Collection(_))
    ));
    let mut bad = bytes.clone();
    bad[36..40].copy_from_slice(&0u32.to_le_bytes());
    assert!(matches!(
        RetrievalStore::read_from(bad.as_slice()),
        Err(RetrievalError::BadHeader(_))
    ));
    let mut bad = bytes.clone();
    bad[40..44].copy_from_slice(&u32::MAX.to_le_bytes());
    assert!(matches!(
        RetrievalStore::read_from(bad.as_slice()),
        Err(RetrievalError::BadHeader(_))
    ));
    let mut bad = bytes.clone();
    bad[44] = 0xff;
    assert!(matches!(
        RetrievalStore::read_from(bad.as_slice()),
        Err(RetrievalError::BadHeader(_))
    ));
}

#[test]
fn task_scope_retrieves_from_the_instructions_collection() {
    let px = test_image(1, 4, 4);
    let patches = wasd_spec_loop::PatchEmbeddings::default();
    let committed = [300u32];
    let propose = |d: &mut RetrievalDrafter, instruction: &str| {
        let o = Observation {
            image: ImageView::new(4, 4, 3, &px).unwrap(),
            instruction,
            step: 0,
            proprio: &[],
        };
        let ctx = wasd_spec_loop::DraftContext {
            root: 300,
            committed: &committed,
            max_depth: 6,
            hidden: None,
            observation: &o,
            patches: &patches,
            round: 0,
        };
        let mut out = Proposal::new(300);
        use wasd_spec_loop::Drafter;
        d.propose(&ctx, &mut out).map(|()| out.tree.token(1))
    };
    let config = |scope| RetrievalConfig {
        key: KeySource::Explicit,
        top_k: 1,
        scope,
        ..RetrievalConfig::default()
    };
    let mut d = RetrievalDrafter::new(two_task_store(), config(RetrievalScope::Task));
    d.set_key(&[1.0, 0.0]);
    // Each instruction drafts its own task's action (token 1 of the top-1 entry), whatever
    // the instruction before it was.
    for (instruction, first) in [
        ("open the drawer", 301),
        ("close the drawer", 401),
        ("Open the drawer ", 301),
    ] {
        assert_eq!(
            propose(&mut d, instruction).unwrap(),
            first,
            "{instruction}"
        );
    }
    let err = propose(&mut d, "stack the blocks").unwrap_err().to_string();
    assert!(
        err.contains("stack the blocks") && err.contains("2 task collections"),
        "{err}"
    );
    // Scope "all" ignores the instruction: the first of the tied entries, task 0's.
    let mut all = RetrievalDrafter::new(two_task_store(), config(RetrievalScope::All));
    all.set_key(&[1.0, 0.0]);
    assert_eq!(propose(&mut all, "close the drawer").unwrap(), 301);
    // Scope "task" on a store without collections says so.
    let mut plain = RetrievalStore::new(2, 7, 0, 0).unwrap();
    plain.push(&[1.0, 0.0], &[300; 7], &[], None).unwrap();
    let mut d = RetrievalDrafter::new(plain, config(RetrievalScope::Task));
    d.set_key(&[1.0, 0.0]);
    let err = propose(&mut d, "open the drawer").unwrap_err().to_string();
    assert!(err.contains("needs a store with task collections"), "{err}");
}
