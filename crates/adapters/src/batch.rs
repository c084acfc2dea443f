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
//! When a group runs:
//!
//! * a vision-encoder group (the first call of every action) as soon as it has its share of
//!   the requests in flight (below), or its oldest call has waited `window`;
//! * a decoder group as soon as it has its share, or none of the requests its members last
//!   ran with (their cohort: the rows of their previous group, which usually come back with the
//!   same shapes, as autoregressive steps do) is still working outside the batcher, or its
//!   oldest call has waited `4 x window`.
//!
//! A group's share is the most requests in flight at once lately (the peak over the last
//! quarter second, so a lone client never waits, and requests whose actions are out of step
//! fall into step) divided among the session replicas (one per core, at most 4), at most
//! `max_batch`: 8 requests on 2 replicas form two groups of 4 that run on both cores at once,
//! where one group of 8 would leave a core idle; 2 requests on 2 replicas run alone, each on
//! its own core, as unbatched workers do.
//!
//! Requests register with [`Batcher::enter`] for the duration of one action, on the thread
//! that runs it.

use std::collections::HashMap;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::ThreadId;
use std::time::{Duration, Instant};

use ort::value::DynValue;

use crate::AdapterError;

/// How long the peak of requests in flight is remembered.
const PEAK_HORIZON: Duration = Duration::from_millis(250);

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
            window: Duration::from_millis(8),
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
    /// What its thread waits on (woken alone: no thundering herd on every event).
    wake: Arc<Condvar>,
    thread: ThreadId,
    key: Key,
    since: Instant,
    inputs: Inputs,
}

/// Where a registered request is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// Outside the batcher (its own work between calls).
    Working,
    /// A call waits for its group.
    Waiting,
    /// A call runs in a group.
    Running,
}

struct Request {
    phase: Phase,
    /// The other requests of its latest group.
    cohort: Vec<ThreadId>,
}

#[derive(Default)]
struct State {
    next_id: u64,
    /// Registered requests, by the thread running each.
    requests: HashMap<ThreadId, Request>,
    pending: Vec<Pending>,
    /// The most requests registered at once since `peak_since`.
    peak: usize,
    peak_since: Option<Instant>,
    done: HashMap<u64, (Inputs, Result<Outputs, AdapterError>)>,
}

impl State {
    /// Does a cohort member of any of these threads still work outside the batcher?
    fn cohort_working(&self, threads: impl Iterator<Item = ThreadId>) -> bool {
        threads
            .filter_map(|t| self.requests.get(&t))
            .flat_map(|r| r.cohort.iter())
            .any(|m| {
                self.requests
                    .get(m)
                    .is_some_and(|r| r.phase == Phase::Working)
            })
    }

    /// Wakes the oldest waiting call of every key: the one that decides whether its group
    /// runs (the others sleep until their result is in, or their deadline).
    fn wake_heads(&self) {
        let mut seen: Vec<Key> = Vec::new();
        for p in &self.pending {
            if !seen.contains(&p.key) {
                seen.push(p.key);
                p.wake.notify_one();
            }
        }
    }

    fn set_phase(&mut self, thread: ThreadId, phase: Phase) {
        if let Some(r) = self.requests.get_mut(&thread) {
            r.phase = phase;
        }
    }
}

/// The rendezvous. Share one `Arc<Batcher>` between the targets of all workers of one config.
pub struct Batcher {
    settings: BatchSettings,
    /// How many groups can run at once (the session replicas).
    replicas: usize,
    state: Mutex<State>,
    observer: Option<BatchObserver>,
    /// The sessions every group runs on (loaded by the first target that joins; a few
    /// replicas so that groups can run on several cores), shared so their weights stay warm
    /// whichever worker leads.
    pub(crate) sessions: std::sync::OnceLock<Result<Vec<Mutex<crate::target::Sessions>>, String>>,
}

impl std::fmt::Debug for Batcher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Batcher")
            .field("settings", &self.settings)
            .finish()
    }
}

/// A request registered with the batcher (see [`Batcher::enter`]); unregisters when dropped.
pub struct Entered<'a>(&'a Batcher, ThreadId);

impl Drop for Entered<'_> {
    fn drop(&mut self) {
        let mut s = self.0.lock();
        s.requests.remove(&self.1);
        // One request fewer: a waiting group may now run.
        s.wake_heads();
    }
}

impl Batcher {
    /// A batcher with these settings (`max_batch` 0 is taken as 1: no batching) and one
    /// session replica per core, at most 4.
    pub fn new(settings: BatchSettings, observer: Option<BatchObserver>) -> Self {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        Self::with_replicas(settings, observer, cores.clamp(1, 4))
    }

