//! Sessions (issue 46): a stateful config (KERV, the HeiSD hybrid drafter) keeps each
//! session's episode apart. Two episodes served interleaved — alternating, and from two
//! clients at once over two workers — give exactly (bitwise) the actions each gives served
//! alone, which are the in-process policy's for the same episode; mixing the two episodes in
//! one policy does change actions (so the comparison can fail). Without a session a stateful
//! config answers 400 saying how to send one; sessions reset, end, are bounded and expire.

use std::path::PathBuf;
use std::time::Duration;

use wasd_server::client::{Client, Response};
use wasd_server::codec::{decode_answer, encode_request_with_proprio, with_session};
use wasd_server::{app_for_config, Running, ServerConfig};
use wasd_spec_loop::{ImageView, Observation};

const T: Duration = Duration::from_secs(120);

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn config(name: &str) -> wasd_adapters::PolicyConfig {
    wasd_adapters::PolicyConfig::load(&root().join("configs").join(name)).unwrap()
}

/// A recorded frame (fixtures/observations/<suite>).
#[derive(Clone)]
struct Frame {
    h: usize,
    w: usize,
    pixels: Vec<u8>,
    instruction: String,
    proprio: Vec<f32>,
}

fn read_png(path: &std::path::Path) -> (usize, usize, Vec<u8>) {
    let mut dec = png::Decoder::new(std::fs::File::open(path).unwrap());
    dec.set_transformations(png::Transformations::EXPAND);
    let mut r = dec.read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size()];
    let info = r.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb);
    buf.truncate(info.width as usize * info.height as usize * 3);
    (info.height as usize, info.width as usize, buf)
}

/// The recorded frames of the suite's `task`-th task (three per task, in step order).
fn task_frames(suite: &str, task: usize) -> Vec<Frame> {
    let dir = root().join("fixtures/observations").join(suite);
    let set: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("observations.json")).unwrap())
            .unwrap();
    let obs = set["observations"].as_array().unwrap();
    let mut instructions: Vec<&str> = obs
        .iter()
        .map(|o| o["instruction"].as_str().unwrap())
        .collect();
    instructions.dedup();
    let want = instructions[task];
    obs.iter()
        .filter(|o| o["instruction"] == want)
        .map(|o| {
            let (h, w, pixels) = read_png(&dir.join(o["image"].as_str().unwrap()));
            Frame {
                h,
                w,
                pixels,
                instruction: want.to_string(),
                proprio: serde_json::from_value(o["proprio"].clone()).unwrap(),
            }
        })
        .collect()
}

/// An episode of `n` steps cycling over a task's frames.
fn episode(suite: &str, task: usize, n: usize) -> Vec<Frame> {
    let f = task_frames(suite, task);
    (0..n).map(|i| f[i % f.len()].clone()).collect()
}

fn request(f: &Frame, session: Option<&str>, step: Option<usize>, reset: bool) -> String {
    let b =
        encode_request_with_proprio(f.h, f.w, &f.pixels, &f.instruction, None, &f.proprio, false);
    match session {
        Some(s) => with_session(&b, s, step, reset),
        None => b,
    }
}

fn post(addr: std::net::SocketAddr, path: &str, body: &str) -> Response {
    Client::new(addr, T).post(path, body.as_bytes()).unwrap()
}

fn act(addr: std::net::SocketAddr, body: &str) -> Vec<f64> {
    let r = post(addr, "/act", body);
    assert_eq!(r.status, 200, "{}", r.text());
    decode_answer(&r.body).unwrap()
}

/// Serves one episode alone in `session`, step by step.
fn serve_alone(addr: std::net::SocketAddr, session: &str, ep: &[Frame]) -> Vec<Vec<f64>> {
    ep.iter()
        .enumerate()
        .map(|(i, f)| act(addr, &request(f, Some(session), None, i == 0)))
        .collect()
}

/// The in-process policy on one episode (fresh episode, steps 0..).
fn in_process(p: &mut wasd_adapters::DynPolicy, ep: &[Frame]) -> Vec<Vec<f64>> {
    p.reset_episode();
    ep.iter()
        .enumerate()
        .map(|(step, f)| {
            p.act(&Observation {
                image: ImageView::new(f.h, f.w, 3, &f.pixels).unwrap(),
                instruction: &f.instruction,
                step,
                proprio: &f.proprio,
            })
            .unwrap()
            .action
        })
        .collect()
}

/// The two episodes through one policy, alternating, without moving episode state: what a
/// server without sessions did.
fn mixed_in_process(
    p: &mut wasd_adapters::DynPolicy,
    a: &[Frame],
    b: &[Frame],
) -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
    p.reset_episode();
    let mut out = (Vec::new(), Vec::new());
    for (step, (fa, fb)) in a.iter().zip(b).enumerate() {
        for (f, o) in [(fa, &mut out.0), (fb, &mut out.1)] {
            o.push(
                p.act(&Observation {
                    image: ImageView::new(f.h, f.w, 3, &f.pixels).unwrap(),
                    instruction: &f.instruction,
                    step,
                    proprio: &f.proprio,
                })
                .unwrap()
                .action,
            );
        }
    }
    out
}

