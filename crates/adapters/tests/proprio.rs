//! Targets with a robot-state input (`manifest.proprio`, contract 6.1 / 8) against the PyTorch
//! references of `fixtures/tiny-proprio` (made by `python -m wasd_train.export_proprio_fixture`):
//! the state reaches the vision encoder, parity with the reference under two states, typed errors
//! for a missing / wrong-length / non-finite state, manifest-vs-ONNX mismatches at load, and
//! targets without proprio ignoring a given one.

use std::path::{Path, PathBuf};

use wasd_adapters::{proprio_error, AdapterError, PolicyConfig, ProprioError};
use wasd_onnx::OnnxError;
use wasd_spec_loop::{ImageView, Observation, PatchEmbeddings, TargetModel};

/// The parity tolerance of the contract (9), as in `parity.rs`.
const TOL: f32 = 1e-4;
const STATES: [&str; 2] = ["open", "closed"];

mod common;
use approx::{abs_diff_eq, assert_abs_diff_eq};
use common::{copy_dir, edit_manifest, fixtures, load, scratch_dir, Reference};

fn proprio_fixture() -> PathBuf {
    fixtures().join("tiny-proprio")
}

fn proprio_key(dim: usize) -> serde_json::Value {
    serde_json::json!({
        "dim": dim,
        "name": "gripper_qpos",
        "source": "robosuite robot0_gripper_qpos (LIBERO obs/gripper_states), raw",
    })
}

/// A copy of `fixtures/tiny` turned into a proprio target: its vision encoder replaced by
/// `fixtures/tiny-proprio/vision_encoder.onnx` (when `swap_encoder`), and `proprio` (when
/// `dim` is given) added to the manifest, with the input declared under `tensors` too.
fn built(tag: &str, swap_encoder: bool, dim: Option<usize>) -> PathBuf {
    let d = scratch_dir("proprio", tag);
    copy_dir(&fixtures().join("tiny"), &d);
    if swap_encoder {
        std::fs::copy(
            proprio_fixture().join("vision_encoder.onnx"),
            d.join("vision_encoder.onnx"),
        )
        .unwrap();
    }
    edit_manifest(&d, |m| {
        m["name"] = "tiny-with-proprio".into();
        if let Some(dim) = dim {
            m["proprio"] = proprio_key(dim);
            m["tensors"]["vision_encoder.onnx"]["inputs"]
                .as_array_mut()
                .unwrap()
                .push(serde_json::json!({"name": "proprio", "dtype": "float32", "shape": ["batch", dim]}));
        }
    });
    d
}

/// `fixtures/tiny`'s reference image (the proprio fixture's input).
fn image() -> Vec<u8> {
    Reference::load(&common::tiny_dir()).u8("image")
}

/// The reference instruction, taken from the prompt (`... take to {instruction}?\nOut:`).
fn instruction() -> String {
    let v: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(proprio_fixture().join("reference.json")).unwrap(),
    )
    .unwrap();
    let prompt = v["metadata"]["prompt"].as_str().unwrap();
    prompt
        .strip_prefix("In: What action should the robot take to ")
        .and_then(|s| s.strip_suffix("?\nOut:"))
        .expect("the tiny template")
        .to_string()
}

fn obs<'a>(img: &'a [u8], instruction: &'a str, proprio: &'a [f32]) -> Observation<'a> {
    Observation {
        image: ImageView::new(64, 64, 3, img).unwrap(),
        instruction,
        step: 0,
        proprio,
    }
}

/// An AR policy (no world bias, no drafter) over the target directory `dir`.
fn ar_policy(dir: &Path) -> wasd_adapters::DynPolicy {
    let mut c = PolicyConfig::parse("[target]\ndir = \".\"").unwrap();
    c.base = dir.to_path_buf();
    c.build().unwrap()
}

fn proprio_err(e: AdapterError) -> ProprioError {
    match e {
        AdapterError::Proprio(p) => p,
        other => panic!("not a proprio error: {other:?}"),
    }
}

#[test]
fn image_features_follow_the_state_and_match_the_reference() {
    let r = Reference::load(&proprio_fixture());
    let img = image();
    let instr = instruction();
    let mut feats = Vec::new();
    for dir in [proprio_fixture(), built("parity", true, Some(2))] {
        let mut t = load(&dir).unwrap();
        let spec = t.proprio().expect("declares proprio").clone();
        assert_eq!((spec.dim, spec.name.as_str()), (2, "gripper_qpos"));
        for s in STATES {
            let state = r.f32(&format!("{s}.proprio"));
            let p = t.encode_image(&obs(&img, &instr, &state)).unwrap();
            let want = r.f32(&format!("{s}.image_features"));
            assert_abs_diff_eq!(p.data[..], want[..], epsilon = TOL);
            // The first action token's logits (prefill, no world bias).
            t.prefill(&obs(&img, &instr, &state), &p).unwrap();
            let want = r.f32(&format!("{s}.prefill.last_logits"));
            assert_abs_diff_eq!(t.last_logits().unwrap()[..], want[..], epsilon = TOL);
            feats.push(p.data);
        }
    }
    // The state reaches the features: open and closed differ (beyond the tolerance).
    assert!(
        !abs_diff_eq!(feats[0][..], feats[1][..], epsilon = 100.0 * TOL),
        "open and closed gripper states give the same features"
    );
    // The copied-and-swapped target computes what the fixture does, bit for bit.
    assert_eq!(feats[0], feats[2]);
    assert_eq!(feats[1], feats[3]);
}

