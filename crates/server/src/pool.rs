//! The worker pool: `N` threads, each with its own policy (its own ONNX Runtime sessions),
//! behind a bounded queue. A full queue refuses at once (the caller answers 503).

use std::panic::AssertUnwindSafe;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;
use wasd_spec_loop::{ActionOutput, ImageView, Observation};

use crate::codec::ActRequest;
use crate::metrics::Metrics;

/// What a worker runs: one policy, used by one thread at a time.
pub trait Backend: Send {
    /// Decodes one action.
    fn act(&mut self, obs: &Observation<'_>) -> Result<ActionOutput, String>;
}

impl Backend for wasd_adapters::DynPolicy {
    fn act(&mut self, obs: &Observation<'_>) -> Result<ActionOutput, String> {
        wasd_adapters::DynPolicy::act(self, obs).map_err(|e| e.to_string())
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
}

/// A worker's answer.
pub struct JobDone {
    /// The action, or the policy's error.
    pub result: Result<ActionOutput, String>,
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
        let (ready_tx, ready_rx) = mpsc::channel::<Result<(), String>>();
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
        let pool = Pool {
            tx: Mutex::new(Some(tx)),
            handles: Mutex::new(handles),
            metrics,
        };
        for _ in 0..workers {
            match ready_rx.recv() {
                Ok(Ok(())) => {}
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
    ready: mpsc::Sender<Result<(), String>>,
    metrics: Arc<Metrics>,
    delay: Duration,
) {
    let mut backend = match factory() {
        Ok(b) => {
            let _ = ready.send(Ok(()));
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
        let Ok(job) = job else { break };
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
        let result = match ImageView::new(r.height, r.width, 3, &r.pixels) {
            Err(e) => Err(e.to_string()),
            Ok(image) => {
                let obs = Observation {
                    image,
                    instruction: &r.instruction,
                    step: 0,
                    proprio: &r.proprio,
                };
                match std::panic::catch_unwind(AssertUnwindSafe(|| backend.act(&obs))) {
                    Ok(r) => r,
                    Err(_) => {
                        // The policy's state is unknown after a panic: build a fresh one.
                        if let Ok(b) = factory() {
                            backend = b;
                        }
                        Err("the policy panicked (worker restarted its policy)".into())
                    }
                }
            }
        };
        let policy_time = t.elapsed();
        metrics.busy_workers.fetch_sub(1, Ordering::SeqCst);
        let _ = job.reply.send(JobDone {
            result,
            queue_wait,
            policy_time,
        });
    }
}
