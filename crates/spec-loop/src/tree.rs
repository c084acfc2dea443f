//! Draft trees: a parent-index array in depth order.
//!
//! Node 0 is the *root*: the last token already decided (produced by the target), which the
//! target has not yet consumed. Every other node is a draft token whose parent has a smaller
//! index and whose depth is at least the depth of every node before it ("depth order"). From that
//! array derive the ancestor-or-self attention mask, the depth of each node (its position offset
//! after the root) and the root-to-leaf paths. A chain is the tree whose every node's parent is
//! the previous node, so linear drafting and tree drafting share one representation and one
//! verification code path.

use std::fmt;

/// Index of a node in a [`DraftTree`]. Node 0 is the root.
pub type NodeId = usize;

const NO_PARENT: u32 = u32::MAX;

/// Why a tree could not be built.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TreeError {
    /// The parent index does not name an earlier node.
    #[error("node {node}: parent {parent} is not an earlier node (tree has {len} nodes)")]
    BadParent {
        /// The node being added.
        node: usize,
        /// The parent it named.
        parent: usize,
        /// Nodes in the tree at that point.
        len: usize,
    },
    /// Nodes must be listed level by level.
    #[error("node {node} at depth {depth} follows a node at depth {previous}: nodes must be in depth order")]
    NotDepthOrdered {
        /// The node being added.
        node: usize,
        /// Its depth.
        depth: usize,
        /// The depth of the node before it.
        previous: usize,
    },
    /// Only node 0 may lack a parent.
    #[error("node {node} has no parent; only the root (node 0) may")]
    MissingParent {
        /// The offending node.
        node: usize,
    },
    /// A tree needs a root.
    #[error("a draft tree needs at least the root node")]
    Empty,
}

/// A draft tree in depth order. See the module docs.
#[derive(Clone, PartialEq, Eq)]
pub struct DraftTree {
    tokens: Vec<u32>,
    parents: Vec<u32>,
    depths: Vec<u32>,
    has_children: Vec<bool>,
}

impl DraftTree {
    /// A tree holding only the root token.
    pub fn new(root: u32) -> Self {
        let mut t = DraftTree {
            tokens: Vec::with_capacity(64),
            parents: Vec::with_capacity(64),
            depths: Vec::with_capacity(64),
            has_children: Vec::with_capacity(64),
        };
        t.reset(root);
        t
    }

    /// Clears the tree back to a single root, keeping its allocations.
    pub fn reset(&mut self, root: u32) {
        self.tokens.clear();
        self.parents.clear();
        self.depths.clear();
        self.has_children.clear();
        self.tokens.push(root);
        self.parents.push(NO_PARENT);
        self.depths.push(0);
        self.has_children.push(false);
    }

    /// A chain: `root → drafts[0] → drafts[1] → …`.
    pub fn chain(root: u32, drafts: &[u32]) -> Self {
        let mut t = DraftTree::new(root);
        t.extend_chain(drafts);
        t
    }

    /// Appends a chain of tokens below the deepest-last node (the last node pushed).
    pub fn extend_chain(&mut self, drafts: &[u32]) {
        for &tok in drafts {
            let parent = self.len() - 1;
            self.push_unchecked(parent, tok);
        }
    }

    /// Builds a tree from a parent list (`None` only for node 0), validating depth order.
    pub fn from_parents(tokens: &[u32], parents: &[Option<usize>]) -> Result<Self, TreeError> {
        if tokens.is_empty() || parents.is_empty() {
            return Err(TreeError::Empty);
        }
        if parents[0].is_some() {
            return Err(TreeError::BadParent {
                node: 0,
                parent: parents[0].unwrap_or(0),
                len: 0,
            });
        }
        let mut t = DraftTree::new(tokens[0]);
        for (i, (&tok, &p)) in tokens.iter().zip(parents).enumerate().skip(1) {
            let p = p.ok_or(TreeError::MissingParent { node: i })?;
            t.push(p, tok)?;
        }
        Ok(t)
    }