#[test]
fn actions_match_the_reference_and_are_deterministic() {
    let r = Reference::load(&proprio_fixture());
    let img = image();
    let instr = instruction();
    let mut p = ar_policy(&proprio_fixture());
    for s in STATES {
        let state = r.f32(&format!("{s}.proprio"));
        let o = obs(&img, &instr, &state);
        let a = p.act(&o).unwrap();
        assert_eq!(a.tokens, r.tokens(&format!("{s}.ar.tokens")), "{s}");
        let want = r.f64(&format!("{s}.ar.actions"));
        for (x, y) in a.action.iter().zip(&want) {
            assert!(
                (x - y).abs() <= 1e-6,
                "{s}: action {:?} vs {want:?}",
                a.action
            );
        }
        // Same observation, same state: the same action, again and after a reset.
        let b = p.act(&o).unwrap();
        p.reset_episode();
        let c = p.act(&o).unwrap();
        assert_eq!((&a.tokens, &a.action), (&b.tokens, &b.action));
        assert_eq!((&a.tokens, &a.action), (&c.tokens, &c.action));
    }
}

#[test]
fn a_missing_short_long_or_non_finite_state_is_a_typed_error() {
    let img = image();
    let mut t = load(&proprio_fixture()).unwrap();
    let model = t.manifest().name.clone();
    let e = proprio_err(
        *t.encode_image(&obs(&img, "pick", &[]))
            .unwrap_err()
            .downcast::<AdapterError>()
            .unwrap(),
    );
    assert_eq!(
        e,
        ProprioError::Missing {
            model: model.clone(),
            name: "gripper_qpos".into(),
            dim: 2
        }
    );
    let msg = e.to_string();
    assert!(
        msg.starts_with(&format!(
            "model '{model}' needs proprio gripper_qpos [2], got none;"
        )) && msg.contains("`--proprio a,b` (wasd act)"),
        "{msg}"
    );
    for (state, got) in [(&[0.01f32][..], 1usize), (&[0.01, -0.01, 0.0][..], 3)] {
        let e = proprio_err(
            *t.encode_image(&obs(&img, "pick", state))
                .unwrap_err()
                .downcast::<AdapterError>()
                .unwrap(),
        );
        assert!(
            matches!(e, ProprioError::Length { dim: 2, got: g, .. } if g == got),
            "{e:?}"
        );
        assert!(e.to_string().contains(&format!("got {got} values")), "{e}");
    }
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let e = proprio_err(
            *t.encode_image(&obs(&img, "pick", &[0.02, bad]))
                .unwrap_err()
                .downcast::<AdapterError>()
                .unwrap(),
        );
        assert!(
            matches!(e, ProprioError::NotFinite { index: 1, .. }),
            "{e:?}"
        );
        assert!(e.to_string().contains("finite"), "{e}");
    }
    // Through the policy: the loop's error carries it, and `proprio_error` finds it.
    let mut p = ar_policy(&proprio_fixture());
    let e = p.act(&obs(&img, "pick", &[])).unwrap_err();
    assert!(
        matches!(
            proprio_error(&e),
            Some(ProprioError::Missing { dim: 2, .. })
        ),
        "{e}"
    );
    assert!(
        e.to_string().contains("needs proprio gripper_qpos [2]"),
        "{e}"
    );
    let e = p.act(&obs(&img, "pick", &[f32::NAN, 0.0])).unwrap_err();
    assert!(
        matches!(
            proprio_error(&e),
            Some(ProprioError::NotFinite { index: 0, .. })
        ),
        "{e}"
    );
    // An error that is not about the state is not reported as one.
    let rgba = vec![0u8; 64 * 64 * 4];
    let o = Observation {
        image: ImageView::new(64, 64, 4, &rgba).unwrap(),
        instruction: "pick",
        step: 0,
        proprio: &[0.0, 0.0],
    };
    let e = p.act(&o).unwrap_err();
    assert!(proprio_error(&e).is_none(), "{e}");
    // The policy still works after the errors.
    assert_eq!(
        p.act(&obs(&img, "pick", &[0.02, -0.02]))
            .unwrap()
            .tokens
            .len(),
        7
    );
}