/// The whole comparison for one stateful config.
fn interleaved_sessions_match_alone(cfg_name: &str, suite: &str, steps: usize) {
    let cfg = config(cfg_name);
    let (a, b) = (episode(suite, 0, steps), episode(suite, 1, steps));
    let mut p = cfg.build().unwrap();
    assert!(p.has_episode_state(), "{cfg_name} should be stateful");
    let (ref_a, ref_b) = (in_process(&mut p, &a), in_process(&mut p, &b));
    let (mix_a, mix_b) = mixed_in_process(&mut p, &a, &b);
    assert!(
        mix_a != ref_a || mix_b != ref_b,
        "{cfg_name}: mixing the episodes in one policy changed no action; the test would not \
         notice a server that mixes them"
    );
    drop(p);

    let s = ServerConfig {
        workers: 2,
        ..ServerConfig::default()
    };
    let r = Running::spawn(app_for_config(&cfg, s).unwrap()).unwrap();
    // Alone, one after the other.
    assert_eq!(
        serve_alone(r.addr, "alone-a", &a),
        ref_a,
        "{cfg_name}: A alone"
    );
    assert_eq!(
        serve_alone(r.addr, "alone-b", &b),
        ref_b,
        "{cfg_name}: B alone"
    );
    // Strictly alternating A, B, A, B, ... (explicit steps on B, the session's count on A).
    let (mut got_a, mut got_b) = (Vec::new(), Vec::new());
    for (i, (fa, fb)) in a.iter().zip(&b).enumerate() {
        got_a.push(act(r.addr, &request(fa, Some("alt-a"), None, i == 0)));
        got_b.push(act(r.addr, &request(fb, Some("alt-b"), Some(i), false)));
    }
    assert_eq!(got_a, ref_a, "{cfg_name}: A alternating with B");
    assert_eq!(got_b, ref_b, "{cfg_name}: B alternating with A");
    // Two clients at once, over two workers.
    let (con_a, con_b) = std::thread::scope(|sc| {
        let ha = sc.spawn(|| serve_alone(r.addr, "con-a", &a));
        let hb = sc.spawn(|| serve_alone(r.addr, "con-b", &b));
        (ha.join().unwrap(), hb.join().unwrap())
    });
    assert_eq!(con_a, ref_a, "{cfg_name}: A concurrent with B");
    assert_eq!(con_b, ref_b, "{cfg_name}: B concurrent with A");
    // A stateful config without a session: 400 saying how to send one.
    let resp = post(r.addr, "/act", &request(&a[0], None, None, false));
    assert_eq!(resp.status, 400, "{}", resp.text());
    let e = resp.json().unwrap()["error"].as_str().unwrap().to_string();
    assert!(e.contains("\"session\""), "{e}");
    assert_eq!(r.app.metrics().errors_of("session_required"), 1);
    assert_eq!(r.app.metrics().errors_of("policy"), 0);
    r.stop().unwrap();
}

#[test]
fn kerv_sessions_interleaved_give_the_actions_served_alone() {
    // KERV: Kalman fills after a cooldown of 4 steps over the last 10 actions, and a
    // kinematic threshold that moves every step.
    interleaved_sessions_match_alone("libero-object-wa-kerv.toml", "libero_object", 10);
}

#[test]
fn prefill_reuse_sessions_interleaved_give_the_actions_served_alone() {
    // Every step reuses the previous step's rows of the patches that did not change, of its own
    // session, never the other session's.
    interleaved_sessions_match_alone("libero-object-ar-reuse.toml", "libero_object", 9);
}

#[test]
fn prefill_draft_sessions_interleaved_give_the_actions_served_alone() {
    // Every step drafts from the previous action of its own session, never the other session's
    // (a 10-bin tolerance, so that drafting from the wrong action would change actions).
    interleaved_sessions_match_alone(
        "libero-object-ar-prefill-draft-rho10.toml",
        "libero_object",
        9,
    );
}

#[test]
fn heisd_hybrid_sessions_interleaved_give_the_actions_served_alone() {
    // The hybrid drafter needs a full 15-point window before the fused metric decides.
    interleaved_sessions_match_alone("libero-spatial-wa-heisd-hybrid.toml", "libero_spatial", 18);
}

/// The tiny KERV config: quick checks of the session mechanics.
fn tiny_server(s: ServerConfig) -> Running {
    Running::spawn(app_for_config(&config("tiny-kerv-tree.toml"), s).unwrap()).unwrap()
}

fn tiny_frames(n: usize) -> Vec<Frame> {
    let dir = root().join("fixtures/observations/tiny");
    (0..n)
        .map(|i| {
            let (h, w, pixels) = read_png(&dir.join(format!("obs_{:02}.png", i % 8)));
            Frame {
                h,
                w,
                pixels,
                instruction: "pick up the alphabet soup and place it in the basket".into(),
                proprio: Vec::new(),
            }
        })
        .collect()
}

