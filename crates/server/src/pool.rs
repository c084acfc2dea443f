//! The worker pool: `N` threads, each with its own policy (its own ONNX Runtime sessions),
//! behind a bounded queue. A full queue refuses at once (the caller answers 503).

use std::panic::AssertUnwindSafe;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;
use wasd_spec_loop::{ActionOutput, Episode, ImageView, Observation, SpecError};

use crate::codec::ActRequest;
use crate::metrics::Metrics;
use crate::session::SessionGuard;

/// Why a backend produced no action.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ActError {
    /// The request's content is the client's error (HTTP `status`, error `kind`).
    Input {
        /// HTTP status (4xx).
        status: u16,
        /// Error kind for `/metrics` (one of [`crate::metrics::ERROR_KINDS`]).
        kind: &'static str,
        /// What is wrong.
        message: String,
    },
    /// The policy failed (500).
    Failed(String),
}

impl std::fmt::Display for ActError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ActError::Input { message, .. } | ActError::Failed(message) => f.write_str(message),
        }
    }
}

impl From<String> for ActError {
    fn from(s: String) -> Self {
        ActError::Failed(s)
    }
}

/// A policy error as the server answers it: bad input (robot state, too long an
/// instruction) is the client's, everything else the server's.
pub fn act_error(e: &SpecError) -> ActError {
    if let Some(a) = wasd_adapters::instruction_error(e) {
        return ActError::Input {
            status: 413,
            kind: "instruction_too_long",
            message: a.to_string(),
        };
    }
    if let Some(p) = wasd_adapters::proprio_error(e) {
        return ActError::Input {
            status: 400,
            kind: "bad_proprio",
            message: p.to_string(),
        };
    }
    ActError::Failed(e.to_string())
}

/// What a worker runs: one policy, used by one thread at a time.
pub trait Backend: Send {
    /// Decodes one action (no episode: a stateless request).
    fn act(&mut self, obs: &Observation<'_>) -> Result<ActionOutput, ActError>;

    /// Does the policy keep state across an episode's actions (then every request must name
    /// a session)?
    fn has_episode_state(&self) -> bool {
        false
    }

    /// Does the policy reproduce its target's greedy decoding exactly (AR, or a lossless
    /// verifier over an exact target)? Reported by `/health`.
    fn is_lossless(&self) -> bool {
        false
    }

    /// Decodes one action of a session's episode at `obs.step`: `episode` (`None`: a new
    /// one) is moved into the policy for this action and back. Default: [`Backend::act`].
    fn act_in_episode(
        &mut self,
        episode: &mut Option<Episode>,
        obs: &Observation<'_>,
    ) -> Result<ActionOutput, ActError> {
        let _ = episode;
        self.act(obs)
    }
}

impl Backend for wasd_adapters::DynPolicy {
    fn act(&mut self, obs: &Observation<'_>) -> Result<ActionOutput, ActError> {
        wasd_adapters::DynPolicy::act(self, obs).map_err(|e| act_error(&e))
    }

    fn has_episode_state(&self) -> bool {
        wasd_adapters::DynPolicy::has_episode_state(self)
    }

    fn is_lossless(&self) -> bool {
        wasd_adapters::DynPolicy::is_lossless(self)
    }

    fn act_in_episode(
        &mut self,
        episode: &mut Option<Episode>,
        obs: &Observation<'_>,
    ) -> Result<ActionOutput, ActError> {
        let ep = match episode {
            Some(ep) => ep,
            None => episode.insert(self.begin_episode()),
        };
        ep.set_step(obs.step);
        wasd_adapters::DynPolicy::act_in_episode(self, ep, obs).map_err(|e| act_error(&e))
    }
}

/// Builds one worker's backend (called once per worker, and again after a panic).
pub type BackendFactory = Arc<dyn Fn() -> Result<Box<dyn Backend>, String> + Send + Sync>;

/// One queued request.
pub struct Job {
    /// The decoded request.
    pub req: ActRequest,
    /// When it entered the queue.
    pub enqueued: Instant,
    /// Where the worker answers.
    pub reply: oneshot::Sender<JobDone>,
    /// The locked session the request runs in (released when the worker is done with it).
    pub session: Option<SessionGuard>,
}

/// A worker's answer.
pub struct JobDone {
    /// The action, or the policy's error.
    pub result: Result<ActionOutput, ActError>,
    /// The step the action was decoded at (sessions; 0 otherwise).
    pub step: usize,
    /// Time in the queue.
    pub queue_wait: Duration,
    /// Time in the policy.
    pub policy_time: Duration,
}

/// Why a job was not queued.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SubmitError {
    /// The queue is full.
    Full,
    /// The pool is shutting down.
    Closed,
}

/// The pool.
pub struct Pool {
    tx: Mutex<Option<SyncSender<Job>>>,
    handles: Mutex<Vec<JoinHandle<()>>>,
    metrics: Arc<Metrics>,
    stateful: bool,
    lossless: bool,
}

