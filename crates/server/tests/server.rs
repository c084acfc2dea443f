//! The server end to end on loopback with the bundled tiny policy: answers, every kind of bad
//! request, 503 when the queue is full, 504 past the timeout, graceful shutdown.

use std::path::PathBuf;
use std::sync::atomic::Ordering::SeqCst;
use std::time::{Duration, Instant};

use wasd_server::client::{raw, Client, Response};
use wasd_server::codec::{decode_answer, encode_request};
use wasd_server::{app_for_config, Running, ServerConfig};

const T: Duration = Duration::from_secs(30);
const INSTR: &str = "pick up the alphabet soup and place it in the basket";

fn config() -> wasd_adapters::PolicyConfig {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/tiny-exact-tree.toml");
    wasd_adapters::PolicyConfig::load(&p).unwrap()
}

fn server(s: ServerConfig) -> Running {
    Running::spawn(app_for_config(&config(), s).unwrap()).unwrap()
}

fn pixels() -> Vec<u8> {
    (0..64 * 64 * 3).map(|i| (i * 7 % 251) as u8).collect()
}

fn body() -> String {
    encode_request(64, 64, &pixels(), INSTR, None, false)
}

fn post(r: &Running, path: &str, body: &[u8]) -> Response {
    Client::new(r.addr, T).post(path, body).unwrap()
}

fn error_of(resp: &Response) -> String {
    let v = resp
        .json()
        .unwrap_or_else(|_| panic!("not JSON: {}", resp.text()));
    v["error"].as_str().expect("an `error` string").to_string()
}

#[test]
fn answers_plain_encoded_and_with_stats() {
    let r = server(ServerConfig::default());
    let plain = post(&r, "/act", body().as_bytes());
    assert_eq!(plain.status, 200, "{}", plain.text());
    let v = plain.json().unwrap();
    assert_eq!(v["dtype"], "<f8");
    assert_eq!(v["shape"], serde_json::json!([7]));
    let a = decode_answer(&plain.body).unwrap();
    assert_eq!(a.len(), 7);
    for h in [
        "x-wasd-decode-us",
        "x-wasd-queue-us",
        "x-wasd-encode-us",
        "x-wasd-overhead-us",
    ] {
        assert!(plain.header(h).is_some(), "missing {h}");
    }

    let enc = post(
        &r,
        "/act",
        encode_request(64, 64, &pixels(), INSTR, None, true).as_bytes(),
    );
    assert_eq!(enc.status, 200);
    assert!(
        enc.json().unwrap().is_string(),
        "the encoded form answers a JSON string"
    );
    assert_eq!(decode_answer(&enc.body).unwrap(), a);

    let keyed = encode_request(64, 64, &pixels(), INSTR, Some("libero_object"), false);
    assert_eq!(
        decode_answer(&post(&r, "/act", keyed.as_bytes()).body).unwrap(),
        a
    );

    for path in ["/act?stats=1", "/act_with_stats"] {
        let s = post(&r, path, body().as_bytes());
        assert_eq!(s.status, 200);
        let v = s.json().unwrap();
        let action: Vec<f64> = serde_json::from_value(v["action"].clone()).unwrap();
        // (serde_json's default float parsing may be one ulp off; the binary form is exact.)
        assert!(
            action.iter().zip(&a).all(|(x, y)| (x - y).abs() < 1e-12),
            "{action:?} vs {a:?}"
        );
        assert_eq!(v["tokens"].as_array().unwrap().len(), 7);
        let st = &v["stats"];
        assert!(st["target_passes"].as_u64().unwrap() >= 1);
        assert!(st["rounds"].as_u64().is_some());
        assert!(st["accepted_per_round"].is_array());
        assert!(st["mean_accepted_length"].as_f64().unwrap() >= 1.0);
        assert!(st["time_us"]["total"].as_f64().unwrap() > 0.0);
    }

    let mut c = Client::new(r.addr, T);
    let h = c.get("/health").unwrap();
    assert_eq!(h.status, 200);
    let hv = h.json().unwrap();
    assert_eq!(hv["status"], "ok");
    assert_eq!(hv["lossless"], true, "exact tree verification is lossless");
    let m = c.get("/metrics").unwrap().text();
    for name in [
        "wasd_requests_total 5",
        "wasd_responses_ok_total 5",
        "wasd_errors_total{kind=\"bad_request\"} 0",
        "wasd_request_duration_seconds_bucket{le=\"+Inf\"} 5",
        "wasd_accepted_length_count 5",
        "wasd_target_passes_total",
        "wasd_queue_depth 0",
        "wasd_rejected_503_total 0",
        "wasd_server_overhead_seconds_count 5",
    ] {
        assert!(m.contains(name), "/metrics lacks `{name}`:\n{m}");
    }
    r.stop().unwrap();
}

