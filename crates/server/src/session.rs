//! Sessions: one robot episode per session id, kept by the server between requests.
//!
//! A session holds its episode's state (the policy's [`Episode`]: KERV's action history and
//! cadence, the HeiSD hybrid drafter's trajectory window) and its next step. A request naming
//! a session locks it (FIFO: the session's requests run one at a time, in arrival order) and
//! carries the lock to whichever worker runs it; the worker moves the episode into its policy
//! for that one action and back out, so workers are interchangeable and sessions never see
//! one another's state. The lock is released when the worker is done (or drops the job), even
//! when the client has stopped waiting.
//!
//! Sessions are bounded (`max_sessions`: opening one more is a 503) and expire after
//! `session_idle_s` without a request; an expired or ended id opens a fresh episode.

use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::{Map, Value};
use wasd_spec_loop::Episode;

use crate::codec::RequestError;
use crate::metrics::Metrics;

/// Longest accepted session id, in bytes.
pub const MAX_SESSION_ID: usize = 128;

/// Largest accepted `step` (far beyond any episode).
pub const MAX_STEP: u64 = 1 << 32;

/// The session fields of a request (a wasd extension; OpenVLA clients send none).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct SessionFields {
    /// `"session"`: the episode this request belongs to.
    pub session: Option<String>,
    /// `"step"`: the control step of this action (default: the session's next step).
    pub step: Option<usize>,
    /// `"reset": true`: start a new episode in the session with this request.
    pub reset: bool,
}

fn bad(msg: impl Into<String>) -> RequestError {
    RequestError::Format(msg.into())
}

/// Checks a session id: 1 to [`MAX_SESSION_ID`] bytes of ASCII letters, digits, `-_.:`.
pub fn check_session_id(id: &str) -> Result<(), RequestError> {
    let ok = !id.is_empty()
        && id.len() <= MAX_SESSION_ID
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"-_.:".contains(&b));
    if ok {
        Ok(())
    } else {
        Err(bad(format!(
            "`session` must be 1 to {MAX_SESSION_ID} ASCII letters, digits or `-_.:`"
        )))
    }
}

/// Reads `session`, `step` and `reset` from a request object.
pub fn decode_session_fields(obj: &Map<String, Value>) -> Result<SessionFields, RequestError> {
    let session = match obj.get("session") {
        None | Some(Value::Null) => None,
        Some(Value::String(s)) => {
            check_session_id(s)?;
            Some(s.clone())
        }
        Some(_) => return Err(bad("`session` must be a string")),
    };
    let step = match obj.get("step") {
        None | Some(Value::Null) => None,
        Some(v) => Some(
            v.as_u64()
                .filter(|&s| s <= MAX_STEP)
                .and_then(|s| usize::try_from(s).ok())
                .ok_or_else(|| bad(format!("`step` must be an integer in 0..={MAX_STEP}")))?,
        ),
    };
    let reset = match obj.get("reset") {
        None | Some(Value::Null) => false,
        Some(Value::Bool(b)) => *b,
        Some(_) => return Err(bad("`reset` must be true or false")),
    };
    if session.is_none() && (step.is_some() || reset) {
        return Err(bad("`step` and `reset` need a `session`"));
    }
    Ok(SessionFields {
        session,
        step,
        reset,
    })
}

/// One session's episode.
#[derive(Debug, Default)]
pub struct SessionState {
    /// The episode's state; `None` until a worker starts it (or after a reset).
    pub episode: Option<Episode>,
    /// The step of the session's next action, unless the request names one.
    pub next_step: usize,
    /// Actions decoded in this episode.
    pub actions: u64,
}

impl SessionState {
    /// Starts a new episode.
    pub fn reset(&mut self) {
        self.episode = None;
        self.next_step = 0;
        self.actions = 0;
    }
}

/// A session, locked by the request that runs in it.
pub type SessionLock = Arc<tokio::sync::Mutex<SessionState>>;

/// A locked session, carried by its job to the worker.
pub type SessionGuard = tokio::sync::OwnedMutexGuard<SessionState>;

struct Entry {
    state: SessionLock,
    last_used: Instant,
}

/// Why a session could not be opened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SessionError {
    /// Every slot is taken by a live session.
    #[error(
        "too many sessions: {max} are open (max_sessions); end finished ones \
         (POST /session/end) or retry after idle ones expire"
    )]
    Full {
        /// The bound.
        max: usize,
    },
}

/// The open sessions.
pub struct Sessions {
    map: Mutex<HashMap<String, Entry>>,
    max: usize,
    idle: Duration,
    metrics: Arc<Metrics>,
}

