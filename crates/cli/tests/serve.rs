//! `wasd serve` as a process: the same action as `wasd act`, and a graceful shutdown on
//! SIGTERM and SIGINT that finishes the in-flight request. Loopback only.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use wasd_server::client::Client;
use wasd_server::codec::{decode_answer, encode_request};

const IMAGE: &str = "fixtures/observations/tiny/obs_00.png";
const INSTR: &str = "pick up the alphabet soup and place it in the basket";
const T: Duration = Duration::from_secs(30);

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn serve(extra: &[&str]) -> (Child, SocketAddr) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_wasd"))
        .args([
            "serve",
            "--config",
            "configs/tiny-exact-tree.toml",
            "--host",
            "127.0.0.1",
            "--port",
            "0",
        ])
        .args(extra)
        .current_dir(root())
        .stdout(Stdio::piped())
        .spawn()
        .expect("start wasd serve");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = line
        .split("http://")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|a| a.parse().ok())
        .unwrap_or_else(|| panic!("no address in {line:?}"));
    (child, addr)
}

fn image() -> (usize, usize, Vec<u8>) {
    let mut dec = png::Decoder::new(std::fs::File::open(root().join(IMAGE)).unwrap());
    dec.set_transformations(png::Transformations::EXPAND);
    let mut r = dec.read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size()];
    let info = r.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb);
    buf.truncate(info.width as usize * info.height as usize * 3);
    (info.height as usize, info.width as usize, buf)
}

fn signal(child: &Child, sig: &str) {
    let ok = Command::new("kill")
        .args([sig, &child.id().to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill {sig}");
}

#[test]
fn serve_answers_the_same_action_as_act() {
    let out = Command::new(env!("CARGO_BIN_EXE_wasd"))
        .args([
            "act",
            "--config",
            "configs/tiny-exact-tree.toml",
            "--image",
            IMAGE,
            "--instruction",
            INSTR,
            "--json",
        ])
        .current_dir(root())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let act: Vec<f64> = serde_json::from_value(v["action"].clone()).unwrap();

    let (mut child, addr) = serve(&["--workers", "2"]);
    let (h, w, px) = image();
    let mut c = Client::new(addr, T);
    for encoded in [false, true, false] {
        let resp = c
            .post(
                "/act",
                encode_request(h, w, &px, INSTR, None, encoded).as_bytes(),
            )
            .unwrap();
        assert_eq!(resp.status, 200, "{}", resp.text());
        let a = decode_answer(&resp.body).unwrap();
        assert!(
            a.iter().zip(&act).all(|(x, y)| (x - y).abs() < 1e-12),
            "serve {a:?} vs act {act:?}"
        );
    }
    let s = c
        .post(
            "/act?stats=1",
            encode_request(h, w, &px, INSTR, None, false).as_bytes(),
        )
        .unwrap();
    assert_eq!(s.json().unwrap()["tokens"], v["tokens"]);
    signal(&child, "-TERM");
    assert!(child.wait().unwrap().success());
}

#[test]
fn sigterm_and_sigint_finish_the_in_flight_request() {
    for sig in ["-TERM", "-INT"] {
        let (mut child, addr) = serve(&["--workers", "1", "--simulate-delay-ms", "700"]);
        let (h, w, px) = image();
        let body = encode_request(h, w, &px, INSTR, None, false);
        let req =
            std::thread::spawn(move || Client::new(addr, T).post("/act", body.as_bytes()).unwrap());
        // Wait until the worker has the request, then signal.
        let t = Instant::now();
        loop {
            let m = Client::new(addr, T).get("/metrics").unwrap().text();
            if m.contains("wasd_busy_workers 1") {
                break;
            }
            assert!(
                t.elapsed() < Duration::from_secs(10),
                "the request never started"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        signal(&child, sig);
        let resp = req.join().unwrap();
        assert_eq!(resp.status, 200, "{sig}: {}", resp.text());
        assert_eq!(decode_answer(&resp.body).unwrap().len(), 7);
        let st = child.wait().unwrap();
        assert!(st.success(), "{sig}: exit {st}");
        assert!(Client::new(addr, Duration::from_secs(2))
            .get("/health")
            .is_err());
    }
}