#[test]
fn every_bad_request_gets_a_4xx_json_error_and_the_server_stays_up() {
    let r = server(ServerConfig {
        max_body_bytes: 64 << 10,
        ..ServerConfig::default()
    });
    let good = body();
    let b64 = {
        let v: serde_json::Value = serde_json::from_str(&good).unwrap();
        v["image"]["__numpy__"].as_str().unwrap().to_string()
    };
    let small = encode_request(2, 2, &[1; 12], "x", None, false);
    let cases: Vec<(&str, String, u16, &str)> = vec![
        (
            "malformed JSON",
            "{\"image\": ".into(),
            400,
            "not valid JSON",
        ),
        ("not an object", "[1, 2, 3]".into(), 400, "JSON object"),
        ("empty body", String::new(), 400, "not valid JSON"),
        (
            "missing image",
            r#"{"instruction": "x"}"#.into(),
            400,
            "missing `image`",
        ),
        (
            "missing instruction",
            small.replace("\"instruction\":\"x\"", "\"other\":1"),
            400,
            "instruction",
        ),
        ("wrong dtype", good.replace("|u1", "<f4"), 400, "dtype"),
        ("float64 image", good.replace("|u1", "<f8"), 400, "dtype"),
        (
            "wrong shape (2-D)",
            good.replace("[64,64,3]", "[64,192]"),
            400,
            "shape",
        ),
        (
            "wrong shape (RGBA)",
            good.replace("[64,64,3]", "[64,48,4]"),
            400,
            "shape",
        ),
        (
            "zero side",
            good.replace("[64,64,3]", "[0,64,3]"),
            400,
            "shape",
        ),
        (
            "base64 error",
            good.replace(&b64[..8], "!!!!****"),
            400,
            "base64",
        ),
        (
            "byte length mismatch",
            good.replace("[64,64,3]", "[64,63,3]"),
            400,
            "needs",
        ),
        (
            "unknown unnorm_key",
            encode_request(64, 64, &pixels(), INSTR, Some("bridge_orig"), false),
            400,
            "libero_object",
        ),
        (
            "encoded with another key",
            format!(
                "{{\"encoded\": {}, \"x\": 1}}",
                serde_json::to_string(&good).unwrap()
            ),
            400,
            "only key",
        ),
        (
            "encoded not a string",
            r#"{"encoded": {"image": 1}}"#.into(),
            400,
            "string",
        ),
        (
            "encoded malformed",
            r#"{"encoded": "{nope"}"#.into(),
            400,
            "not valid JSON",
        ),
    ];
    for (name, body, status, needle) in &cases {
        let resp = post(&r, "/act", body.as_bytes());
        assert_eq!(resp.status, *status, "{name}: {}", resp.text());
        let e = error_of(&resp);
        assert!(e.contains(needle), "{name}: error `{e}` lacks `{needle}`");
    }
    // Oversized body (2x the 64 KiB limit; read and dropped, then 413).
    let big = encode_request(128, 128, &vec![0; 128 * 128 * 3], INSTR, None, false);
    assert!(big.len() > 64 << 10);
    let resp = post(&r, "/act", big.as_bytes());
    assert_eq!(resp.status, 413);
    assert!(error_of(&resp).contains("exceeds the limit"));
    // Declared far larger than the limit: refused from the header alone.
    let head = format!(
        "POST /act HTTP/1.1\r\nHost: x\r\nContent-Length: {}\r\n\r\n{{",
        1u64 << 30
    );
    let resp = raw(r.addr, head.as_bytes(), T).unwrap();
    assert_eq!(resp.status, 413);
    // Unknown route: JSON 404.
    let resp = post(&r, "/nope", b"{}");
    assert_eq!(resp.status, 404);
    error_of(&resp);
    // Garbage that is not HTTP does not take the server down.
    let _ = raw(
        r.addr,
        b"\x00\x01\x02 garbage\r\n\r\n",
        Duration::from_secs(2),
    );
    // Still serving, and the errors are counted by kind.
    assert_eq!(post(&r, "/act", good.as_bytes()).status, 200);
    let m = r.app.metrics();
    assert_eq!(m.errors_of("bad_request"), cases.len() as u64 - 1);
    assert_eq!(m.errors_of("unknown_unnorm_key"), 1);
    assert_eq!(m.errors_of("too_large"), 2);
    assert_eq!(m.errors_of("not_found"), 1);
    r.stop().unwrap();
}

