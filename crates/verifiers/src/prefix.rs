//! The longest accepted root-to-leaf prefix of a draft tree.

use wasd_spec_loop::{NodeId, VerifyInput};

/// The winning path of a tree walk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AcceptedPath {
    /// Path index in leaf order.
    pub path: usize,
    /// Its leaf.
    pub leaf: NodeId,
    /// Accepted draft tokens along it (uncapped).
    pub accepted: usize,
}

/// Walks the tree once in node order: a node is accepted when its parent's whole chain was
/// accepted and `accept(prefix, draft, target_next[parent])` holds, where `prefix` is the
/// action's tokens before the node. The path of the first leaf (in leaf order) with the deepest
/// accepted chain wins (`torch.argmax` semantics: lowest path index on ties; path 0 when
/// nothing is accepted).
///
/// Panics if `input.target_next` is `None`; the loop only calls comparison verifiers after a
/// target pass.
pub fn longest_accepted_path(
    input: &VerifyInput<'_>,
    mut accept: impl FnMut(&[u32], u32, u32) -> bool,
) -> AcceptedPath {
    let tree = input.tree();
    let refs = input
        .target_next
        .expect("acceptance by comparison needs the target pass");
    let n = tree.len();
    // deepest[n]: depth of the deepest fully accepted node on the root-to-n path.
    // good[n]: the whole root-to-n chain is accepted.
    let mut good = smallvec_bool(n);
    let mut deepest = vec![0u32; n];
    good[0] = true;
    let mut prefix: Vec<u32> = Vec::with_capacity(input.ctx.committed.len() + tree.max_depth());
    let mut path: Vec<NodeId> = Vec::with_capacity(tree.max_depth() + 1);
    for node in 1..n {
        let p = tree.parent(node).expect("non-root nodes have parents");
        if good[p] {
            tree.path_to(p, &mut path);
            prefix.clear();
            prefix.extend_from_slice(input.ctx.committed);
            prefix.extend(path[1..].iter().map(|&i| tree.token(i)));
            if accept(&prefix, tree.token(node), refs[p]) {
                good[node] = true;
            }
        }
        deepest[node] = if good[node] {
            tree.depth(node) as u32
        } else {
            deepest[p]
        };
    }
    let mut best = AcceptedPath {
        path: 0,
        leaf: 0,
        accepted: 0,
    };
    let mut first = true;
    for (i, leaf) in tree.leaves().enumerate() {
        let l = deepest[leaf] as usize;
        if first || l > best.accepted {
            best = AcceptedPath {
                path: i,
                leaf,
                accepted: l,
            };
            first = false;
        }
    }
    best
}

fn smallvec_bool(n: usize) -> Vec<bool> {
    vec![false; n]
}