#[test]
fn manifest_and_vision_encoder_must_agree_at_load() {
    // The manifest declares proprio, the vision encoder has no `proprio` input.
    let d = built("no-input", false, None);
    edit_manifest(&d, |m| m["proprio"] = proprio_key(2));
    match load(&d) {
        Err(AdapterError::Onnx(OnnxError::MissingTensor {
            file,
            tensor,
            available,
            direction,
        })) => {
            assert!(file.ends_with("vision_encoder.onnx"), "{}", file.display());
            assert_eq!((tensor.as_str(), direction), ("proprio", "input"));
            assert_eq!(available, "pixel_values");
        }
        other => panic!("{other:?}"),
    }
    // The vision encoder has a `proprio` input, the manifest declares none (the tensor table
    // does not list it either: nothing in the manifest mentions it).
    let d = built("undeclared", true, None);
    match load(&d) {
        Err(AdapterError::Onnx(
            ref e @ OnnxError::UndeclaredTensor {
                ref file,
                ref tensor,
                ..
            },
        )) => {
            assert!(file.ends_with("vision_encoder.onnx"));
            assert_eq!(tensor, "proprio");
            let msg = e.to_string();
            assert!(
                msg.contains("declares no `proprio`") && msg.contains("[?, 2]"),
                "{msg}"
            );
        }
        other => panic!("{other:?}"),
    }
    // ... and a model without proprio ignores nothing silently when `tensors` lists the input.
    let d = built("undeclared-table", true, Some(2));
    edit_manifest(&d, |m| {
        m.as_object_mut().unwrap().remove("proprio");
    });
    assert!(
        matches!(
            load(&d),
            Err(AdapterError::Onnx(OnnxError::UndeclaredTensor { .. }))
        ),
        "a tensors entry is not a proprio declaration"
    );
    // proprio.dim differs from the input's (static) last dimension.
    let d = built("dim", true, None);
    edit_manifest(&d, |m| m["proprio"] = proprio_key(3));
    match load(&d) {
        Err(AdapterError::Onnx(OnnxError::TensorMismatch {
            file,
            tensor,
            expected,
            found,
            ..
        })) => {
            assert!(file.ends_with("vision_encoder.onnx"));
            assert_eq!(tensor, "proprio");
            assert!(
                expected.contains("[batch, 3]") && found.contains("[?, 2]"),
                "{expected} / {found}"
            );
        }
        other => panic!("{other:?}"),
    }
    // dim 0 and a missing name are manifest errors.
    let d = built("dim0", true, None);
    edit_manifest(&d, |m| m["proprio"] = proprio_key(0));
    let e = load(&d).unwrap_err().to_string();
    assert!(e.contains("proprio.dim") && e.contains(">= 1"), "{e}");
    edit_manifest(&d, |m| m["proprio"] = serde_json::json!({"dim": 2}));
    let e = load(&d).unwrap_err().to_string();
    assert!(e.contains("name"), "{e}");
    // The fixture itself loads, and a built copy with the key loads.
    load(&proprio_fixture()).unwrap();
    load(&built("ok", true, Some(2))).unwrap();
}

#[test]
fn targets_without_proprio_ignore_a_given_state() {
    let img = image();
    let instr = instruction();
    let tiny = fixtures().join("tiny");
    let mut t = load(&tiny).unwrap();
    assert!(t.proprio().is_none());
    let none = t.encode_image(&obs(&img, &instr, &[])).unwrap();
    for state in [&[0.039f32, -0.039][..], &[1.0, 2.0, 3.0], &[f32::NAN]] {
        let with: PatchEmbeddings = t.encode_image(&obs(&img, &instr, state)).unwrap();
        assert_eq!(with.data, none.data);
    }
    // Whole policies: the bundled AR config (world bias on) and the plain AR target.
    let configs = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let mut wa = PolicyConfig::load(&configs.join("tiny-ar.toml"))
        .unwrap()
        .build()
        .unwrap();
    let mut plain = ar_policy(&tiny);
    for p in [&mut wa, &mut plain] {
        let a = p.act(&obs(&img, &instr, &[])).unwrap();
        let b = p.act(&obs(&img, &instr, &[0.039, -0.039])).unwrap();
        assert_eq!((a.tokens, a.action), (b.tokens, b.action));
    }
}

#[test]
fn config_reports_the_targets_proprio() {
    let mut c = PolicyConfig::parse("[target]\ndir = \".\"").unwrap();
    c.base = proprio_fixture();
    let p = c.target_proprio().unwrap().expect("declared");
    assert_eq!(
        (p.dim, p.name.as_str(), p.describe()),
        (2, "gripper_qpos", "gripper_qpos [2]".into())
    );
    c.base = fixtures().join("tiny");
    assert!(c.target_proprio().unwrap().is_none());
}
