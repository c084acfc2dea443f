//! A verifier defined outside wasd's own crates: it depends on `wasd-spec-loop` alone.
//!
//! `GripperStrict` walks the draft tree like Spec-VLA, but uses a per-DoF rule: arm DoFs are
//! accepted within `tolerance` bins; the gripper DoF (the last one) must match exactly.

use wasd_spec_loop::{Tail, Verdict, Verifier, VerifyInput};

/// Arm DoFs within `tolerance` (codec units); the gripper exact.
#[derive(Debug, Clone, Copy)]
pub struct GripperStrict {
    /// Tolerance for arm DoFs.
    pub tolerance: f64,
}

impl Verifier for GripperStrict {
    fn name(&self) -> &str {
        "gripper-strict"
    }

    fn verify(&mut self, input: &VerifyInput<'_>) -> Verdict {
        let tree = input.tree();
        let refs = input.target_next.expect("needs the target pass");
        let ctx = &input.ctx;
        let gripper = ctx.codec.action_dim() - 1;
        let mut best = (0usize, 0usize); // (path, accepted)
        let mut path = Vec::new();
        for (pi, leaf) in tree.leaves().enumerate() {
            tree.path_to(leaf, &mut path);
            let mut prefix = ctx.committed.to_vec();
            let mut accepted = 0;
            for w in path.windows(2) {
                let (draft, target) = (tree.token(w[1]), refs[w[0]]);
                let dof = ctx.codec.dof_of_position(prefix.len());
                let ok = match (dof, ctx.codec.distance(&prefix, draft, target)) {
                    (Some(d), Some(_)) if d == gripper => draft == target,
                    (_, Some(dist)) => dist <= self.tolerance,
                    (_, None) => draft == target,
                };
                if !ok {
                    break;
                }
                accepted += 1;
                prefix.push(draft);
            }
            if accepted > best.1 {
                best = (pi, accepted);
            }
        }
        let accepted = best.1.min(ctx.remaining());
        let tail = if ctx.decided() + accepted >= ctx.horizon {
            Tail::Complete
        } else {
            let leaf = tree.leaves().nth(best.0).expect("path exists");
            Tail::Correction(refs[tree.ancestor_at_depth(leaf, accepted)])
        };
        Verdict {
            path: best.0,
            accepted,
            tail,
        }
    }
}
