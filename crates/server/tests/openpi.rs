//! The openpi websocket protocol (issue 46): metadata on connect, a msgpack observation in, the
//! action out as `actions [1, 7]` (the library's action, bitwise), a text error for a bad
//! observation without losing the connection, `/healthz`; one connection is one session.

use std::net::TcpStream;
use std::path::PathBuf;
use std::time::Duration;

use rmpv::Value;
use tungstenite::{Message, WebSocket};
use wasd_server::client::Client;
use wasd_server::{app_for_config, Running, ServerConfig};
use wasd_spec_loop::{ImageView, Observation};

const INSTR: &str = "pick up the alphabet soup and place it in the basket";

fn config(name: &str) -> wasd_adapters::PolicyConfig {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../configs")
        .join(name);
    wasd_adapters::PolicyConfig::load(&p).unwrap()
}

fn pixels(seed: usize) -> Vec<u8> {
    (0..64 * 64 * 3)
        .map(|i| ((i * 7 + seed * 13) % 251) as u8)
        .collect()
}

fn s(x: &str) -> Value {
    Value::String(x.into())
}

fn b(x: &str) -> Value {
    Value::Binary(x.as_bytes().to_vec())
}

/// An observation as openpi-client's msgpack_numpy packs it.
fn observation(px: &[u8], prompt: &str, extra: Vec<(Value, Value)>) -> Vec<u8> {
    let image = Value::Map(vec![
        (b("__ndarray__"), Value::Boolean(true)),
        (b("data"), Value::Binary(px.to_vec())),
        (b("dtype"), s("|u1")),
        (
            b("shape"),
            Value::Array(vec![64u64.into(), 64u64.into(), 3u64.into()]),
        ),
    ]);
    let mut m = vec![(s("observation/image"), image), (s("prompt"), s(prompt))];
    m.extend(extra);
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, &Value::Map(m)).unwrap();
    out
}

fn field<'a>(v: &'a Value, k: &str) -> &'a Value {
    v.as_map()
        .unwrap()
        .iter()
        .find(|(key, _)| key.as_str() == Some(k) || key.as_slice() == Some(k.as_bytes()))
        .map(|(_, v)| v)
        .unwrap_or_else(|| panic!("no `{k}` in {v}"))
}

fn connect(r: &Running) -> (WebSocket<TcpStream>, Value) {
    let stream = TcpStream::connect(r.addr).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(60)))
        .unwrap();
    let (mut ws, _) = tungstenite::client(format!("ws://{}/", r.addr), stream).unwrap();
    let meta = match ws.read().unwrap() {
        Message::Binary(m) => rmpv::decode::read_value(&mut &m[..]).unwrap(),
        other => panic!("metadata: {other:?}"),
    };
    (ws, meta)
}

/// Sends one observation; the decoded action rows, or the text error.
fn infer(ws: &mut WebSocket<TcpStream>, obs: Vec<u8>) -> Result<(Vec<f64>, Vec<u64>), String> {
    ws.send(Message::Binary(obs.into())).unwrap();
    match ws.read().unwrap() {
        Message::Binary(m) => {
            let v = rmpv::decode::read_value(&mut &m[..]).unwrap();
            let a = field(&v, "actions");
            assert_eq!(field(a, "dtype").as_str(), Some("<f8"));
            let shape: Vec<u64> = field(a, "shape")
                .as_array()
                .unwrap()
                .iter()
                .map(|d| d.as_u64().unwrap())
                .collect();
            let data = field(a, "data").as_slice().unwrap();
            let action = data
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                .collect();
            assert!(
                field(field(&v, "server_timing"), "infer_ms")
                    .as_f64()
                    .unwrap()
                    > 0.0
            );
            Ok((action, shape))
        }
        Message::Text(t) => Err(t.to_string()),
        other => panic!("answer: {other:?}"),
    }
}

fn library(cfg: &wasd_adapters::PolicyConfig, frames: &[Vec<u8>]) -> Vec<Vec<f64>> {
    let mut p = cfg.build().unwrap();
    p.reset_episode();
    frames
        .iter()
        .enumerate()
        .map(|(step, px)| {
            p.act(&Observation {
                image: ImageView::new(64, 64, 3, px).unwrap(),
                instruction: INSTR,
                step,
                proprio: &[],
            })
            .unwrap()
            .action
        })
        .collect()
}

#[test]
fn openpi_observations_get_the_library_action() {
    let cfg = config("tiny-exact-tree.toml");
    let r = Running::spawn(app_for_config(&cfg, ServerConfig::default()).unwrap()).unwrap();
    let (mut ws, meta) = connect(&r);
    assert_eq!(field(&meta, "server").as_str(), Some("wasd"));
    assert_eq!(field(&meta, "action_dim").as_u64(), Some(7));
    let px = pixels(0);
    let want = library(&cfg, std::slice::from_ref(&px)).remove(0);
    let (got, shape) = infer(&mut ws, observation(&px, INSTR, vec![])).unwrap();
    assert_eq!(shape, vec![1, 7]);
    assert_eq!(got, want);
    // Bad observations: a text error each, and the connection keeps serving.
    let bad = [
        (b"\xc1".to_vec(), "msgpack"),
        (observation(&px, "", vec![]), "empty"),
        (observation(&px[..100], INSTR, vec![]), "needs"),
        (
            observation(&px, &"pick up the soup ".repeat(2000), vec![]),
            "exceeds",
        ),
    ];
    for (obs, needle) in bad {
        let e = infer(&mut ws, obs).unwrap_err();
        assert!(e.contains(needle), "`{e}` lacks `{needle}`");
    }
    assert_eq!(
        infer(&mut ws, observation(&px, INSTR, vec![])).unwrap().0,
        want
    );
    let h = Client::new(r.addr, Duration::from_secs(5))
        .get("/healthz")
        .unwrap();
    assert_eq!((h.status, h.text().trim()), (200, "OK"));
    r.stop().unwrap();
}

#[test]
fn each_connection_is_its_own_episode() {
    let cfg = config("tiny-kerv-tree.toml");
    let frames_a: Vec<Vec<u8>> = (0..6).map(pixels).collect();
    let frames_b: Vec<Vec<u8>> = (10..16).map(pixels).collect();
    let (want_a, want_b) = (library(&cfg, &frames_a), library(&cfg, &frames_b));
    let settings = ServerConfig {
        workers: 2,
        ..ServerConfig::default()
    };
    let r = Running::spawn(app_for_config(&cfg, settings).unwrap()).unwrap();
    let (mut a, meta) = connect(&r);
    assert_eq!(field(&meta, "stateful").as_bool(), Some(true));
    let (mut b, _) = connect(&r);
    let (mut got_a, mut got_b) = (Vec::new(), Vec::new());
    for (fa, fb) in frames_a.iter().zip(&frames_b) {
        got_a.push(infer(&mut a, observation(fa, INSTR, vec![])).unwrap().0);
        got_b.push(infer(&mut b, observation(fb, INSTR, vec![])).unwrap().0);
    }
    assert_eq!(got_a, want_a);
    assert_eq!(got_b, want_b);
    // "reset": true starts the connection's episode over.
    let again = infer(
        &mut a,
        observation(
            &frames_a[0],
            INSTR,
            vec![(s("reset"), Value::Boolean(true))],
        ),
    )
    .unwrap()
    .0;
    assert_eq!(again, want_a[0]);
    drop((a, b));
    r.stop().unwrap();
}