#[test]
fn sessions_reset_end_and_report_their_step() {
    let r = tiny_server(ServerConfig::default());
    let ep = tiny_frames(6);
    let first = serve_alone(r.addr, "s", &ep);
    // Continuing the episode, then resetting it: the replay gives the first actions again.
    let resp = post(r.addr, "/act", &request(&ep[0], Some("s"), None, false));
    assert_eq!(resp.header("x-wasd-step"), Some("6"));
    let reset = post(r.addr, "/session/reset", r#"{"session": "s"}"#);
    assert_eq!(reset.status, 200, "{}", reset.text());
    let again: Vec<Vec<f64>> = ep
        .iter()
        .map(|f| act(r.addr, &request(f, Some("s"), None, false)))
        .collect();
    assert_eq!(again, first);
    // "reset": true on a request does the same.
    assert_eq!(
        act(r.addr, &request(&ep[0], Some("s"), None, true)),
        first[0]
    );
    // Ending forgets the session; the id opens a fresh episode afterwards.
    let end = post(r.addr, "/session/end", r#"{"session": "s"}"#);
    assert_eq!(end.json().unwrap()["ended"], true);
    let resp = post(r.addr, "/act", &request(&ep[0], Some("s"), None, false));
    assert_eq!(resp.header("x-wasd-session-opened"), Some("1"));
    assert_eq!(resp.header("x-wasd-step"), Some("0"));
    assert_eq!(decode_answer(&resp.body).unwrap(), first[0]);
    // Malformed session requests.
    for (path, body) in [
        ("/session/reset", "{}"),
        ("/session/end", r#"{"session": "a b"}"#),
        (
            "/act",
            &request(&ep[0], Some("s"), None, false).replace("\"session\":\"s\"", "\"session\":7"),
        ),
    ] {
        let resp = post(r.addr, path, body);
        assert_eq!(resp.status, 400, "{path} {body:.60}: {}", resp.text());
    }
    let m = r.app.metrics().render();
    assert!(m.contains("wasd_sessions_open 1"), "{m}");
    assert!(m.contains("wasd_sessions_ended_total 1"), "{m}");
    r.stop().unwrap();
}

#[test]
fn sessions_are_bounded_and_idle_ones_expire() {
    let r = tiny_server(ServerConfig {
        max_sessions: 2,
        session_idle_s: 1,
        ..ServerConfig::default()
    });
    let f = &tiny_frames(1)[0];
    for s in ["a", "b"] {
        act(r.addr, &request(f, Some(s), None, false));
    }
    let full = post(r.addr, "/act", &request(f, Some("c"), None, false));
    assert_eq!(full.status, 503, "{}", full.text());
    assert!(full.header("retry-after").is_some());
    assert!(full.text().contains("too many sessions"), "{}", full.text());
    // An open session keeps being served at capacity.
    let resp = post(r.addr, "/act", &request(f, Some("a"), None, false));
    assert_eq!(resp.status, 200);
    assert_eq!(resp.header("x-wasd-step"), Some("1"));
    // Both expire without any request (the server sweeps idle sessions every second here).
    let t = std::time::Instant::now();
    while r.app.sessions().open() > 0 {
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "idle sessions never expired"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(
        t.elapsed() >= Duration::from_millis(500),
        "{:?}",
        t.elapsed()
    );
    // `c` opens, `a` starts over.
    let resp = post(r.addr, "/act", &request(f, Some("c"), None, false));
    assert_eq!(resp.status, 200, "{}", resp.text());
    let resp = post(r.addr, "/act", &request(f, Some("a"), None, false));
    assert_eq!(resp.header("x-wasd-session-opened"), Some("1"));
    assert_eq!(resp.header("x-wasd-step"), Some("0"));
    let m = r.app.metrics().render();
    assert!(m.contains("wasd_sessions_expired_total 2"), "{m}");
    assert_eq!(r.app.metrics().errors_of("sessions_full"), 1);
    r.stop().unwrap();
}

#[test]
fn stateless_configs_need_no_session() {
    // HeiSD without the hybrid drafter (retrieval + sequence-wise verification) keeps no
    // episode state: OpenVLA clients without sessions are served as before.
    let cfg = config("libero-object-wa-heisd.toml");
    assert!(!cfg.build().unwrap().has_episode_state());
    let r = Running::spawn(app_for_config(&cfg, ServerConfig::default()).unwrap()).unwrap();
    let f = &task_frames("libero_object", 0)[0];
    let plain = act(r.addr, &request(f, None, None, false));
    assert_eq!(act(r.addr, &request(f, Some("any"), None, false)), plain);
    let h = Client::new(r.addr, T)
        .get("/health")
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(h["stateful"], false);
    assert_eq!(h["lossless"], false, "HeiSD's acceptance is relaxed");
    r.stop().unwrap();
}
