//! Cross-request batching of ONNX Runtime calls: a rendezvous shared by the targets of several
//! worker threads.
//!
//! Each worker runs its own policy (its own loop, drafter, verifier and episode state) on its
//! own thread. A target with a [`Batcher`] hands its vision-encoder and decoder calls to the
//! batcher instead of running them at once; calls of the same [`Key`] (same model, same new
//! positions and same cached length) that arrive within the window are run as **one** ONNX
//! Runtime call, with one row per request, by one of the waiting threads (the leader, with its
//! own session). Only calls whose per-row shapes are equal are ever batched: with ONNX
//! Runtime's CPU kernels every row of such a batch is computed exactly as alone (checked bit
//! for bit in the tests and in `docs/SERVING.md`), so batching never changes an action. Calls
//! whose shapes differ (prompts of another length, speculative rounds that diverged) run in
//! their own groups, per request when alone.
//!
//! A group runs as soon as it has `max_batch` calls, or when no registered request is still
//! working outside the batcher (everybody else is waiting or running: waiting longer gains
//! nothing), or when its oldest call has waited `window`. Requests register with
//! [`Batcher::enter`] for the duration of one action.

use std::collections::HashMap;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use ort::value::DynValue;

use crate::AdapterError;

/// How calls are gathered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatchSettings {
    /// The longest a call waits for others to join its group.
    pub window: Duration,
    /// The most calls run as one.
    pub max_batch: usize,
}

impl Default for BatchSettings {
    fn default() -> Self {
        BatchSettings {
            window: Duration::from_millis(2),
            max_batch: 8,
        }
    }
}

/// Which calls may share one ONNX Runtime call: the same model and equal per-row shapes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Key {
    /// The vision encoder (every image has the model's input size after preprocessing).
    Vision,
    /// The decoder with `new` positions after `past` cached ones.
    Decoder {
        /// Positions run in this pass.
        new: usize,
        /// Positions already cached.
        past: usize,
    },
}

impl Key {
    /// `vision` or `decoder`.
    pub fn stage(&self) -> &'static str {
        match self {
            Key::Vision => "vision",
            Key::Decoder { .. } => "decoder",
        }
    }
}

/// One call's inputs (one row of a batch).
pub(crate) enum Inputs {
    /// Preprocessed pixels `[3, H, W]` and the robot state (empty: none).
    Vision { pixels: Vec<f32>, proprio: Vec<f32> },
    /// Embeddings `[t, H]`, additive bias `[t, p + t]`, positions `[t]` and the cached keys and
    /// values `[1, kv, p, d]` (moved in; handed back with the outputs).
    Decoder {
        embeds: Vec<f32>,
        bias: Vec<f32>,
        positions: Vec<i64>,
        past: Vec<DynValue>,
    },
}

/// One call's outputs.
pub(crate) enum Outputs {
    /// `image_features` `[N_v, H]`.
    Vision { features: Vec<f32> },
    /// Logits `[t, V]`, hidden states `[t, H]` (empty when the model has none) and the
    /// presents `[1, kv, p + t, d]`.
    Decoder {
        logits: Vec<f32>,
        hidden: Vec<f32>,
        present: Vec<DynValue>,
    },
}

/// What the batcher reports after every group it ran.
#[derive(Debug, Clone, Copy)]
pub struct BatchEvent<'a> {
    /// The group's key.
    pub key: Key,
    /// How long each call waited from its submission to the start of the run.
    pub waits: &'a [Duration],
    /// The batched call failed and every row was run alone instead.
    pub fell_back: bool,
}

/// Called after every group with its [`BatchEvent`].
pub type BatchObserver = Arc<dyn Fn(&BatchEvent<'_>) + Send + Sync>;

struct Pending {
    id: u64,
    key: Key,
    since: Instant,
    inputs: Inputs,
}

#[derive(Default)]
struct State {
    next_id: u64,
    active: usize,
    running: usize,
    pending: Vec<Pending>,
    done: HashMap<u64, (Inputs, Result<Outputs, AdapterError>)>,
}

impl State {
    /// Registered requests neither waiting nor running in a group.
    fn working(&self) -> usize {
        self.active
            .saturating_sub(self.pending.len() + self.running)
    }
}

/// The rendezvous. Share one `Arc<Batcher>` between the targets of all workers of one config.
pub struct Batcher {
    settings: BatchSettings,
    state: Mutex<State>,
    wake: Condvar,
    observer: Option<BatchObserver>,
}

impl std::fmt::Debug for Batcher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Batcher")
            .field("settings", &self.settings)
            .finish()
    }
}

/// A request registered with the batcher (see [`Batcher::enter`]); unregisters when dropped.
pub struct Entered<'a>(&'a Batcher);

impl Drop for Entered<'_> {
    fn drop(&mut self) {
        let mut s = self.0.lock();
        s.active = s.active.saturating_sub(1);
        drop(s);
        // Fewer working requests: a waiting group may now run.
        self.0.wake.notify_all();
    }
}

impl Batcher {
    /// A batcher with these settings (`max_batch` 0 is taken as 1: no batching).
    pub fn new(settings: BatchSettings, observer: Option<BatchObserver>) -> Self {
        Batcher {
            settings: BatchSettings {
                max_batch: settings.max_batch.max(1),
                ..settings
            },
            state: Mutex::new(State::default()),
            wake: Condvar::new(),
            observer,
        }
    }

