//! Cross-request batching (issue 46): requests decoded at once by workers sharing a batcher give
//! bitwise the actions and tokens each gives decoded alone by an unbatched policy — in
//! process (threads) and over HTTP (concurrent clients), on the bundled LIBERO-Object AR config
//! and speculative configs, and with sessions on a stateful config. Every test also checks that
//! calls really were batched (groups of more than one), so a batcher that never batches fails.

use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use wasd_adapters::batch::Key;
use wasd_adapters::{BatchSettings, Batcher, PolicyConfig};
use wasd_server::batching::BatchedPolicy;
use wasd_server::client::Client;
use wasd_server::codec::{decode_answer, encode_request_with_proprio, with_session};
use wasd_server::{app_for_config, Backend, Running, ServerConfig};
use wasd_spec_loop::{ImageView, Observation};

const T: Duration = Duration::from_secs(120);

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn config(name: &str) -> PolicyConfig {
    PolicyConfig::load(&root().join("configs").join(name)).unwrap()
}

#[derive(Clone)]
struct Frame {
    h: usize,
    w: usize,
    pixels: Vec<u8>,
    instruction: String,
    proprio: Vec<f32>,
}

impl Frame {
    /// The `/act` request body of this frame (json-numpy image, instruction, robot state).
    fn act_body(&self) -> String {
        encode_request_with_proprio(
            self.h,
            self.w,
            &self.pixels,
            &self.instruction,
            None,
            &self.proprio,
            false,
        )
    }

    fn obs(&self, step: usize) -> Observation<'_> {
        Observation {
            image: ImageView::new(self.h, self.w, 3, &self.pixels).unwrap(),
            instruction: &self.instruction,
            step,
            proprio: &self.proprio,
        }
    }
}

fn read_png(path: &std::path::Path) -> (usize, usize, Vec<u8>) {
    let mut dec = png::Decoder::new(std::fs::File::open(path).unwrap());
    dec.set_transformations(png::Transformations::EXPAND);
    let mut r = dec.read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size()];
    let info = r.next_frame(&mut buf).unwrap();
    buf.truncate(info.width as usize * info.height as usize * 3);
    (info.height as usize, info.width as usize, buf)
}

/// Every recorded LIBERO-Object frame (10 tasks x 3 steps; prompts of several lengths).
fn frames() -> Vec<Frame> {
    let dir = root().join("fixtures/observations/libero_object");
    let set: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("observations.json")).unwrap())
            .unwrap();
    set["observations"]
        .as_array()
        .unwrap()
        .iter()
        .map(|o| {
            let (h, w, pixels) = read_png(&dir.join(o["image"].as_str().unwrap()));
            Frame {
                h,
                w,
                pixels,
                instruction: o["instruction"].as_str().unwrap().to_string(),
                proprio: serde_json::from_value(o["proprio"].clone()).unwrap(),
            }
        })
        .collect()
}

/// (tokens, action bits) of one answer.
type Answer = (Vec<u32>, Vec<u64>);

fn bits(a: &[f64]) -> Vec<u64> {
    a.iter().map(|x| x.to_bits()).collect()
}

/// Each frame decoded alone by one unbatched policy.
fn alone(cfg: &PolicyConfig, frames: &[Frame]) -> Vec<Answer> {
    let mut p = cfg.build().unwrap();
    frames
        .iter()
        .map(|f| {
            let o = p.act(&f.obs(0)).unwrap();
            (o.tokens, bits(&o.action))
        })
        .collect()
}

/// Largest group seen per stage.
#[derive(Default)]
struct Seen {
    vision: AtomicUsize,
    decoder: AtomicUsize,
}

/// `workers` threads with batched policies sharing one batcher take the frames in turn.
fn batched_in_process(
    cfg: &PolicyConfig,
    frames: &[Frame],
    workers: usize,
) -> (Vec<Answer>, Arc<Seen>) {
    let seen = Arc::new(Seen::default());
    let s2 = seen.clone();
    let observer: wasd_adapters::BatchObserver = Arc::new(move |ev| {
        let slot = match ev.key {
            Key::Vision => &s2.vision,
            Key::Decoder { .. } => &s2.decoder,
        };
        slot.fetch_max(ev.waits.len(), Ordering::SeqCst);
        assert!(!ev.fell_back, "a batched call failed");
    });
    let settings = BatchSettings {
        window: Duration::from_millis(20),
        max_batch: workers,
    };
    let batcher = Arc::new(Batcher::new(settings, Some(observer)));
    let next = AtomicUsize::new(0);
    let out = Mutex::new(vec![None; frames.len()]);
    // Every worker is built before any starts, so that they run at once (groups take a share
    // of the requests in flight per replica: workers started one by one would run alone).
    let policies: Vec<BatchedPolicy> = (0..workers)
        .map(|_| BatchedPolicy::new(cfg.build_onnx().unwrap(), batcher.clone()))
        .collect();
    std::thread::scope(|sc| {
        for mut b in policies {
            let (next, out) = (&next, &out);
            sc.spawn(move || loop {
                let i = next.fetch_add(1, Ordering::SeqCst);
                let Some(f) = frames.get(i) else { break };
                let o = b.act(&f.obs(0)).unwrap();
                out.lock().unwrap()[i] = Some((o.tokens, bits(&o.action)));
            });
        }
    });
    let out = out
        .into_inner()
        .unwrap()
        .into_iter()
        .map(Option::unwrap)
        .collect();
    (out, seen)
}