    /// Builds a tree from token paths below the root (EAGLE / vLLM style path lists). Common
    /// prefixes are merged; nodes are emitted level by level, siblings in first-appearance order.
    /// An empty path list gives the root alone.
    pub fn from_paths<P: AsRef<[u32]>>(root: u32, paths: &[P]) -> Self {
        // Trie: (parent trie node, token) -> trie node, built path by path.
        struct TrieNode {
            token: u32,
            depth: usize,
            children: Vec<usize>,
        }
        let mut trie = vec![TrieNode {
            token: root,
            depth: 0,
            children: Vec::new(),
        }];
        for path in paths {
            let mut cur = 0usize;
            for &tok in path.as_ref() {
                let found = trie[cur]
                    .children
                    .iter()
                    .copied()
                    .find(|&c| trie[c].token == tok);
                cur = match found {
                    Some(c) => c,
                    None => {
                        let depth = trie[cur].depth + 1;
                        trie.push(TrieNode {
                            token: tok,
                            depth,
                            children: Vec::new(),
                        });
                        let id = trie.len() - 1;
                        trie[cur].children.push(id);
                        id
                    }
                };
            }
        }
        // Breadth-first emission keeps depth order.
        let mut out = DraftTree::new(root);
        let mut queue = std::collections::VecDeque::new();
        queue.push_back((0usize, 0usize)); // (trie node, tree node)
        while let Some((tn, node)) = queue.pop_front() {
            for &c in &trie[tn].children {
                let id = out.push_unchecked(node, trie[c].token);
                queue.push_back((c, id));
            }
        }
        out
    }

    /// Adds a child of `parent` carrying `token`; returns its id.
    pub fn push(&mut self, parent: NodeId, token: u32) -> Result<NodeId, TreeError> {
        let len = self.len();
        if parent >= len {
            return Err(TreeError::BadParent {
                node: len,
                parent,
                len,
            });
        }
        let depth = self.depths[parent] as usize + 1;
        let previous = *self.depths.last().unwrap_or(&0) as usize;
        if depth < previous {
            return Err(TreeError::NotDepthOrdered {
                node: len,
                depth,
                previous,
            });
        }
        Ok(self.push_unchecked(parent, token))
    }

    fn push_unchecked(&mut self, parent: NodeId, token: u32) -> NodeId {
        let id = self.tokens.len();
        self.tokens.push(token);
        self.parents.push(parent as u32);
        self.depths.push(self.depths[parent] + 1);
        self.has_children.push(false);
        self.has_children[parent] = true;
        id
    }

    /// Number of nodes, root included.
    #[inline]
    pub fn len(&self) -> usize {
        self.tokens.len()
    }

    /// Always false: a tree has at least its root. Provided for API symmetry.
    #[inline]
    pub fn is_empty(&self) -> bool {
        self.tokens.is_empty()
    }

    /// Number of draft nodes (all but the root).
    #[inline]
    pub fn draft_len(&self) -> usize {
        self.tokens.len() - 1
    }

    /// The root token.
    #[inline]
    pub fn root(&self) -> u32 {
        self.tokens[0]
    }

    /// Tokens of all nodes, by node id.
    #[inline]
    pub fn tokens(&self) -> &[u32] {
        &self.tokens
    }

    /// Token of node `n`.
    #[inline]
    pub fn token(&self, n: NodeId) -> u32 {
        self.tokens[n]
    }

    /// Parent of node `n` (`None` for the root).
    #[inline]
    pub fn parent(&self, n: NodeId) -> Option<NodeId> {
        let p = self.parents[n];
        (p != NO_PARENT).then_some(p as usize)
    }

    /// Depth of node `n` (root = 0): its position offset after the root.
    #[inline]
    pub fn depth(&self, n: NodeId) -> usize {
        self.depths[n] as usize
    }