impl Sessions {
    /// At most `max` sessions, each expiring `idle` after its last request.
    pub fn new(max: usize, idle: Duration, metrics: Arc<Metrics>) -> Self {
        Sessions {
            map: Mutex::new(HashMap::new()),
            max,
            idle,
            metrics,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, Entry>> {
        self.map.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Removes sessions idle past the timeout that no request holds; returns how many.
    fn purge(&self, map: &mut HashMap<String, Entry>, now: Instant) -> usize {
        let before = map.len();
        map.retain(|_, e| {
            Arc::strong_count(&e.state) > 1 || now.duration_since(e.last_used) <= self.idle
        });
        let n = before - map.len();
        if n > 0 {
            self.metrics
                .sessions_expired
                .fetch_add(n as u64, Ordering::Relaxed);
            self.metrics
                .sessions_open
                .store(map.len() as u64, Ordering::Relaxed);
        }
        n
    }

    /// The session `id`, opened when absent (`true` then). Expired sessions are dropped first.
    pub fn get_or_open(&self, id: &str) -> Result<(SessionLock, bool), SessionError> {
        let now = Instant::now();
        let mut map = self.lock();
        self.purge(&mut map, now);
        if let Some(e) = map.get_mut(id) {
            e.last_used = now;
            return Ok((e.state.clone(), false));
        }
        if map.len() >= self.max {
            return Err(SessionError::Full { max: self.max });
        }
        let state = SessionLock::default();
        map.insert(
            id.to_string(),
            Entry {
                state: state.clone(),
                last_used: now,
            },
        );
        self.metrics.sessions_opened.fetch_add(1, Ordering::Relaxed);
        self.metrics
            .sessions_open
            .store(map.len() as u64, Ordering::Relaxed);
        Ok((state, true))
    }

    /// The session `id` if it is open (expired ones are dropped first).
    pub fn get(&self, id: &str) -> Option<SessionLock> {
        let now = Instant::now();
        let mut map = self.lock();
        self.purge(&mut map, now);
        map.get_mut(id).map(|e| {
            e.last_used = now;
            e.state.clone()
        })
    }

    /// Ends the session `id`; `false` when none was open. A request still running in it
    /// finishes; the next request naming the id opens a fresh episode.
    pub fn end(&self, id: &str) -> bool {
        let mut map = self.lock();
        let found = map.remove(id).is_some();
        if found {
            self.metrics.sessions_ended.fetch_add(1, Ordering::Relaxed);
            self.metrics
                .sessions_open
                .store(map.len() as u64, Ordering::Relaxed);
        }
        found
    }

    /// Drops the sessions idle past the timeout now (also done on every lookup).
    pub fn expire_idle(&self) -> usize {
        let mut map = self.lock();
        self.purge(&mut map, Instant::now())
    }

    /// Sessions open now.
    pub fn open(&self) -> usize {
        self.lock().len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn fields(v: Value) -> Result<SessionFields, RequestError> {
        decode_session_fields(v.as_object().unwrap())
    }

    #[test]
    fn session_fields_are_checked() {
        assert_eq!(fields(json!({})).unwrap(), SessionFields::default());
        let f = fields(json!({"session": "robot-1", "step": 3, "reset": true})).unwrap();
        assert_eq!(f.session.as_deref(), Some("robot-1"));
        assert_eq!((f.step, f.reset), (Some(3), true));
        for bad in [
            json!({"session": ""}),
            json!({"session": "a b"}),
            json!({"session": "x".repeat(MAX_SESSION_ID + 1)}),
            json!({"session": 5}),
            json!({"session": "a", "step": -1}),
            json!({"session": "a", "step": 1.5}),
            json!({"session": "a", "step": MAX_STEP + 1}),
            json!({"session": "a", "reset": "yes"}),
            json!({"step": 1}),
            json!({"reset": true}),
        ] {
            assert!(fields(bad.clone()).is_err(), "{bad}");
        }
    }

    #[test]
    fn sessions_are_bounded_and_expire() {
        let m = Arc::new(Metrics::new(1, 1));
        let s = Sessions::new(2, Duration::from_millis(50), m.clone());
        assert!(s.get_or_open("a").unwrap().1);
        assert!(!s.get_or_open("a").unwrap().1);
        let (held, _) = s.get_or_open("b").unwrap();
        assert_eq!(
            s.get_or_open("c").unwrap_err(),
            SessionError::Full { max: 2 }
        );
        std::thread::sleep(Duration::from_millis(80));
        // `a` expired; `b` is held by a request and stays.
        assert!(s.get_or_open("c").unwrap().1);
        assert_eq!(s.open(), 2);
        assert!(s.get("a").is_none());
        assert!(s.get("b").is_some());
        drop(held);
        assert!(s.end("b"));
        assert!(!s.end("b"));
        assert_eq!(m.sessions_expired.load(Ordering::Relaxed), 1);
        assert_eq!(m.sessions_ended.load(Ordering::Relaxed), 1);
        assert_eq!(m.sessions_open.load(Ordering::Relaxed), 1);
    }
}