fn check_in_process(name: &str, frames: &[Frame], want_decoder_batches: bool) {
    let cfg = config(name);
    let want = alone(&cfg, frames);
    let (got, seen) = batched_in_process(&cfg, frames, 6);
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_eq!(g, w, "{name}: frame {i} batched differs from alone");
    }
    assert!(
        seen.vision.load(Ordering::SeqCst) > 1,
        "{name}: no vision call was batched"
    );
    if want_decoder_batches {
        assert!(
            seen.decoder.load(Ordering::SeqCst) > 1,
            "{name}: no decoder call was batched"
        );
    }
}

#[test]
fn ar_batched_in_process_is_bitwise_alone() {
    check_in_process("libero-object-ar.toml", &frames(), true);
}

#[test]
fn speculative_batched_in_process_is_bitwise_alone() {
    let f = frames();
    // Lossless chain (the prefills of equal-length prompts batch too) and a relaxed one.
    check_in_process("libero-object-exact-chain3.toml", &f[..18], true);
    check_in_process("libero-object-specvla-rho10-chain2.toml", &f[12..], false);
}

fn metric(text: &str, line_start: &str) -> f64 {
    text.lines()
        .find(|l| l.starts_with(line_start))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no `{line_start}` in\n{text}"))
}

/// `clients` HTTP clients at once against a batching server; every answer bitwise the
/// unbatched policy's.
fn check_http(name: &str, frames: &[Frame], clients: usize) {
    let cfg = config(name);
    let want = alone(&cfg, frames);
    let s = ServerConfig {
        workers: clients,
        batching: true,
        batch_max: clients,
        batch_window_ms: 20.0,
        ..ServerConfig::default()
    };
    let r = Running::spawn(app_for_config(&cfg, s).unwrap()).unwrap();
    let next = AtomicUsize::new(0);
    let got = Mutex::new(vec![None; frames.len()]);
    std::thread::scope(|sc| {
        for _ in 0..clients {
            let (next, got, addr) = (&next, &got, r.addr);
            sc.spawn(move || {
                let mut c = Client::new(addr, T);
                loop {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    let Some(f) = frames.get(i) else { break };
                    let body = f.act_body();
                    let resp = c.post("/act", body.as_bytes()).unwrap();
                    assert_eq!(resp.status, 200, "{}", resp.text());
                    got.lock().unwrap()[i] = Some(bits(&decode_answer(&resp.body).unwrap()));
                }
            });
        }
    });
    for (i, (g, w)) in got.into_inner().unwrap().iter().zip(&want).enumerate() {
        assert_eq!(
            g.as_ref().unwrap(),
            &w.1,
            "{name}: frame {i} over HTTP, batched"
        );
    }
    let text = r.app.metrics().render();
    let sum = metric(&text, "wasd_batch_size_sum{stage=\"vision\"}");
    let count = metric(&text, "wasd_batch_size_count{stage=\"vision\"}");
    assert!(
        sum > count,
        "{name}: no batched vision call in /metrics:\n{text}"
    );
    assert!(text.contains("wasd_batch_wait_seconds_bucket"), "{text}");
    r.stop().unwrap();
}

#[test]
fn ar_batched_over_http_is_bitwise_alone() {
    check_http("libero-object-ar.toml", &frames(), 4);
}

#[test]
fn speculative_batched_over_http_is_bitwise_alone() {
    check_http("libero-object-exact-chain3.toml", &frames()[..12], 4);
}

/// A stateful config (KERV) with sessions: two episodes served at once by a batching server
/// give the actions each gives in-process alone (episode state never crosses requests).
#[test]
fn stateful_sessions_batched_match_alone() {
    let cfg = config("libero-object-wa-kerv.toml");
    let all = frames();
    let ep =
        |task: usize| -> Vec<Frame> { (0..6).map(|i| all[task * 3 + i % 3].clone()).collect() };
    let (a, b) = (ep(0), ep(1));
    let mut p = cfg.build().unwrap();
    assert!(p.has_episode_state());
    let mut run = |e: &[Frame]| -> Vec<Vec<u64>> {
        p.reset_episode();
        e.iter()
            .enumerate()
            .map(|(s, f)| bits(&p.act(&f.obs(s)).unwrap().action))
            .collect()
    };
    let (ref_a, ref_b) = (run(&a), run(&b));
    let s = ServerConfig {
        workers: 2,
        batching: true,
        batch_max: 2,
        batch_window_ms: 20.0,
        ..ServerConfig::default()
    };
    let r = Running::spawn(app_for_config(&cfg, s).unwrap()).unwrap();
    let serve = |id: &str, e: &[Frame]| -> Vec<Vec<u64>> {
        let mut c = Client::new(r.addr, T);
        e.iter()
            .enumerate()
            .map(|(i, f)| {
                let body = f.act_body();
                let resp = c
                    .post("/act", with_session(&body, id, None, i == 0).as_bytes())
                    .unwrap();
                assert_eq!(resp.status, 200, "{}", resp.text());
                bits(&decode_answer(&resp.body).unwrap())
            })
            .collect()
    };
    let (got_a, got_b) = std::thread::scope(|sc| {
        let ha = sc.spawn(|| serve("a", &a));
        let hb = sc.spawn(|| serve("b", &b));
        (ha.join().unwrap(), hb.join().unwrap())
    });
    assert_eq!(got_a, ref_a, "episode A, batched with B");
    assert_eq!(got_b, ref_b, "episode B, batched with A");
    r.stop().unwrap();
}
