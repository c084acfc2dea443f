//! Codebook codecs (`univla_codebook`, `actioncodec_chunk`) against the PyTorch references in
//! `fixtures/codecs/` (made by `python -m wasd_train.export_codecs --out fixtures/codecs`).

use approx::assert_abs_diff_eq;
use std::path::{Path, PathBuf};

use safetensors::SafeTensors;
use wasd_adapters::{codec_from_manifest, AdapterError, CodebookCodec, CodebookKind};
use wasd_onnx::manifest::Manifest;
use wasd_onnx::{OnnxError, RuntimeOptions};
use wasd_spec_loop::{
    ActionCodec, CodecError, DraftTree, Proposal, ProposalSource, Tail, Verdict, Verifier,
    VerifyContext, VerifyInput,
};
use wasd_verifiers::{Exact, Rho};

const TOL: f64 = 1e-5;
const UNIVLA_OFFSET: u32 = 32_001;

fn dir(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../fixtures/codecs")
        .join(name)
}

struct Reference {
    bytes: Vec<u8>,
}

impl Reference {
    fn load(name: &str) -> Reference {
        Reference {
            bytes: std::fs::read(dir(name).join("reference.safetensors")).unwrap(),
        }
    }
    fn raw(&self, name: &str) -> (Vec<usize>, Vec<u8>) {
        let st = SafeTensors::deserialize(&self.bytes).unwrap();
        let t = st
            .tensor(name)
            .unwrap_or_else(|_| panic!("no tensor {name}"));
        (t.shape().to_vec(), t.data().to_vec())
    }
    fn f32(&self, name: &str) -> (Vec<usize>, Vec<f32>) {
        let (s, d) = self.raw(name);
        let v = d
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        (s, v)
    }
    fn f64(&self, name: &str) -> Vec<f64> {
        let (_, d) = self.raw(name);
        d.chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect()
    }
    /// Token rows `[N, n_tokens]`.
    fn tokens(&self) -> Vec<Vec<u32>> {
        let (s, d) = self.raw("tokens");
        let flat: Vec<u32> = d
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as u32)
            .collect();
        flat.chunks_exact(s[1]).map(<[u32]>::to_vec).collect()
    }
}

fn univla() -> CodebookCodec {
    CodebookCodec::load(&dir("univla")).unwrap()
}

fn actioncodec() -> CodebookCodec {
    CodebookCodec::load(&dir("actioncodec")).unwrap()
}

fn check_parity(name: &str, codec: &CodebookCodec, first_key: &str) {
    let r = Reference::load(name);
    let (shape, actions) = r.f32("actions");
    let (chunk, dims) = (shape[1], shape[2]);
    assert_eq!(codec.chunk_len(), chunk);
    assert_eq!(codec.action_dim(), dims);
    let first = r.f64(first_key);
    for (i, tokens) in r.tokens().iter().enumerate() {
        let per = chunk * dims;
        let want: Vec<f64> = actions[i * per..(i + 1) * per]
            .iter()
            .map(|&x| x as f64)
            .collect();
        let got: Vec<f64> = codec
            .decode_chunk_normalized(tokens)
            .unwrap()
            .iter()
            .map(|&x| x as f64)
            .collect();
        assert_abs_diff_eq!(got[..], want[..], epsilon = TOL);
        let a = codec.decode(tokens).unwrap();
        assert_abs_diff_eq!(a[..], first[i * dims..(i + 1) * dims], epsilon = TOL);
    }
}

#[test]
fn univla_decoder_matches_pytorch() {
    let c = univla();
    assert_eq!(c.kind(), CodebookKind::UniVla);
    assert!(
        c.norm().is_none(),
        "no default unnorm key: normalized actions"
    );
    check_parity("univla", &c, "first_action");
}

#[test]
fn actioncodec_decoder_matches_pytorch_and_unnormalizes() {
    let c = actioncodec();
    assert_eq!(c.kind(), CodebookKind::ActionCodecChunk);
    assert!(c.norm().is_some(), "the manifest's default key");
    check_parity("actioncodec", &c, "first_action_unnorm.libero_synthetic");
}