    /// The settings.
    pub fn settings(&self) -> BatchSettings {
        self.settings
    }

    /// Registers one request for the duration of its action: while it works outside the
    /// batcher (tokenizing, drafting, verifying), waiting groups give it up to the window to
    /// join them. Requests that never enter are not waited for.
    pub fn enter(&self) -> Entered<'_> {
        self.lock().active += 1;
        Entered(self)
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Submits one call and returns its inputs back with its outputs. If this thread leads a
    /// group, `run` runs the group's inputs (in order; one output per input, or an error for
    /// the whole group, after which every row is run alone through `run`).
    pub(crate) fn submit<F>(
        &self,
        key: Key,
        inputs: Inputs,
        mut run: F,
    ) -> (Inputs, Result<Outputs, AdapterError>)
    where
        F: FnMut(&[Inputs]) -> Result<Vec<Outputs>, AdapterError>,
    {
        let mut s = self.lock();
        let id = s.next_id;
        s.next_id += 1;
        s.pending.push(Pending {
            id,
            key,
            since: Instant::now(),
            inputs,
        });
        self.wake.notify_all();
        loop {
            if let Some(r) = s.done.remove(&id) {
                return r;
            }
            let Some(pos) = s.pending.iter().position(|p| p.id == id) else {
                // Taken by another thread's group: wait for its result.
                s = self.wake.wait(s).unwrap_or_else(|e| e.into_inner());
                continue;
            };
            // This call's group: the oldest calls of the same key, up to `max_batch`.
            let group: Vec<usize> = s
                .pending
                .iter()
                .enumerate()
                .filter(|(_, p)| p.key == key)
                .map(|(i, _)| i)
                .take(self.settings.max_batch)
                .collect();
            if !group.contains(&pos) {
                s = self.wake.wait(s).unwrap_or_else(|e| e.into_inner());
                continue;
            }
            let oldest = s.pending[group[0]].since;
            let deadline = oldest + self.settings.window;
            let now = Instant::now();
            let ready =
                group.len() >= self.settings.max_batch || s.working() == 0 || now >= deadline;
            if !ready {
                s = self
                    .wake
                    .wait_timeout(s, deadline - now)
                    .unwrap_or_else(|e| e.into_inner())
                    .0;
                continue;
            }
            s = self.lead(s, &group, key, &mut run);
        }
    }

    /// Takes the group's calls out of the queue, runs them without the lock, and files the
    /// results.
    fn lead<'s, F>(
        &'s self,
        mut s: MutexGuard<'s, State>,
        group: &[usize],
        key: Key,
        run: &mut F,
    ) -> MutexGuard<'s, State>
    where
        F: FnMut(&[Inputs]) -> Result<Vec<Outputs>, AdapterError>,
    {
        let start = Instant::now();
        let mut ids = Vec::with_capacity(group.len());
        let mut waits = Vec::with_capacity(group.len());
        let mut inputs = Vec::with_capacity(group.len());
        // Remove from the back so earlier indices stay valid, then restore the order.
        for &i in group.iter().rev() {
            let p = s.pending.remove(i);
            ids.push(p.id);
            waits.push(start.saturating_duration_since(p.since));
            inputs.push(p.inputs);
        }
        ids.reverse();
        waits.reverse();
        inputs.reverse();
        s.running += ids.len();
        drop(s);
        let n = ids.len();
        // A panicking run must still answer every call of the group (their threads wait).
        let (results, fell_back) =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| run_group(&inputs, run)))
                .unwrap_or_else(|_| {
                    let err = || {
                        Err(AdapterError::State(
                            "a batched ONNX Runtime call panicked".into(),
                        ))
                    };
                    ((0..n).map(|_| err()).collect(), true)
                });
        if let Some(obs) = &self.observer {
            obs(&BatchEvent {
                key,
                waits: &waits,
                fell_back,
            });
        }
        let mut s = self.lock();
        s.running -= n;
        for ((id, x), r) in ids.into_iter().zip(inputs).zip(results) {
            s.done.insert(id, (x, r));
        }
        self.wake.notify_all();
        s
    }
}

/// Runs a group as one call; if that fails for a group of several, runs each row alone (the
/// error of a row then stays that row's).
fn run_group<F>(inputs: &[Inputs], run: &mut F) -> (Vec<Result<Outputs, AdapterError>>, bool)
where
    F: FnMut(&[Inputs]) -> Result<Vec<Outputs>, AdapterError>,
{
    let n = inputs.len();
    let one = |run: &mut F, x: &Inputs| {
        run(std::slice::from_ref(x)).and_then(|mut o| {
            o.pop()
                .ok_or_else(|| AdapterError::State("a batched call returned no row".into()))
        })
    };
    if n == 1 {
        return (vec![one(run, &inputs[0])], false);
    }
    match run(inputs) {
        Ok(out) if out.len() == n => (out.into_iter().map(Ok).collect(), false),
        _ => (inputs.iter().map(|x| one(run, x)).collect(), true),
    }
}
