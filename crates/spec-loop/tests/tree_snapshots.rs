//! Snapshots of what a reader sees of a draft tree: its parent structure, the ancestor mask the
//! target attends with (its `Display`), and the additive attention bias rows (`insta`; after an
//! intended change regenerate with `INSTA_UPDATE=always cargo test -p wasd-spec-loop --test
//! tree_snapshots` and review the diff of `tests/snapshots/`).

use wasd_spec_loop::DraftTree;

/// The 6-node tree of the parity fixture: root, two children, two grandchildren under the first.
fn tree() -> DraftTree {
    DraftTree::from_parents(
        &[456, 420, 423, 325, 320, 330],
        &[None, Some(0), Some(0), Some(1), Some(1), Some(2)],
    )
    .unwrap()
}

fn render_structure(t: &DraftTree) -> String {
    (0..t.len())
        .map(|n| {
            let parent = t.parent(n).map_or("-".to_string(), |p| p.to_string());
            format!(
                "node {n}: token {} depth {} parent {parent}",
                t.token(n),
                t.depth(n)
            )
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// One row per query node: ` 0` where it may attend (cached positions first), `-∞` elsewhere.
fn render_bias(t: &DraftTree, past: usize) -> String {
    let mut bias = Vec::new();
    t.ancestor_mask()
        .fill_additive_bias(past, f32::NEG_INFINITY, &mut bias);
    let width = past + t.len();
    bias.chunks(width)
        .map(|row| {
            row.iter()
                .map(|&b| if b == 0.0 { "  0" } else { " -∞" })
                .collect::<String>()
        })
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn tree_structure_mask_and_bias() {
    let t = tree();
    insta::assert_snapshot!("tree_structure", render_structure(&t));
    insta::assert_snapshot!("tree_ancestor_mask", t.ancestor_mask().to_string());
    insta::assert_snapshot!("tree_bias_after_3_cached", render_bias(&t, 3));
}

#[test]
fn chain_mask_is_lower_triangular() {
    let t = DraftTree::chain(456, &[420, 325, 335]);
    insta::assert_snapshot!("chain_ancestor_mask", t.ancestor_mask().to_string());
}