    /// Depths of all nodes, by node id.
    pub fn depths(&self) -> impl ExactSizeIterator<Item = usize> + '_ {
        self.depths.iter().map(|&d| d as usize)
    }

    /// Depth of the deepest node.
    #[inline]
    pub fn max_depth(&self) -> usize {
        *self.depths.last().unwrap_or(&0) as usize
    }

    /// True when every node has at most one child (linear drafting).
    pub fn is_chain(&self) -> bool {
        self.parents
            .iter()
            .enumerate()
            .skip(1)
            .all(|(i, &p)| p as usize == i - 1)
    }

    /// True when node `n` has no children.
    #[inline]
    pub fn is_leaf(&self, n: NodeId) -> bool {
        !self.has_children[n]
    }

    /// Leaves in node-id order. Path `i` of [`DraftTree::paths`] ends at the `i`-th leaf.
    pub fn leaves(&self) -> impl Iterator<Item = NodeId> + '_ {
        self.has_children
            .iter()
            .enumerate()
            .filter(|(_, &c)| !c)
            .map(|(i, _)| i)
    }

    /// Number of leaves (= number of root-to-leaf paths).
    pub fn num_leaves(&self) -> usize {
        self.has_children.iter().filter(|&&c| !c).count()
    }

    /// True when `a` is an ancestor of `b` or `a == b`.
    pub fn is_ancestor_or_self(&self, a: NodeId, b: NodeId) -> bool {
        let da = self.depths[a];
        let mut cur = b;
        while self.depths[cur] > da {
            cur = self.parents[cur] as usize;
        }
        cur == a
    }

    /// Writes the root-to-`n` node list (root first) into `out`.
    pub fn path_to(&self, n: NodeId, out: &mut Vec<NodeId>) {
        out.clear();
        let mut cur = n;
        loop {
            out.push(cur);
            match self.parent(cur) {
                Some(p) => cur = p,
                None => break,
            }
        }
        out.reverse();
    }

    /// The node at depth `depth` on the root-to-`leaf` path.
    pub fn ancestor_at_depth(&self, leaf: NodeId, depth: usize) -> NodeId {
        let mut cur = leaf;
        while self.depths[cur] as usize > depth {
            cur = self.parents[cur] as usize;
        }
        cur
    }

    /// All root-to-leaf paths (node ids, root first), in leaf order.
    pub fn paths(&self) -> Vec<Vec<NodeId>> {
        self.leaves()
            .map(|leaf| {
                let mut p = Vec::new();
                self.path_to(leaf, &mut p);
                p
            })
            .collect()
    }

    /// The ancestor-or-self mask: `mask.get(q, k)` is true when node `q` may attend to node `k`.
    pub fn ancestor_mask(&self) -> AncestorMask {
        let n = self.len();
        let mut bits = vec![false; n * n];
        for q in 0..n {
            let mut cur = q;
            loop {
                bits[q * n + cur] = true;
                match self.parent(cur) {
                    Some(p) => cur = p,
                    None => break,
                }
            }
        }
        AncestorMask { n, bits }
    }

    /// Drops every node deeper than `max_depth` (nodes are depth-ordered, so this truncates).
    pub fn truncate_depth(&mut self, max_depth: usize) {
        let keep = self.depths.partition_point(|&d| d as usize <= max_depth);
        if keep == self.len() {
            return;
        }
        self.tokens.truncate(keep);
        self.parents.truncate(keep);
        self.depths.truncate(keep);
        self.has_children.truncate(keep);
        self.has_children.iter_mut().for_each(|c| *c = false);
        for i in 1..keep {
            let p = self.parents[i] as usize;
            self.has_children[p] = true;
        }
    }

    /// Position ids of the nodes when the root sits at absolute position `root_position`.
    pub fn positions(&self, root_position: usize) -> impl ExactSizeIterator<Item = usize> + '_ {
        self.depths.iter().map(move |&d| root_position + d as usize)
    }
}

impl fmt::Debug for DraftTree {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("DraftTree")
            .field("tokens", &self.tokens)
            .field(
                "parents",
                &(0..self.len()).map(|i| self.parent(i)).collect::<Vec<_>>(),
            )
            .finish()
    }
}

impl fmt::Display for DraftTree {
    /// One line per node, indented by depth: `#id token`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fn rec(t: &DraftTree, n: NodeId, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            writeln!(f, "{}#{} {}", "  ".repeat(t.depth(n)), n, t.token(n))?;
            for c in (n + 1)..t.len() {
                if t.parent(c) == Some(n) {
                    rec(t, c, f)?;
                }
            }
            Ok(())
        }
        rec(self, 0, f)
    }
}

/// Dense ancestor-or-self mask of a [`DraftTree`], row = query node, column = key node.
#[derive(Clone, PartialEq, Eq)]
pub struct AncestorMask {
    n: usize,
    bits: Vec<bool>,
}