#[test]
fn a_full_queue_answers_503_at_once() {
    let r = server(ServerConfig {
        workers: 1,
        queue: 1,
        simulate_delay_ms: 600,
        ..ServerConfig::default()
    });
    let b = body();
    let results: Vec<(u16, Duration)> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..5)
            .map(|i| {
                let (addr, b) = (r.addr, b.clone());
                s.spawn(move || {
                    std::thread::sleep(Duration::from_millis(i * 30));
                    let t = Instant::now();
                    let resp = Client::new(addr, T).post("/act", b.as_bytes()).unwrap();
                    if resp.status == 503 {
                        assert!(error_of(&resp).contains("busy"));
                    }
                    (resp.status, t.elapsed())
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let ok = results.iter().filter(|(s, _)| *s == 200).count();
    let busy: Vec<_> = results.iter().filter(|(s, _)| *s == 503).collect();
    assert_eq!(ok + busy.len(), 5, "{results:?}");
    assert!((1..=2).contains(&ok), "{results:?}");
    assert!(busy.len() >= 3, "{results:?}");
    for (_, d) in &busy {
        assert!(*d < Duration::from_millis(400), "503 must not wait: {d:?}");
    }
    let m = r.app.metrics();
    assert_eq!(m.errors_of("queue_full"), busy.len() as u64);
    assert!(m
        .render()
        .contains(&format!("wasd_rejected_503_total {}", busy.len())));
    r.stop().unwrap();
}

#[test]
fn a_slow_request_times_out_with_504() {
    let r = server(ServerConfig {
        timeout_ms: 200,
        simulate_delay_ms: 800,
        ..ServerConfig::default()
    });
    let t = Instant::now();
    let resp = post(&r, "/act", body().as_bytes());
    assert_eq!(resp.status, 504, "{}", resp.text());
    assert!(error_of(&resp).contains("timeout"));
    assert!(
        t.elapsed() < Duration::from_millis(700),
        "{:?}",
        t.elapsed()
    );
    assert_eq!(r.app.metrics().errors_of("timeout"), 1);
    r.stop().unwrap();
}

#[test]
fn graceful_shutdown_finishes_in_flight_requests() {
    let r = server(ServerConfig {
        workers: 1,
        queue: 4,
        simulate_delay_ms: 500,
        ..ServerConfig::default()
    });
    let (addr, b) = (r.addr, body());
    let inflight: Vec<_> = (0..2)
        .map(|_| {
            let b = b.clone();
            std::thread::spawn(move || Client::new(addr, T).post("/act", b.as_bytes()).unwrap())
        })
        .collect();
    // Wait until one request is running and the other queued, then shut down.
    let m = r.app.metrics();
    let t = Instant::now();
    while m.busy_workers.load(SeqCst) + m.queue_depth.load(SeqCst) < 2 {
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "the requests never arrived"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    let t = Instant::now();
    r.stop().unwrap();
    // Both were answered (one running, one queued) before stop returned.
    assert!(
        t.elapsed() >= Duration::from_millis(300),
        "{:?}",
        t.elapsed()
    );
    for h in inflight {
        let resp = h.join().unwrap();
        assert_eq!(resp.status, 200, "{}", resp.text());
        assert_eq!(decode_answer(&resp.body).unwrap().len(), 7);
    }
    assert!(
        Client::new(addr, Duration::from_secs(2))
            .get("/health")
            .is_err(),
        "no longer accepting"
    );
}