    /// A batcher whose groups run on `replicas` session replicas (at least 1).
    pub fn with_replicas(
        settings: BatchSettings,
        observer: Option<BatchObserver>,
        replicas: usize,
    ) -> Self {
        Batcher {
            settings: BatchSettings {
                max_batch: settings.max_batch.max(1),
                ..settings
            },
            replicas: replicas.max(1),
            state: Mutex::new(State::default()),
            observer,
            sessions: std::sync::OnceLock::new(),
        }
    }

    /// The settings.
    pub fn settings(&self) -> BatchSettings {
        self.settings
    }

    /// How many session replicas the groups run on.
    pub fn replicas(&self) -> usize {
        self.replicas
    }

    /// The most calls one group takes now: the requests in flight lately, shared among the
    /// replicas, at most `max_batch`.
    fn share(&self, s: &State) -> usize {
        let in_flight = s.peak.max(s.requests.len()).max(1);
        in_flight
            .div_ceil(self.replicas)
            .clamp(1, self.settings.max_batch)
    }

    /// Registers the request this thread runs, for the duration of its action: while it
    /// works outside the batcher (tokenizing, drafting, verifying), waiting groups may give it
    /// time to join them. Requests that never enter are not waited for.
    pub fn enter(&self) -> Entered<'_> {
        let thread = std::thread::current().id();
        let mut s = self.lock();
        s.requests.insert(
            thread,
            Request {
                phase: Phase::Working,
                cohort: Vec::new(),
            },
        );
        let n = s.requests.len();
        let now = Instant::now();
        match s.peak_since {
            Some(t) if now.duration_since(t) < PEAK_HORIZON => s.peak = s.peak.max(n),
            _ => {
                s.peak = n;
                s.peak_since = Some(now);
            }
        }
        drop(s);
        Entered(self, thread)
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
        let thread = std::thread::current().id();
        let mut s = self.lock();
        let id = s.next_id;
        s.next_id += 1;
        s.set_phase(thread, Phase::Waiting);
        let wake = Arc::new(Condvar::new());
        s.pending.push(Pending {
            id,
            wake: wake.clone(),
            thread,
            key,
            since: Instant::now(),
            inputs,
        });
        s.wake_heads();
        loop {
            if let Some(r) = s.done.remove(&id) {
                s.set_phase(thread, Phase::Working);
                return r;
            }
            let Some(pos) = s.pending.iter().position(|p| p.id == id) else {
                // Taken by another thread's group: wait for its result.
                s = wake.wait(s).unwrap_or_else(|e| e.into_inner());
                continue;
            };
            // This call's group: the oldest calls of the same key, up to its share.
            let share = self.share(&s);
            let group: Vec<usize> = s
                .pending
                .iter()
                .enumerate()
                .filter(|(_, p)| p.key == key)
                .map(|(i, _)| i)
                .take(share)
                .collect();
            if !group.contains(&pos) {
                s = wake.wait(s).unwrap_or_else(|e| e.into_inner());
                continue;
            }
            let oldest = s.pending[group[0]].since;
            let now = Instant::now();
            let (deadline, settled) = match key {
                Key::Vision => (oldest + self.settings.window, false),
                Key::Decoder { .. } => (
                    oldest + 4 * self.settings.window,
                    !s.cohort_working(group.iter().map(|&i| s.pending[i].thread)),
                ),
            };
            let ready = group.len() >= share || now >= deadline || settled;
            if !ready {
                s = wake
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
        let mut threads = Vec::with_capacity(group.len());
        let mut wakes = Vec::with_capacity(group.len());
        let mut waits = Vec::with_capacity(group.len());
        let mut inputs = Vec::with_capacity(group.len());
        // Remove from the back so earlier indices stay valid, then restore the order.
        for &i in group.iter().rev() {
            let p = s.pending.remove(i);
            ids.push(p.id);
            threads.push(p.thread);
            wakes.push(p.wake);
            waits.push(start.saturating_duration_since(p.since));
            inputs.push(p.inputs);
        }
        ids.reverse();
        waits.reverse();
        inputs.reverse();
        for &t in &threads {
            s.set_phase(t, Phase::Running);
        }
        // The next calls of this key have a new oldest one.
        s.wake_heads();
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
        for &t in &threads {
            if let Some(r) = s.requests.get_mut(&t) {
                // Its thread goes on with this result (it works until its next call).
                r.phase = Phase::Working;
                r.cohort = threads.iter().copied().filter(|&m| m != t).collect();
            }
        }
        for ((id, x), r) in ids.into_iter().zip(inputs).zip(results) {
            s.done.insert(id, (x, r));
        }
        for w in &wakes {
            w.notify_one();
        }
        s.wake_heads();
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Barrier;

    fn row(v: f32) -> Inputs {
        Inputs::Vision {
            pixels: vec![v],
            proprio: Vec::new(),
        }
    }

    /// Echoes each row's pixel back and records the group sizes.
    fn echo(sizes: &Mutex<Vec<usize>>, rows: &[Inputs]) -> Result<Vec<Outputs>, AdapterError> {
        sizes.lock().unwrap().push(rows.len());
        Ok(rows
            .iter()
            .map(|r| match r {
                Inputs::Vision { pixels, .. } => Outputs::Vision {
                    features: pixels.clone(),
                },
                Inputs::Decoder { .. } => unreachable!(),
            })
            .collect())
    }

    /// `n` requests entered at once, each submitting one vision call to a batcher with a long
    /// window: every request gets its own row (and its inputs) back; the group sizes it ran.
    fn concurrent_vision_groups(n: usize, max_batch: usize, replicas: usize) -> Vec<usize> {
        let settings = BatchSettings {
            window: Duration::from_secs(5),
            max_batch,
        };
        let b = Batcher::with_replicas(settings, None, replicas);
        let sizes = Mutex::new(Vec::new());
        let entered = Barrier::new(n);
        std::thread::scope(|sc| {
            for i in 0..n {
                let (b, sizes, entered) = (&b, &sizes, &entered);
                sc.spawn(move || {
                    let _e = b.enter();
                    entered.wait();
                    let (back, out) = b.submit(Key::Vision, row(i as f32), |r| echo(sizes, r));
                    let Outputs::Vision { features } = out.unwrap() else {
                        panic!("wrong kind")
                    };
                    assert_eq!(features, vec![i as f32]);
                    assert!(
                        matches!(back, Inputs::Vision { pixels, .. } if pixels == vec![i as f32])
                    );
                });
            }
        });
        sizes.into_inner().unwrap()
    }

    #[test]
    fn concurrent_calls_of_one_key_run_as_one_group_and_get_their_own_rows() {
        assert_eq!(concurrent_vision_groups(4, 4, 1), vec![4]);
    }

    #[test]
    fn requests_in_flight_are_shared_among_the_replicas() {
        // Four in flight on two replicas: two groups of two (never one of four, which the long
        // window would otherwise have gathered).
        assert_eq!(concurrent_vision_groups(4, 8, 2), vec![2, 2]);
    }

    #[test]
    fn a_lone_call_and_other_keys_run_alone() {
        let b = Batcher::new(BatchSettings::default(), None);
        let sizes = Mutex::new(Vec::new());
        // Not entered: nobody to wait for, run at once.
        let t0 = Instant::now();
        let (_, out) = b.submit(Key::Vision, row(1.0), |r| echo(&sizes, r));
        assert!(out.is_ok());
        let (_, out) = b.submit(Key::Decoder { new: 1, past: 3 }, row(2.0), |r| {
            echo(&sizes, r)
        });
        assert!(out.is_ok());
        assert!(t0.elapsed() < Duration::from_secs(1));
        assert_eq!(*sizes.lock().unwrap(), vec![1, 1]);
    }

    #[test]
    fn a_failed_group_runs_row_by_row() {
        let b = Batcher::with_replicas(
            BatchSettings {
                window: Duration::from_secs(5),
                max_batch: 2,
            },
            None,
            1,
        );
        let sizes = Mutex::new(Vec::new());
        let start = Barrier::new(2);
        std::thread::scope(|sc| {
            for i in 0..2 {
                let (b, sizes, start) = (&b, &sizes, &start);
                sc.spawn(move || {
                    let _e = b.enter();
                    start.wait();
                    let (_, out) = b.submit(Key::Vision, row(i as f32), |r| {
                        if r.len() > 1 {
                            sizes.lock().unwrap().push(r.len());
                            Err(AdapterError::State("no batch axis".into()))
                        } else {
                            echo(sizes, r)
                        }
                    });
                    let Outputs::Vision { features } = out.unwrap() else {
                        panic!("wrong kind")
                    };
                    assert_eq!(features, vec![i as f32]);
                });
            }
        });
        assert_eq!(*sizes.lock().unwrap(), vec![2, 1, 1]);
    }
}
