//! Validation at the edge (issue 46): instructions too long for the model's positions (1 MB and
//! 100 KB included), empty instructions, tiny or elongated images each get their 4xx before
//! any work that grows with them, and the server keeps answering; the in-process policy gives
//! the same typed error instead of aborting; every 503 carries `Retry-After`.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use wasd_server::client::{Client, Response};
use wasd_server::codec::encode_request;
use wasd_server::{app_for_config, Running, ServerConfig};
use wasd_spec_loop::{ImageView, Observation};

const T: Duration = Duration::from_secs(30);
const INSTR: &str = "pick up the alphabet soup and place it in the basket";
/// A loose bound on what refusing a request may take (debug build, shared 2-core machine):
/// no speed claim, only "it does not tokenize megabytes or build a gigabyte bias".
const REFUSAL_BOUND: Duration = Duration::from_secs(2);

/// A loose bound on the memory refusing them may take (the unchecked 100 KB prompt took
/// ~2.3 GB for its attention bias; the 1 MB one aborted the process).
const REFUSAL_MEMORY: u64 = 256 << 20;

/// This process's peak resident set (Linux `VmHWM`), in bytes; `None` elsewhere.
fn peak_rss() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let kb = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    kb.split_whitespace()
        .nth(1)?
        .parse::<u64>()
        .ok()
        .map(|k| k * 1024)
}

fn config() -> wasd_adapters::PolicyConfig {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/tiny-exact-tree.toml");
    wasd_adapters::PolicyConfig::load(&p).unwrap()
}

fn pixels(h: usize, w: usize) -> Vec<u8> {
    (0..h * w * 3).map(|i| (i * 7 % 251) as u8).collect()
}

fn body(instruction: &str) -> String {
    encode_request(64, 64, &pixels(64, 64), instruction, None, false)
}

fn post(r: &Running, body: &str) -> Response {
    Client::new(r.addr, T)
        .post("/act", body.as_bytes())
        .unwrap()
}

fn error_of(resp: &Response) -> String {
    let v = resp
        .json()
        .unwrap_or_else(|_| panic!("not JSON: {}", resp.text()));
    v["error"].as_str().expect("an `error` string").to_string()
}

/// `n` bytes of words.
fn long_instruction(n: usize) -> String {
    "pick up the soup ".repeat(n / 17 + 1)[..n].to_string()
}

#[test]
fn too_long_instructions_are_413_with_the_limit_and_cost_little() {
    let r = Running::spawn(app_for_config(&config(), ServerConfig::default()).unwrap()).unwrap();
    let before = peak_rss();
    let cases = [
        ("1 MB", long_instruction(1 << 20), "max_instruction_bytes"),
        (
            "100 KB",
            long_instruction(100 << 10),
            "max_instruction_bytes",
        ),
        ("10 KB", long_instruction(10 << 10), "256 positions"),
        ("2 KB", long_instruction(2 << 10), "256 positions"),
        ("1 KB", long_instruction(1 << 10), "text tokens"),
    ];
    for (name, instr, needle) in &cases {
        let t = Instant::now();
        let resp = post(&r, &body(instr));
        let took = t.elapsed();
        assert_eq!(resp.status, 413, "{name}: {}", resp.text());
        let e = error_of(&resp);
        assert!(e.contains(needle), "{name}: `{e}` lacks `{needle}`");
        assert!(took < REFUSAL_BOUND, "{name}: refusing took {took:?}");
    }
    // The peak only grows (other tests of this binary count too): a loose upper bound.
    if let (Some(a), Some(b)) = (before, peak_rss()) {
        assert!(
            b - a < REFUSAL_MEMORY,
            "peak RSS grew by {} MiB",
            (b - a) >> 20
        );
    }
    // Still serving, and the refusals are counted.
    assert_eq!(post(&r, &body(INSTR)).status, 200);
    let m = r.app.metrics();
    assert_eq!(m.errors_of("instruction_too_long"), cases.len() as u64);
    assert_eq!(m.errors_of("policy"), 0);
    r.stop().unwrap();
}

#[test]
fn a_bigger_byte_cap_still_refuses_through_the_models_positions() {
    // With the server's own cap out of the way, the model's bound (bytes, then tokens) refuses.
    let r = Running::spawn(
        app_for_config(
            &config(),
            ServerConfig {
                max_instruction_bytes: 4 << 20,
                ..ServerConfig::default()
            },
        )
        .unwrap(),
    )
    .unwrap();
    let before = peak_rss();
    for n in [1 << 20, 100 << 10] {
        let t = Instant::now();
        let resp = post(&r, &body(&long_instruction(n)));
        assert_eq!(resp.status, 413, "{}", resp.text());
        assert!(error_of(&resp).contains("256 positions"));
        assert!(t.elapsed() < REFUSAL_BOUND, "{n} bytes: {:?}", t.elapsed());
    }
    if let (Some(a), Some(b)) = (before, peak_rss()) {
        assert!(
            b - a < REFUSAL_MEMORY,
            "peak RSS grew by {} MiB",
            (b - a) >> 20
        );
    }
    assert_eq!(post(&r, &body(INSTR)).status, 200);
    r.stop().unwrap();
}