impl Pool {
    /// Starts `workers` threads, each building its backend with `factory`; returns once all
    /// are ready, or the first build error.
    pub fn start(
        factory: BackendFactory,
        workers: usize,
        queue: usize,
        delay: Duration,
        metrics: Arc<Metrics>,
    ) -> Result<Pool, String> {
        let (tx, rx) = mpsc::sync_channel::<Job>(queue);
        let rx = Arc::new(Mutex::new(rx));
        let (ready_tx, ready_rx) = mpsc::channel::<Result<(bool, bool), String>>();
        let mut handles = Vec::with_capacity(workers);
        for i in 0..workers {
            let (factory, rx, ready, metrics) = (
                factory.clone(),
                rx.clone(),
                ready_tx.clone(),
                metrics.clone(),
            );
            let h = std::thread::Builder::new()
                .name(format!("wasd-worker-{i}"))
                .spawn(move || worker(factory, rx, ready, metrics, delay))
                .map_err(|e| format!("cannot spawn worker {i}: {e}"))?;
            handles.push(h);
        }
        drop(ready_tx);
        let mut pool = Pool {
            tx: Mutex::new(Some(tx)),
            handles: Mutex::new(handles),
            metrics,
            stateful: false,
            lossless: true,
        };
        for _ in 0..workers {
            match ready_rx.recv() {
                Ok(Ok((stateful, lossless))) => {
                    pool.stateful |= stateful;
                    pool.lossless &= lossless;
                }
                Ok(Err(e)) => {
                    pool.shutdown();
                    return Err(e);
                }
                Err(_) => {
                    pool.shutdown();
                    return Err("a worker exited while building its policy".into());
                }
            }
        }
        Ok(pool)
    }

    /// Do the workers' policies keep episode state (see [`Backend::has_episode_state`])?
    pub fn stateful(&self) -> bool {
        self.stateful
    }

    /// Are the workers' policies lossless (see [`Backend::is_lossless`])?
    pub fn lossless(&self) -> bool {
        self.lossless
    }

    /// Queues a job, or refuses at once.
    pub fn submit(&self, job: Job) -> Result<(), SubmitError> {
        let guard = self.tx.lock().unwrap_or_else(|e| e.into_inner());
        let tx = guard.as_ref().ok_or(SubmitError::Closed)?;
        self.metrics.queue_depth.fetch_add(1, Ordering::SeqCst);
        match tx.try_send(job) {
            Ok(()) => Ok(()),
            Err(e) => {
                self.metrics.queue_depth.fetch_sub(1, Ordering::SeqCst);
                Err(match e {
                    TrySendError::Full(_) => SubmitError::Full,
                    TrySendError::Disconnected(_) => SubmitError::Closed,
                })
            }
        }
    }

    /// Stops taking jobs, lets the workers finish the queued ones, and joins them.
    pub fn shutdown(&self) {
        self.tx.lock().unwrap_or_else(|e| e.into_inner()).take();
        let handles = std::mem::take(&mut *self.handles.lock().unwrap_or_else(|e| e.into_inner()));
        for h in handles {
            let _ = h.join();
        }
    }
}

impl Drop for Pool {
    fn drop(&mut self) {
        self.shutdown();
    }
}

fn worker(
    factory: BackendFactory,
    rx: Arc<Mutex<Receiver<Job>>>,
    ready: mpsc::Sender<Result<(bool, bool), String>>,
    metrics: Arc<Metrics>,
    delay: Duration,
) {
    let mut backend = match factory() {
        Ok(b) => {
            let _ = ready.send(Ok((b.has_episode_state(), b.is_lossless())));
            b
        }
        Err(e) => {
            let _ = ready.send(Err(e));
            return;
        }
    };
    drop(ready);
    loop {
        let job = {
            let rx = rx.lock().unwrap_or_else(|e| e.into_inner());
            rx.recv()
        };
        let Ok(mut job) = job else { break };
        metrics.queue_depth.fetch_sub(1, Ordering::SeqCst);
        if job.reply.is_closed() {
            metrics.expired_in_queue.fetch_add(1, Ordering::Relaxed);
            continue;
        }
        let queue_wait = job.enqueued.elapsed();
        metrics.busy_workers.fetch_add(1, Ordering::SeqCst);
        let t = Instant::now();
        if !delay.is_zero() {
            std::thread::sleep(delay);
        }
        let r = &job.req;
        let mut session = job.session.take();
        let step = match &session {
            Some(s) => r.session.step.unwrap_or(s.next_step),
            None => 0,
        };
        let result = match ImageView::new(r.height, r.width, 3, &r.pixels) {
            Err(e) => Err(ActError::Failed(e.to_string())),
            Ok(image) => {
                let obs = Observation {
                    image,
                    instruction: &r.instruction,
                    step,
                    proprio: &r.proprio,
                };
                let run = AssertUnwindSafe(|| match session.as_deref_mut() {
                    Some(s) => backend.act_in_episode(&mut s.episode, &obs),
                    None => backend.act(&obs),
                });
                match std::panic::catch_unwind(run) {
                    Ok(r) => r,
                    Err(_) => {
                        // The policy's state is unknown after a panic: build a fresh one; the
                        // session (if any) starts its episode over.
                        if let Ok(b) = factory() {
                            backend = b;
                        }
                        if let Some(s) = session.as_deref_mut() {
                            s.reset();
                        }
                        Err(ActError::Failed(
                            "the policy panicked (worker restarted its policy)".into(),
                        ))
                    }
                }
            }
        };
        if let (Some(s), Ok(_)) = (session.as_deref_mut(), &result) {
            s.next_step = step + 1;
            s.actions += 1;
        }
        // The session's next request may run from here on.
        drop(session);
        let policy_time = t.elapsed();
        metrics.busy_workers.fetch_sub(1, Ordering::SeqCst);
        let _ = job.reply.send(JobDone {
            result,
            step,
            queue_wait,
            policy_time,
        });
    }
}