#[test]
fn unnorm_key_and_whole_chunk() {
    let c = CodebookCodec::load_with(
        &dir("univla"),
        Some("libero_synthetic"),
        &RuntimeOptions::default(),
    )
    .unwrap();
    check_parity("univla", &c, "first_action_unnorm.libero_synthetic");
    let r = Reference::load("univla");
    let tokens = &r.tokens()[0];
    let chunk = c.decode_chunk(tokens).unwrap();
    assert_eq!(chunk.len(), 12);
    assert!(chunk.iter().all(|a| a.len() == 7));
    assert_eq!(chunk[0], c.decode(tokens).unwrap());
    // Step k of the un-normalized chunk is the un-normalized step k of the raw output.
    let raw = c.decode_chunk_normalized(tokens).unwrap();
    let mut step5: Vec<f64> = raw[5 * 7..6 * 7].iter().map(|&x| x as f64).collect();
    c.unnormalize(&mut step5);
    assert_abs_diff_eq!(chunk[5][..], step5[..], epsilon = 1e-12);
    // The gripper (mask false) stays normalized.
    assert_eq!(chunk[5][6], raw[5 * 7 + 6] as f64);
}

#[test]
fn codec_from_manifest_builds_both_codebooks() {
    for (name, n, lo, k) in [
        ("univla", 4, UNIVLA_OFFSET, 16u32),
        ("actioncodec", 16, 257, 2048),
    ] {
        let m = Manifest::load(&dir(name)).unwrap();
        assert_eq!(m.kind, "action_codec");
        let c = codec_from_manifest(&m, None).unwrap();
        assert_eq!(c.tokens_per_action(), n);
        assert_eq!(c.action_dim(), 7);
        assert!(c.is_action_token(lo) && c.is_action_token(lo + k - 1));
        assert!(!c.is_action_token(lo - 1) && !c.is_action_token(lo + k));
        assert_eq!(c.distance_unit(), "decoded action (L∞)");
        assert_eq!(c.dof_of_position(0), None);
        let r = Reference::load(name);
        let tokens = &r.tokens()[0];
        let direct = CodebookCodec::load(&dir(name)).unwrap();
        assert_eq!(c.decode(tokens).unwrap(), direct.decode(tokens).unwrap());
        let Err(err) = codec_from_manifest(&m, Some("nope")) else {
            panic!("unknown key accepted")
        };
        assert!(
            matches!(&err, AdapterError::Incompatible(s) if s.contains("libero_synthetic")),
            "{err}"
        );
    }
}

#[test]
fn univla_action_token_range() {
    let c = univla();
    assert_eq!(c.token_offset(), UNIVLA_OFFSET);
    assert_eq!(c.codebook_size(), 16);
    let ids: Vec<u32> = (31_990..32_030).filter(|&t| c.is_action_token(t)).collect();
    assert_eq!(ids, (32_001..32_017).collect::<Vec<_>>());
    assert!(!c.is_action_token(32_000), "<PAD>");
    assert!(!c.is_action_token(2), "EOS");
    assert!(!c.is_action_token(u32::MAX));
}

fn fill(c: &CodebookCodec, prefix: &[u32], x: u32) -> Vec<u32> {
    let mut s = prefix.to_vec();
    s.resize(c.tokens_per_action(), x);
    s
}

/// L∞ between the decoded chunks of the two filled sequences, computed here from the decoder.
fn decoded_linf(c: &CodebookCodec, prefix: &[u32], a: u32, b: u32) -> f64 {
    let ca = c.decode_chunk_normalized(&fill(c, prefix, a)).unwrap();
    let cb = c.decode_chunk_normalized(&fill(c, prefix, b)).unwrap();
    ca.iter()
        .zip(&cb)
        .map(|(x, y)| (*x as f64 - *y as f64).abs())
        .fold(0.0, f64::max)
}

