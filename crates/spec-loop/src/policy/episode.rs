//! Episode state as a value: what a [`Policy`]'s plug-ins remember from one action to the next
//! (KERV's action history and step cadence, HeiSD's trajectory window) and the episode's step,
//! moved out of the policy and back, so that one loaded policy can serve many episodes (a
//! server's sessions) and any policy built from the same config can continue any of them.

use super::{ActionOutput, Policy, SpecError};
use crate::observation::Observation;
use crate::traits::{Drafter, EpisodeState, TargetModel, Verifier, WorldBias};

/// One episode's state: the verifier's and the drafter's episode state (`None` for plug-ins
/// without any) and the next control step. Made by [`Policy::begin_episode`] or
/// [`Policy::take_episode`]; used with [`Policy::act_in_episode`] or
/// [`Policy::restore_episode`] on a policy built from the same config.
#[derive(Debug, Default)]
pub struct Episode {
    target: Option<EpisodeState>,
    verifier: Option<EpisodeState>,
    drafter: Option<EpisodeState>,
    /// Prefill drafting's memory (the previous action, its acceptance).
    prefill_draft: Option<super::prefill_draft::DraftMemory>,
    step: usize,
}

impl Episode {
    /// The control step the next action is decoded at.
    pub fn step(&self) -> usize {
        self.step
    }

    /// Sets the control step of the next action (a client that counts its own steps).
    pub fn set_step(&mut self, step: usize) {
        self.step = step;
    }
}

impl<T, D, V, W> Policy<T, D, V, W>
where
    T: TargetModel,
    D: Drafter,
    V: Verifier,
    W: WorldBias,
{
    /// Does any part keep state across the actions of an episode? Then every episode needs
    /// its own [`Episode`] (or [`Policy::reset_episode`] between episodes), and interleaving
    /// two episodes through one policy without moving their state mixes them.
    pub fn has_episode_state(&self) -> bool {
        self.target.has_episode_state()
            || self.prefill_draft.is_some()
            || self.verifier.has_episode_state()
            || self.drafter.as_ref().is_some_and(|d| d.has_episode_state())
    }

    /// A fresh episode (step 0). The policy's own current episode is reset as well.
    pub fn begin_episode(&mut self) -> Episode {
        self.reset_episode();
        self.take_episode()
    }

    /// Moves the current episode's state out of the policy, leaving it as after
    /// [`Policy::reset_episode`]. The policy does not count steps: the episode's step is 0
    /// (see [`Episode::set_step`]).
    pub fn take_episode(&mut self) -> Episode {
        Episode {
            target: self.target.take_episode(),
            verifier: self.verifier.take_episode(),
            drafter: self.drafter.as_mut().and_then(|d| d.take_episode()),
            prefill_draft: self
                .prefill_draft
                .as_mut()
                .map(|p| std::mem::take(&mut p.memory)),
            step: 0,
        }
    }

    /// Replaces the policy's current episode with `episode` (taken from a policy built the
    /// same way). A plug-in with episode state that finds none in `episode` starts a fresh
    /// episode; a state of another kind is an error (the policy is then reset).
    pub fn restore_episode(&mut self, episode: Episode) -> Result<(), SpecError> {
        self.reset_episode();
        let bad = |part: &str, e: crate::BoxError| {
            SpecError::Incompatible(format!("restoring the {part}'s episode state: {e}"))
        };
        if let Some(s) = episode.target {
            if let Err(e) = self.target.restore_episode(s) {
                self.reset_episode();
                return Err(bad("target", e));
            }
        }
        if let Some(s) = episode.verifier {
            if let Err(e) = self.verifier.restore_episode(s) {
                self.reset_episode();
                return Err(bad("verifier", e));
            }
        }
        if let Some(p) = &mut self.prefill_draft {
            p.memory = episode.prefill_draft.unwrap_or_default();
        }
        if let Some(s) = episode.drafter {
            let r = match &mut self.drafter {
                Some(d) => d.restore_episode(s),
                None => Err("the policy has no drafter".into()),
            };
            if let Err(e) = r {
                self.reset_episode();
                return Err(bad("drafter", e));
            }
        }
        Ok(())
    }

    /// Decodes one action of `episode` at its step (`obs.step` is ignored): its state goes
    /// into the policy for this action and back into `episode` afterwards, and its step
    /// advances when the action succeeds. The policy's own episode is left fresh, whatever
    /// happens.
    pub fn act_in_episode(
        &mut self,
        episode: &mut Episode,
        obs: &Observation<'_>,
    ) -> Result<ActionOutput, SpecError> {
        let step = episode.step;
        if let Err(e) = self.restore_episode(std::mem::take(episode)) {
            *episode = self.take_episode();
            episode.step = step;
            return Err(e);
        }
        let r = self.act(&Observation { step, ..*obs });
        *episode = self.take_episode();
        episode.step = if r.is_ok() { step + 1 } else { step };
        r
    }
}