#[test]
fn empty_instructions_and_bad_images_are_400() {
    let r = Running::spawn(app_for_config(&config(), ServerConfig::default()).unwrap()).unwrap();
    let img = |h: usize, w: usize| encode_request(h, w, &pixels(h, w), INSTR, None, false);
    let cases: Vec<(&str, String, &str)> = vec![
        ("empty instruction", body(""), "empty"),
        ("whitespace instruction", body(" \n\t "), "empty"),
        ("1x1 image", img(1, 1), "smaller than 16 pixels"),
        ("8x64 image", img(8, 64), "smaller than 16 pixels"),
        ("16x200 image", img(16, 200), "aspect ratio"),
        ("300x20 image", img(300, 20), "aspect ratio"),
    ];
    for (name, b, needle) in &cases {
        let resp = post(&r, b);
        assert_eq!(resp.status, 400, "{name}: {}", resp.text());
        let e = error_of(&resp);
        assert!(e.contains(needle), "{name}: `{e}` lacks `{needle}`");
    }
    // At the floor and at the ratio: accepted (resized by the model's preprocessing).
    assert_eq!(post(&r, &img(16, 16)).status, 200);
    assert_eq!(post(&r, &img(16, 128)).status, 200);
    let m = r.app.metrics();
    assert_eq!(m.errors_of("empty_instruction"), 2);
    assert_eq!(m.errors_of("bad_image"), 4);
    r.stop().unwrap();
}

#[test]
fn the_image_floor_is_configurable() {
    let s = ServerConfig {
        min_image_side: 2,
        max_aspect_ratio: 100.0,
        ..ServerConfig::default()
    };
    let r = Running::spawn(app_for_config(&config(), s).unwrap()).unwrap();
    let img = |h: usize, w: usize| encode_request(h, w, &pixels(h, w), INSTR, None, false);
    assert_eq!(post(&r, &img(1, 1)).status, 400);
    assert_eq!(post(&r, &img(2, 150)).status, 200);
    r.stop().unwrap();
}

#[test]
fn every_503_carries_retry_after() {
    let r = Running::spawn(
        app_for_config(
            &config(),
            ServerConfig {
                workers: 1,
                queue: 1,
                simulate_delay_ms: 500,
                retry_after_s: 3,
                ..ServerConfig::default()
            },
        )
        .unwrap(),
    )
    .unwrap();
    let b = body(INSTR);
    let statuses: Vec<(u16, Option<String>)> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..4)
            .map(|i| {
                let (addr, b) = (r.addr, b.clone());
                s.spawn(move || {
                    std::thread::sleep(Duration::from_millis(i * 30));
                    let resp = Client::new(addr, T).post("/act", b.as_bytes()).unwrap();
                    (resp.status, resp.header("retry-after").map(str::to_string))
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let busy: Vec<_> = statuses.iter().filter(|(s, _)| *s == 503).collect();
    assert!(!busy.is_empty(), "{statuses:?}");
    for (_, h) in &busy {
        assert_eq!(h.as_deref(), Some("3"), "{statuses:?}");
    }
    for (s, h) in &statuses {
        if *s == 200 {
            assert!(h.is_none());
        }
    }
    r.stop().unwrap();
}

#[test]
fn the_in_process_policy_gives_the_same_typed_error() {
    let mut p = config().build().unwrap();
    let px = pixels(64, 64);
    let obs = |instruction: &'static str| Observation {
        image: ImageView::new(64, 64, 3, &px).unwrap(),
        instruction,
        step: 0,
        proprio: &[],
    };
    let big: &'static str = Box::leak(long_instruction(1 << 20).into_boxed_str());
    let mid: &'static str = Box::leak(long_instruction(1 << 10).into_boxed_str());
    let before = peak_rss();
    for instr in [big, mid] {
        let t = Instant::now();
        let e = p.act(&obs(instr)).unwrap_err();
        assert!(t.elapsed() < REFUSAL_BOUND, "{:?}", t.elapsed());
        let a = wasd_adapters::instruction_error(&e)
            .unwrap_or_else(|| panic!("not an instruction error: {e}"));
        assert!(
            matches!(a, wasd_adapters::AdapterError::Instruction(_)),
            "{a}"
        );
        assert!(a.to_string().contains("256 positions"), "{a}");
    }
    if let (Some(a), Some(b)) = (before, peak_rss()) {
        assert!(
            b - a < REFUSAL_MEMORY,
            "peak RSS grew by {} MiB",
            (b - a) >> 20
        );
    }
    // The policy is still usable.
    assert_eq!(p.act(&obs(INSTR)).unwrap().tokens.len(), 7);
}