#[test]
fn distance_is_decoded_linf_zero_on_equal_and_symmetric() {
    for c in [univla(), actioncodec()] {
        let lo = c.token_offset();
        let k = c.codebook_size();
        let prefixes: Vec<Vec<u32>> = vec![vec![], vec![lo + 3], vec![lo + 1, lo + k - 1]];
        let mut differs_from_ids = false;
        for prefix in &prefixes {
            for (a, b) in [(lo, lo + 1), (lo + 2, lo + k - 1), (lo + 5, lo + 9)] {
                assert_eq!(c.distance(prefix, a, a), Some(0.0));
                let d = c.distance(prefix, a, b).unwrap();
                assert_eq!(c.distance(prefix, b, a), Some(d), "symmetric");
                assert!(d > 0.0 && d <= 2.0, "{d}");
                let want = decoded_linf(&c, prefix, a, b);
                assert!((d - want).abs() <= 1e-12, "decoded space: {d} vs {want}");
                differs_from_ids |= d != a.abs_diff(b) as f64;
            }
        }
        assert!(differs_from_ids, "not id distance");
    }
}

#[test]
fn distance_is_none_for_non_action_tokens_and_positions_past_the_action() {
    let c = univla();
    let a = UNIVLA_OFFSET;
    assert_eq!(c.distance(&[], a, 32_000), None);
    assert_eq!(c.distance(&[], 2, a), None);
    assert_eq!(c.distance(&[], 2, 2), None);
    assert_eq!(c.distance(&[32_000], a, a + 1), None, "prefix not codes");
    assert_eq!(c.distance(&[a; 4], a, a + 1), None, "past the action");
    assert!(c.distance(&[a; 3], a, a + 1).is_some(), "last position");
}

#[test]
fn distance_is_memoized_per_prefix_and_token() {
    let c = actioncodec();
    let lo = c.token_offset();
    c.clear_cache();
    let r0 = c.decoder_runs();
    let p = [lo + 7, lo + 8];
    let d = c.distance(&p, lo + 1, lo + 2).unwrap();
    assert_eq!(c.decoder_runs(), r0 + 1, "both candidates in one batch");
    assert_eq!(c.distance(&p, lo + 1, lo + 2), Some(d));
    assert_eq!(c.distance(&p, lo + 2, lo + 1), Some(d));
    assert_eq!(c.distance(&p, lo + 1, lo + 1), Some(0.0));
    assert_eq!(c.decoder_runs(), r0 + 1, "cached");
    c.distance(&p, lo + 1, lo + 3).unwrap();
    assert_eq!(c.decoder_runs(), r0 + 2, "only the new token decodes");
    c.distance(&[lo + 7], lo + 1, lo + 3).unwrap();
    assert_eq!(c.decoder_runs(), r0 + 3, "another prefix is another node");
    c.clear_cache();
    assert_eq!(c.distance(&p, lo + 1, lo + 2), Some(d));
    assert_eq!(c.decoder_runs(), r0 + 4);
}

#[test]
fn codec_is_send_and_sync_and_usable_from_threads() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<CodebookCodec>();
    let c = univla();
    let lo = UNIVLA_OFFSET;
    let want = c.distance(&[lo], lo + 2, lo + 3).unwrap();
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..4)
            .map(|i| {
                let c = &c;
                s.spawn(move || {
                    let d = c.distance(&[lo], lo + 2, lo + 3).unwrap();
                    let e = c.distance(&[lo + i], lo + 4, lo + 5).unwrap();
                    (d, e)
                })
            })
            .collect();
        for h in handles {
            let (d, e) = h.join().unwrap();
            assert_eq!(d, want);
            assert!(e > 0.0);
        }
    });
}

fn verify(
    v: &mut dyn Verifier,
    tree: &DraftTree,
    refs: &[u32],
    committed: &[u32],
    codec: &dyn ActionCodec,
) -> Verdict {
    let proposal = Proposal {
        tree: tree.clone(),
        logp: vec![],
        source: ProposalSource::Drafter,
        passes: 1,
        similarity: None,
    };
    let input = VerifyInput {
        proposal: &proposal,
        target_next: Some(refs),
        logits: None,
        ctx: VerifyContext {
            committed,
            horizon: codec.tokens_per_action(),
            codec,
            step: 0,
            round: 0,
        },
    };
    v.verify(&input)
}

