//! `"proprio"` in `/act` requests: a target that declares a robot state (fixtures/tiny-proprio)
//! gets it from the request and answers what the library answers for the same observation; a
//! missing, wrong-length, non-numeric or non-finite state is a 400 before any queueing; a target
//! without proprio ignores a given one (the OpenVLA wire format is otherwise unchanged).

use std::path::PathBuf;
use std::time::Duration;

use wasd_server::client::{Client, Response};
use wasd_server::codec::{decode_answer, encode_request, encode_request_with_proprio};
use wasd_server::{app_for_config, Running, ServerConfig};
use wasd_spec_loop::{ImageView, Observation};

const T: Duration = Duration::from_secs(30);
const INSTR: &str = "pick up the alphabet soup and place it in the basket";
const OPEN: [f32; 2] = [0.039, -0.039];
const CLOSED: [f32; 2] = [0.0005, -0.0005];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// AR on `fixtures/tiny-proprio` (no world bias, no drafter).
fn proprio_config() -> wasd_adapters::PolicyConfig {
    let mut c = wasd_adapters::PolicyConfig::parse("[target]\ndir = \".\"").unwrap();
    c.base = root().join("fixtures/tiny-proprio");
    c
}

fn tiny_config() -> wasd_adapters::PolicyConfig {
    wasd_adapters::PolicyConfig::load(&root().join("configs/tiny-exact-tree.toml")).unwrap()
}

fn pixels() -> Vec<u8> {
    (0..64 * 64 * 3).map(|i| (i * 7 % 251) as u8).collect()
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

/// The library's action for the same observation.
fn library_action(cfg: &wasd_adapters::PolicyConfig, proprio: &[f32]) -> Vec<f64> {
    let px = pixels();
    let mut p = cfg.build().unwrap();
    p.act(&Observation {
        image: ImageView::new(64, 64, 3, &px).unwrap(),
        instruction: INSTR,
        step: 0,
        proprio,
    })
    .unwrap()
    .action
}

/// `body` with `"proprio": <json>` added (raw JSON text, so malformed values can be sent).
fn with_proprio(json: &str) -> String {
    let b = encode_request(64, 64, &pixels(), INSTR, None, false);
    format!("{},\"proprio\":{json}}}", &b[..b.len() - 1])
}

#[test]
fn a_proprio_target_takes_the_state_from_the_request() {
    let cfg = proprio_config();
    let r = Running::spawn(app_for_config(&cfg, ServerConfig::default()).unwrap()).unwrap();
    let h = Client::new(r.addr, T)
        .get("/health")
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(
        h["proprio"],
        serde_json::json!({"dim": 2, "name": "gripper_qpos"})
    );
    for (state, encoded) in [(OPEN, false), (CLOSED, false), (OPEN, true)] {
        let body = encode_request_with_proprio(64, 64, &pixels(), INSTR, None, &state, encoded);
        let resp = post(&r, &body);
        assert_eq!(resp.status, 200, "{}", resp.text());
        assert_eq!(
            decode_answer(&resp.body).unwrap(),
            library_action(&cfg, &state),
            "{state:?}"
        );
    }
    // json-numpy float64 and float32 arrays (what `json_numpy` sends for an ndarray).
    let b64 = |bytes: Vec<u8>| {
        use base64::Engine as _;
        base64::engine::general_purpose::STANDARD.encode(bytes)
    };
    let f64s = b64(OPEN
        .iter()
        .flat_map(|&x| f64::from(x).to_le_bytes())
        .collect());
    let f32s = b64(OPEN.iter().flat_map(|x| x.to_le_bytes()).collect());
    let want = library_action(&cfg, &OPEN);
    for np in [
        format!(r#"{{"__numpy__": "{f64s}", "dtype": "<f8", "shape": [2]}}"#),
        format!(r#"{{"__numpy__": "{f32s}", "dtype": "<f4", "shape": [2]}}"#),
    ] {
        let resp = post(&r, &with_proprio(&np));
        assert_eq!(resp.status, 200, "{np}: {}", resp.text());
        assert_eq!(decode_answer(&resp.body).unwrap(), want, "{np}");
    }
    r.stop().unwrap();
}

#[test]
fn a_bad_state_is_a_400_and_the_server_stays_up() {
    let r = Running::spawn(app_for_config(&proprio_config(), ServerConfig::default()).unwrap())
        .unwrap();
    let cases: Vec<(&str, String, &str)> = vec![
        (
            "absent",
            encode_request(64, 64, &pixels(), INSTR, None, false),
            "needs proprio gripper_qpos [2], got none",
        ),
        ("null", with_proprio("null"), "got none"),
        ("empty", with_proprio("[]"), "got none"),
        ("too short", with_proprio("[0.01]"), "got 1 values"),
        ("too long", with_proprio("[0.01, 0.0, 0.2]"), "got 3 values"),
        (
            "strings",
            with_proprio(r#"["0.01", "0.02"]"#),
            "not a number",
        ),
        ("nested", with_proprio("[[0.01, 0.02]]"), "not a number"),
        ("a string", with_proprio(r#""0.01,0.02""#), "JSON array"),
        ("a number", with_proprio("0.01"), "JSON array"),
        ("overflow", with_proprio("[1e300, 0]"), "finite"),
        ("NaN literal", with_proprio("[NaN, 0]"), "JSON has no NaN"),
        (
            "json-numpy uint8",
            with_proprio(r#"{"__numpy__": "AAA=", "dtype": "|u1", "shape": [2]}"#),
            "float32 or float64",
        ),
        (
            "encoded, too long",
            encode_request_with_proprio(64, 64, &pixels(), INSTR, None, &[0.0; 5], true),
            "got 5 values",
        ),
    ];
    for (name, body, needle) in &cases {
        let resp = post(&r, body);
        assert_eq!(resp.status, 400, "{name}: {}", resp.text());
        let e = error_of(&resp);
        assert!(e.contains(needle), "{name}: error `{e}` lacks `{needle}`");
    }
    let m = r.app.metrics();
    assert_eq!(
        m.errors_of("bad_proprio") + m.errors_of("bad_request"),
        cases.len() as u64
    );
    assert!(m.errors_of("bad_proprio") >= 6);
    let ok = encode_request_with_proprio(64, 64, &pixels(), INSTR, None, &OPEN, false);
    assert_eq!(post(&r, &ok).status, 200);
    r.stop().unwrap();
}

#[test]
fn a_target_without_proprio_ignores_a_given_state() {
    let cfg = tiny_config();
    let r = Running::spawn(app_for_config(&cfg, ServerConfig::default()).unwrap()).unwrap();
    let h = Client::new(r.addr, T)
        .get("/health")
        .unwrap()
        .json()
        .unwrap();
    assert!(h["proprio"].is_null());
    let plain = post(&r, &encode_request(64, 64, &pixels(), INSTR, None, false));
    assert_eq!(plain.status, 200);
    let a = decode_answer(&plain.body).unwrap();
    assert_eq!(a, library_action(&cfg, &[]));
    for state in [&OPEN[..], &[1.0, 2.0, 3.0]] {
        let body = encode_request_with_proprio(64, 64, &pixels(), INSTR, None, state, false);
        let resp = post(&r, &body);
        assert_eq!(resp.status, 200, "{}", resp.text());
        assert_eq!(decode_answer(&resp.body).unwrap(), a);
    }
    // A malformed one is still refused (the request is malformed, whatever the model).
    let resp = post(&r, &with_proprio(r#"["x"]"#));
    assert_eq!(resp.status, 400);
    r.stop().unwrap();
}
