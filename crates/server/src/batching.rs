//! Cross-request batching in the pool: every worker's policy keeps its own loop, drafter,
//! verifier and episode state, and its target hands its vision-encoder and decoder calls to
//! one [`Batcher`] shared by all workers, which runs calls of equal shapes from concurrent
//! requests as one ONNX Runtime call (`wasd_adapters::batch`). Sessions are untouched: a
//! request's episode is moved into its worker's policy exactly as without batching.

use std::sync::{Arc, OnceLock};

use wasd_adapters::{Batcher, OnnxPolicy, PolicyConfig};
use wasd_spec_loop::{ActionOutput, Episode, Observation};

use crate::metrics::Metrics;
use crate::pool::{act_error, ActError, Backend, BackendFactory};
use crate::ServerConfig;

/// A worker's policy whose target runs its calls through the shared batcher.
pub struct BatchedPolicy {
    policy: OnnxPolicy,
    batcher: Arc<Batcher>,
}

impl BatchedPolicy {
    /// Wraps `policy`, giving its target `batcher`.
    pub fn new(mut policy: OnnxPolicy, batcher: Arc<Batcher>) -> Self {
        policy.target_mut().set_batcher(Some(batcher.clone()));
        BatchedPolicy { policy, batcher }
    }

    /// The policy.
    pub fn policy(&self) -> &OnnxPolicy {
        &self.policy
    }
}

impl Backend for BatchedPolicy {
    fn act(&mut self, obs: &Observation<'_>) -> Result<ActionOutput, ActError> {
        let _entered = self.batcher.enter();
        self.policy.act(obs).map_err(|e| act_error(&e))
    }

    fn has_episode_state(&self) -> bool {
        self.policy.has_episode_state()
    }

    fn is_lossless(&self) -> bool {
        self.policy.is_lossless()
    }

    fn act_in_episode(
        &mut self,
        episode: &mut Option<Episode>,
        obs: &Observation<'_>,
    ) -> Result<ActionOutput, ActError> {
        let ep = match episode {
            Some(ep) => ep,
            None => episode.insert(self.policy.begin_episode()),
        };
        ep.set_step(obs.step);
        let _entered = self.batcher.enter();
        self.policy
            .act_in_episode(ep, obs)
            .map_err(|e| act_error(&e))
    }
}

/// The factory of batched workers for `cfg`, and the cell the app's metrics go into once the
/// app exists (the batcher reports every group it runs there).
pub fn batched_factory(
    cfg: &PolicyConfig,
    settings: &ServerConfig,
) -> (BackendFactory, Arc<OnceLock<Arc<Metrics>>>) {
    let cell: Arc<OnceLock<Arc<Metrics>>> = Arc::new(OnceLock::new());
    let sink = cell.clone();
    let observer: wasd_adapters::BatchObserver = Arc::new(move |ev| {
        if let Some(m) = sink.get() {
            m.record_batch(ev);
        }
    });
    let batcher = Arc::new(Batcher::new(settings.batch_settings(), Some(observer)));
    let c = cfg.clone();
    let factory: BackendFactory = Arc::new(move || {
        c.build_onnx()
            .map(|p| Box::new(BatchedPolicy::new(p, batcher.clone())) as Box<dyn Backend>)
            .map_err(|e| e.to_string())
    });
    (factory, cell)
}