#[test]
fn rho_accepts_and_rejects_by_decoded_distance() {
    let c = univla();
    let lo = UNIVLA_OFFSET;
    let root = lo + 4; // first token of the action, already decided
    let committed = [root];
    let target1 = lo + 9; // the target's token after the root
                          // The candidates for position 1 ranked by decoded distance to the target's token.
    let mut ranked: Vec<(f64, u32)> = (lo..lo + 16)
        .filter(|&t| t != target1)
        .map(|t| (c.distance(&committed, t, target1).unwrap(), t))
        .collect();
    ranked.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (d_near, near) = ranked[0];
    let (d_far, far) = *ranked.last().unwrap();
    assert!(d_near < d_far);
    let rho = (d_near + d_far) / 2.0;

    // Tree: root -> far (path 0), root -> near -> d2 (path 1).
    let mut tree = DraftTree::new(root);
    let n_far = tree.push(0, far).unwrap();
    let n_near = tree.push(0, near).unwrap();
    let target2 = lo + 1;
    let d2 = lo + 2;
    let n_d2 = tree.push(n_near, d2).unwrap();
    let mut refs = vec![0u32; tree.len()];
    refs[0] = target1;
    refs[n_far] = lo;
    refs[n_near] = target2;
    refs[n_d2] = lo + 3;
    let d_second = c.distance(&[root, near], d2, target2).unwrap();

    // Exact: nothing accepted, the target's token replaces the first draft.
    let v = verify(&mut Exact, &tree, &refs, &committed, &c);
    assert_eq!(v.accepted, 0);
    assert_eq!(v.tail, Tail::Correction(target1));

    // rho between d_near and d_far: `near` passes, `far` does not.
    let v = verify(&mut Rho::new(rho), &tree, &refs, &committed, &c);
    assert_eq!(v.path, 1, "the near branch");
    if d_second <= rho {
        assert_eq!(v.accepted, 2);
        assert_eq!(v.tail, Tail::Correction(refs[n_d2]));
    } else {
        assert_eq!(v.accepted, 1);
        assert_eq!(v.tail, Tail::Correction(target2));
    }

    // Just below the near distance: rejected; at it: accepted.
    let v = verify(&mut Rho::new(d_near * 0.999), &tree, &refs, &committed, &c);
    assert_eq!(v.accepted, 0);
    let rho_exact = d_near.max(d_second);
    let v = verify(&mut Rho::new(rho_exact), &tree, &refs, &committed, &c);
    assert_eq!((v.path, v.accepted), (1, 2));
    assert_eq!(v.tail, Tail::Correction(refs[n_d2]));

    // Large enough for every draft: the far branch also passes; the deeper near path wins.
    let v = verify(&mut Rho::new(2.0), &tree, &refs, &committed, &c);
    assert_eq!((v.path, v.accepted), (1, 2));

    // A non-action target token requires equality whatever rho.
    let mut eos_refs = refs.clone();
    eos_refs[0] = 2;
    let v = verify(&mut Rho::new(2.0), &tree, &eos_refs, &committed, &c);
    assert_eq!(v.accepted, 0);
    assert_eq!(v.tail, Tail::Correction(2));
}

#[test]
fn token_errors_are_typed() {
    let c = univla();
    let lo = UNIVLA_OFFSET;
    assert_eq!(
        c.decode(&[lo; 3]),
        Err(CodecError::WrongTokenCount {
            expected: 4,
            got: 3
        })
    );
    assert!(matches!(
        c.decode_chunk(&[lo; 5]),
        Err(AdapterError::Codec(CodecError::WrongTokenCount {
            expected: 4,
            got: 5
        }))
    ));
    assert_eq!(
        c.decode(&[lo, lo, lo + 16, lo]),
        Err(CodecError::NotAnActionToken {
            token: lo + 16,
            position: 2,
            lo,
            hi: lo + 15
        })
    );
    assert!(matches!(
        c.decode_chunk_normalized(&[32_000, lo, lo, lo]),
        Err(AdapterError::Codec(CodecError::NotAnActionToken {
            position: 0,
            ..
        }))
    ));
    assert!(matches!(
        c.encode(&[0.0; 6]),
        Err(CodecError::WrongActionDim {
            expected: 7,
            got: 6
        })
    ));
    let err = c.encode(&[0.0; 7]).unwrap_err();
    assert!(matches!(err, CodecError::Unsupported(_)), "{err}");
    assert!(err.to_string().contains("not invertible"), "{err}");
}

