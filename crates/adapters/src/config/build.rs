//! Assembling a policy from a [`PolicyConfig`]: every part loaded and checked, then the
//! schedule settings (concurrent world bias, prefill drafting, adaptive draft shape) applied.

use std::path::Path;

use wasd_spec_loop::{
    AutoShapeConfig, Drafter, Eagle2Config, Policy, TargetModel, Verifier, WorldBias,
};
use wasd_verifiers::{Exact, Rho};
use wasd_wab::{NoWorldBias, OnnxWorldBias, WabForm};

use super::{BoxedPartsPolicy, DynPolicy, OnnxPolicy, PolicyConfig};
use crate::{
    codec_from_manifest, AdapterError, DraftMode, OnnxDrafter, OnnxTarget, RuntimeOptions,
};

impl PolicyConfig {
    /// Loads every part and assembles the policy. Checks happen here: files, tensors,
    /// vocabulary and hidden sizes, tree support.
    pub fn build(&self) -> Result<DynPolicy, AdapterError> {
        let p = self.parts()?;
        let target: Box<dyn TargetModel + Send> = Box::new(p.target);
        let policy = Policy::new(target, p.drafter, p.verifier, p.world_bias, p.codec)
            .map_err(|e| AdapterError::Incompatible(e.to_string()))?;
        self.schedule(policy)
    }

    /// Like [`PolicyConfig::build`], keeping the concrete [`OnnxTarget`] (for run-time
    /// accounting in benchmarks).
    pub fn build_onnx(&self) -> Result<OnnxPolicy, AdapterError> {
        let p = self.parts()?;
        let policy = Policy::new(p.target, p.drafter, p.verifier, p.world_bias, p.codec)
            .map_err(|e| AdapterError::Incompatible(e.to_string()))?;
        self.schedule(policy)
    }

    /// The adaptive draft shape's settings for `shape = "auto"` (`None` otherwise).
    pub fn auto_shape(&self) -> Option<AutoShapeConfig> {
        let d = &self.drafter;
        (d.shape == "auto").then(|| AutoShapeConfig {
            max_gamma: d.gamma,
            calibration: d.calibration.unwrap_or(4 * (d.gamma + 1)),
            lossless: false, // taken from the verifier by the policy
        })
    }

    /// Applies the schedule settings: the concurrent world bias, prefill drafting and the
    /// adaptive shape.
    fn schedule<T: TargetModel + Send>(
        &self,
        mut policy: BoxedPartsPolicy<T>,
    ) -> Result<BoxedPartsPolicy<T>, AdapterError> {
        policy.set_concurrent_world_bias(self.runtime.concurrent_world_bias());
        match self.drafter.prefill_draft.as_str() {
            "none" => {}
            "previous-action" => policy
                .set_prefill_draft(Some(self.drafter.prefill_draft_rho.unwrap_or(0.0)))
                .map_err(|e| self.err(e.to_string()))?,
            k => {
                return Err(self.err(format!(
                    "drafter.prefill_draft `{k}` (none, previous-action)"
                )))
            }
        }
        if let Some(shape) = self.auto_shape() {
            if self.drafter.kind != "eagle" {
                return Err(self.err(format!(
                    "drafter.shape = \"auto\" needs drafter.kind = \"eagle\", not `{}`",
                    self.drafter.kind
                )));
            }
            policy
                .set_auto_shape(shape)
                .map_err(|e| self.err(e.to_string()))?;
        }
        Ok(policy)
    }

    fn eagle(
        &self,
        target: &OnnxTarget,
        tdir: &Path,
        opts: &RuntimeOptions,
    ) -> Result<OnnxDrafter, AdapterError> {
        let d = &self.drafter;
        let mode = match d.shape.as_str() {
            "chain" | "auto" if d.gamma >= 1 => DraftMode::Chain(d.gamma),
            "tree" if d.total_tokens >= 2 && d.top_k >= 1 => DraftMode::Tree(Eagle2Config {
                total_tokens: d.total_tokens,
                depth: d.depth,
                top_k: d.top_k,
            }),
            s => {
                return Err(self.err(format!(
                    "drafter.shape `{s}` with gamma {} / total_tokens {} / top_k {} \
                     (chain and auto need gamma >= 1; tree needs total_tokens >= 2, top_k >= 1)",
                    d.gamma, d.total_tokens, d.top_k
                )))
            }
        };
        let dir = d
            .dir
            .as_ref()
            .map(|p| self.resolve(p))
            .ok_or_else(|| self.err("drafter.dir is required for an eagle drafter"))?;
        if !target
            .manifest()
            .decoder
            .as_ref()
            .is_some_and(|x| x.hidden_states)
        {
            return Err(self.err("the eagle drafter needs a target with hidden_states"));
        }
        OnnxDrafter::load(&dir, tdir, mode, opts)
    }