impl AncestorMask {
    /// Side length (number of nodes).
    pub fn len(&self) -> usize {
        self.n
    }

    /// True for a zero-node mask (never produced by a tree).
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// May query node `q` attend to key node `k`?
    pub fn get(&self, q: NodeId, k: NodeId) -> bool {
        self.bits[q * self.n + k]
    }

    /// Fills an additive attention bias of shape `[n, past + n]` (row-major): 0 where a node may
    /// attend (every cached position, and its ancestors-or-self in the tree), `masked` elsewhere.
    pub fn fill_additive_bias(&self, past: usize, masked: f32, out: &mut Vec<f32>) {
        let w = past + self.n;
        out.clear();
        out.resize(self.n * w, 0.0);
        for q in 0..self.n {
            let row = &mut out[q * w + past..(q + 1) * w];
            for (k, v) in row.iter_mut().enumerate() {
                if !self.bits[q * self.n + k] {
                    *v = masked;
                }
            }
        }
    }
}

impl fmt::Display for AncestorMask {
    /// Rows of `1`/`.` characters, one per query node.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for q in 0..self.n {
            for k in 0..self.n {
                f.write_str(if self.get(q, k) { "1" } else { "." })?;
            }
            writeln!(f)?;
        }
        Ok(())
    }
}

impl fmt::Debug for AncestorMask {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Display::fmt(self, f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chain_is_a_tree_with_one_path() {
        let t = DraftTree::chain(7, &[1, 2, 3]);
        assert!(t.is_chain());
        assert_eq!(t.paths(), vec![vec![0, 1, 2, 3]]);
        assert_eq!(t.max_depth(), 3);
        assert_eq!(t.depths().collect::<Vec<_>>(), vec![0, 1, 2, 3]);
    }

    #[test]
    fn from_paths_merges_common_prefixes_in_depth_order() {
        let t = DraftTree::from_paths(9, &[vec![1, 2, 3], vec![1, 4], vec![5]]);
        assert_eq!(t.tokens(), &[9, 1, 5, 2, 4, 3]);
        assert_eq!(
            (0..t.len()).map(|i| t.parent(i)).collect::<Vec<_>>(),
            vec![None, Some(0), Some(0), Some(1), Some(1), Some(3)]
        );
        assert_eq!(t.paths(), vec![vec![0, 2], vec![0, 1, 4], vec![0, 1, 3, 5]]);
        assert!(!t.is_chain());
    }

    #[test]
    fn rendered_mask_is_ancestor_or_self() {
        let t = DraftTree::from_parents(
            &[0, 1, 2, 3, 4],
            &[None, Some(0), Some(0), Some(1), Some(2)],
        )
        .unwrap();
        let m = t.ancestor_mask();
        assert_eq!(m.to_string(), "1....\n11...\n1.1..\n11.1.\n1.1.1\n");
    }

    #[test]
    fn depth_order_is_enforced() {
        let mut t = DraftTree::chain(0, &[1, 2]);
        assert!(matches!(
            t.push(0, 5),
            Err(TreeError::NotDepthOrdered { .. })
        ));
        assert!(matches!(t.push(9, 5), Err(TreeError::BadParent { .. })));
    }

    #[test]
    fn additive_bias_marks_cached_positions_visible() {
        let t = DraftTree::from_parents(&[0, 1, 2], &[None, Some(0), Some(0)]).unwrap();
        let mut bias = Vec::new();
        t.ancestor_mask().fill_additive_bias(2, -1.0, &mut bias);
        #[rustfmt::skip]
        assert_eq!(bias, vec![
            0.0, 0.0, 0.0, -1.0, -1.0,
            0.0, 0.0, 0.0, 0.0, -1.0,
            0.0, 0.0, 0.0, -1.0, 0.0,
        ]);
    }

    #[test]
    fn truncate_depth_recomputes_leaves() {
        let mut t = DraftTree::from_paths(0, &[vec![1, 2, 3], vec![4]]);
        t.truncate_depth(1);
        assert_eq!(t.tokens(), &[0, 1, 4]);
        assert_eq!(t.leaves().collect::<Vec<_>>(), vec![1, 2]);
    }
}