/// A scratch copy of a codec directory, with `edit` applied to its manifest.
fn scratch(
    name: &str,
    tag: &str,
    with_decoder: bool,
    edit: impl FnOnce(&mut serde_json::Value),
) -> PathBuf {
    let out =
        std::env::temp_dir().join(format!("wasd-codebook-{}-{name}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out).unwrap();
    let src = dir(name);
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("manifest.json")).unwrap()).unwrap();
    edit(&mut m);
    std::fs::write(
        out.join("manifest.json"),
        serde_json::to_string_pretty(&m).unwrap(),
    )
    .unwrap();
    if with_decoder {
        std::fs::copy(
            src.join("action_decoder.onnx"),
            out.join("action_decoder.onnx"),
        )
        .unwrap();
    }
    out
}

fn load_err(d: &Path) -> AdapterError {
    let e = CodebookCodec::load(d).unwrap_err();
    let _ = std::fs::remove_dir_all(d);
    e
}

#[test]
fn load_errors_are_typed() {
    let e = load_err(&scratch("univla", "nofile", false, |_| {}));
    assert!(
        matches!(&e, AdapterError::Onnx(OnnxError::FileMissing { path, .. }) if path.ends_with("action_decoder.onnx")),
        "{e}"
    );

    let e = load_err(&scratch("univla", "nooffset", true, |m| {
        m["action"].as_object_mut().unwrap().remove("token_offset");
    }));
    assert!(
        matches!(&e, AdapterError::Onnx(OnnxError::Manifest { reason, .. }) if reason.contains("token_offset")),
        "{e}"
    );

    let e = load_err(&scratch("univla", "count", true, |m| {
        m["action"]["tokens_per_action"] = 5.into();
    }));
    assert!(
        matches!(&e, AdapterError::Onnx(OnnxError::Manifest { .. })),
        "{e}"
    );

    // Declared 5 tokens everywhere, but the graph takes 4: the session check names the tensor.
    let e = load_err(&scratch("univla", "graph", true, |m| {
        m["action"]["tokens_per_action"] = 5.into();
        m["tensors"]["action_decoder.onnx"]["inputs"][0]["shape"][1] = 5.into();
    }));
    assert!(
        matches!(&e, AdapterError::Onnx(OnnxError::TensorMismatch { tensor, .. }) if tensor == "codes"),
        "{e}"
    );

    let e = load_err(&scratch("univla", "chunk", true, |m| {
        m["action"]["chunk"] = 10.into();
    }));
    assert!(
        matches!(&e, AdapterError::Onnx(OnnxError::Manifest { reason, .. }) if reason.contains("chunk")),
        "{e}"
    );

    let e = load_err(&scratch("univla", "codec", true, |m| {
        m["action"]["codec"] = "openvla_bins".into();
    }));
    assert!(
        matches!(&e, AdapterError::Onnx(OnnxError::Manifest { .. })),
        "{e}"
    );

    let e = load_err(&scratch("univla", "stats", true, |m| {
        m["action"]["norm_stats"]["libero_synthetic"]["q01"] = serde_json::json!([0.0, 1.0]);
        m["action"]["default_unnorm_key"] = "libero_synthetic".into();
    }));
    assert!(
        matches!(&e, AdapterError::Codec(CodecError::BadStats(_))),
        "{e}"
    );

    // Small vocabularies: the offset is configurable.
    let d = scratch("univla", "offset", true, |m| {
        m["action"]["token_offset"] = 257.into();
    });
    let c = CodebookCodec::load(&d).unwrap();
    let _ = std::fs::remove_dir_all(&d);
    assert!(c.is_action_token(257) && c.is_action_token(272) && !c.is_action_token(273));
    let r = Reference::load("univla");
    let shifted: Vec<u32> = r.tokens()[0]
        .iter()
        .map(|t| t - UNIVLA_OFFSET + 257)
        .collect();
    assert_eq!(
        c.decode(&shifted).unwrap(),
        univla().decode(&r.tokens()[0]).unwrap()
    );
}