    fn retrieval(&self) -> Result<wasd_verifiers::RetrievalDrafter, AdapterError> {
        let path = self
            .drafter
            .store
            .as_ref()
            .map(|p| self.resolve(p))
            .ok_or_else(|| self.err("drafter.store (a .wret retrieval store) is required"))?;
        let store = wasd_verifiers::RetrievalStore::load(&path)
            .map_err(|e| self.err(format!("retrieval store {}: {e}", path.display())))?;
        let config = self.drafter.retrieval.clone().unwrap_or_default();
        if config.scope == wasd_verifiers::RetrievalScope::Task && store.collections().is_empty() {
            return Err(self.err(format!(
                "drafter.retrieval.scope = \"task\" needs a store with task collections; {} has \
                 none (a version-1 store: rebuild it with python -m wasd_train.retrieval_store)",
                path.display()
            )));
        }
        Ok(wasd_verifiers::RetrievalDrafter::new(store, config))
    }

    /// The ONNX Runtime session options of `[target] intra_threads` and `[runtime]`.
    pub fn runtime_options(&self) -> Result<RuntimeOptions, AdapterError> {
        let r = &self.runtime;
        let optimization = wasd_onnx::OptLevel::parse(&r.optimization).ok_or_else(|| {
            self.err(format!(
                "runtime.optimization `{}` (disable, basic, extended, layout, all)",
                r.optimization
            ))
        })?;
        Ok(RuntimeOptions {
            intra_threads: self.target.intra_threads,
            optimization,
            memory_pattern: r.memory_pattern,
            cpu_arena: r.cpu_arena,
            spinning: r.spinning,
            prepacking: r.prepacking,
            ..RuntimeOptions::default()
        })
    }

    fn parts(&self) -> Result<Parts, AdapterError> {
        let opts = self.runtime_options()?;
        let tdir = self.target_dir();
        let mut target = OnnxTarget::load(&tdir, &opts)?;
        if let Some(reuse) = self.target.prefill_reuse {
            target
                .set_prefill_reuse(Some(reuse))
                .map_err(|e| self.err(e.to_string()))?;
        }
        let codec = codec_from_manifest(target.manifest(), self.target.unnorm_key.as_deref())?;
        let wdir = self
            .world_bias
            .dir
            .as_ref()
            .map(|d| self.resolve(d))
            .unwrap_or_else(|| tdir.clone());
        let world_bias: Box<dyn WorldBias + Send> = match self.world_bias.kind.as_str() {
            "none" => Box::new(NoWorldBias),
            "onnx" => Box::new(OnnxWorldBias::load(&wdir, WabForm::Fused, &opts)?),
            "onnx-split" => Box::new(OnnxWorldBias::load(&wdir, WabForm::Split, &opts)?),
            k => return Err(self.err(format!("world_bias.kind `{k}` (none, onnx, onnx-split)"))),
        };
        let drafter: Option<Box<dyn Drafter + Send>> = match self.drafter.kind.as_str() {
            "none" => None,
            "eagle" => Some(Box::new(self.eagle(&target, &tdir, &opts)?)),
            "retrieval" => Some(Box::new(self.retrieval()?)),
            "hybrid" => Some(Box::new(wasd_verifiers::HybridDrafter::new(
                self.retrieval()?,
                self.eagle(&target, &tdir, &opts)?,
                self.drafter.hybrid.unwrap_or_default(),
            ))),
            k => {
                return Err(self.err(format!(
                    "drafter.kind `{k}` (none, eagle, retrieval, hybrid)"
                )))
            }
        };
        let verifier: Box<dyn Verifier + Send> = match self.verifier.kind.as_str() {
            "exact" => Box::new(Exact),
            "rho" => {
                let r = self
                    .verifier
                    .rho
                    .ok_or_else(|| self.err("verifier.rho is required for kind = \"rho\""))?;
                if !(r.is_finite() && r >= 0.0) {
                    return Err(self.err(format!(
                        "verifier.rho must be a finite number >= 0, got {r}"
                    )));
                }
                Box::new(Rho::new(r))
            }
            "kerv" => Box::new(wasd_verifiers::Kerv::new(
                self.verifier.kerv.clone().unwrap_or_default(),
            )),
            "heisd" => Box::new(wasd_verifiers::HeiSd::new(
                self.verifier.heisd.clone().unwrap_or_default(),
            )),
            k => return Err(self.err(format!("verifier.kind `{k}` (exact, rho, kerv, heisd)"))),
        };
        Ok(Parts {
            target,
            drafter,
            verifier,
            world_bias,
            codec,
        })
    }
}

struct Parts {
    target: OnnxTarget,
    drafter: Option<Box<dyn Drafter + Send>>,
    verifier: Box<dyn Verifier + Send>,
    world_bias: Box<dyn WorldBias + Send>,
    codec: Box<dyn wasd_spec_loop::ActionCodec>,
}
