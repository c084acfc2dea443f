//! The query schedule: the adaptive draft shape ([`crate::shape`]) and the concurrent vision
//! encoder + world bias.

use std::time::{Duration, Instant};

use super::{Policy, SpecError};
use crate::observation::{Observation, PatchEmbeddings};
use crate::shape::{AutoShape, AutoShapeConfig};
use crate::traits::{Drafter, TargetModel, Verifier, WorldBias};
use crate::BoxError;

/// What encoding one query returns: the patches, the vision encoder's time and the bias.
pub(super) type Encoded = (
    Result<PatchEmbeddings, BoxError>,
    Duration,
    Result<Option<Vec<f32>>, BoxError>,
);

/// Runs the vision encoder and the world bias of one query for a patch grid and width.
pub(super) type EncodeFn<T, W> =
    fn(&mut T, &mut W, &Observation<'_>, (usize, usize), usize) -> Encoded;

impl<T, D, V, W> Policy<T, D, V, W>
where
    T: TargetModel,
    D: Drafter,
    V: Verifier,
    W: WorldBias,
{
    /// Chooses the chain length of every round from measured costs and acceptance
    /// ([`crate::shape`]); the drafter's own chain length should be at least
    /// `config.max_gamma`. Needs a chain drafter. `config.lossless` is taken from the verifier.
    pub fn set_auto_shape(&mut self, config: AutoShapeConfig) -> Result<(), SpecError> {
        match &self.drafter {
            None => Err(SpecError::Incompatible(
                "an adaptive draft shape needs a drafter".into(),
            )),
            Some(d) if d.proposes_trees() => Err(SpecError::Incompatible(
                "an adaptive draft shape needs a chain drafter, not a tree".into(),
            )),
            Some(_) => {
                let config = AutoShapeConfig {
                    lossless: self.verifier.is_lossless(),
                    ..config
                };
                self.shape = Some(AutoShape::new(config, self.codec.tokens_per_action()));
                Ok(())
            }
        }
    }

    /// The adaptive draft shape's state (costs, acceptance, plan), if enabled.
    pub fn auto_shape(&self) -> Option<&AutoShape> {
        self.shape.as_ref()
    }
}

impl<T, D, V, W> Policy<T, D, V, W>
where
    T: TargetModel + Send,
    D: Drafter,
    V: Verifier,
    W: WorldBias + Send,
{
    /// Runs the world bias on a second thread while the vision encoder runs (from the second
    /// query on, once the patch shape is known). Outputs are unchanged; it pays where a core is
    /// idle during the query, and only with a world bias (`name() != "none"`).
    pub fn set_concurrent_world_bias(&mut self, on: bool) {
        self.concurrent = (on && self.world_bias.name() != "none").then_some(encode_concurrent);
    }
}

fn encode_concurrent<T: TargetModel + Send, W: WorldBias + Send>(
    target: &mut T,
    world_bias: &mut W,
    obs: &Observation<'_>,
    grid: (usize, usize),
    width: usize,
) -> Encoded {
    std::thread::scope(|s| {
        let wb = s.spawn(|| world_bias.bias(obs, grid, width));
        let t0 = Instant::now();
        let patches = target.encode_image(obs);
        let vision = t0.elapsed();
        let bias = wb
            .join()
            .unwrap_or_else(|_| Err("the world-bias thread panicked".into()));
        (patches, vision, bias)
    })
}
