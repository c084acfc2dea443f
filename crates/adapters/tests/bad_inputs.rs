//! Bad inputs get typed errors, one by one: missing file, wrong tensor name, wrong dtype,
//! wrong image, NaN logits, incompatible drafters, malformed configs.

use std::path::PathBuf;

use wasd_adapters::{AdapterError, DraftMode, OnnxDrafter, PolicyConfig, RuntimeOptions};
use wasd_onnx::OnnxError;
use wasd_spec_loop::{ImageView, Observation, PatchEmbeddings, TargetModel};

mod common;
use common::{copy_dir, edit_manifest, load, scratch_dir};

fn fixture_dir() -> PathBuf {
    common::tiny_dir()
}

/// A scratch copy of the tiny fixture.
fn scratch(tag: &str) -> PathBuf {
    let d = scratch_dir("bad", tag);
    copy_dir(&fixture_dir(), &d);
    d
}

#[test]
fn missing_file_names_the_file() {
    let d = scratch("missing");
    std::fs::remove_file(d.join("embed_tokens.onnx")).unwrap();
    match load(&d) {
        Err(AdapterError::Onnx(OnnxError::FileMissing { path, .. })) => {
            assert!(path.ends_with("embed_tokens.onnx"))
        }
        other => panic!("{other:?}"),
    }
    std::fs::remove_file(d.join("manifest.json")).unwrap();
    assert!(matches!(
        load(&d),
        Err(AdapterError::Onnx(OnnxError::Manifest { .. }))
    ));
}

#[test]
fn wrong_tensor_name_is_reported_with_the_available_names() {
    let d = scratch("name");
    edit_manifest(&d, |m| {
        m["tensors"]["vision_encoder.onnx"]["inputs"][0]["name"] = "pixels".into();
    });
    match load(&d) {
        Err(AdapterError::Onnx(OnnxError::MissingTensor {
            tensor,
            available,
            file,
            ..
        })) => {
            assert_eq!(tensor, "pixels");
            assert!(available.contains("pixel_values"));
            assert!(file.ends_with("vision_encoder.onnx"));
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn wrong_dtype_and_shape_are_reported() {
    let d = scratch("dtype");
    edit_manifest(&d, |m| {
        m["tensors"]["decoder_model_merged.onnx"]["inputs"][2]["dtype"] = "int32".into();
    });
    match load(&d) {
        Err(AdapterError::Onnx(OnnxError::TensorMismatch {
            tensor,
            expected,
            found,
            ..
        })) => {
            assert_eq!(tensor, "position_ids");
            assert!(
                expected.starts_with("int32") && found.starts_with("int64"),
                "{expected} / {found}"
            );
        }
        other => panic!("{other:?}"),
    }
    let d = scratch("shape");
    edit_manifest(&d, |m| {
        m["tensors"]["vision_encoder.onnx"]["inputs"][0]["shape"][2] = 32.into();
    });
    assert!(matches!(
        load(&d),
        Err(AdapterError::Onnx(OnnxError::TensorMismatch { .. }))
    ));
}

#[test]
fn a_non_onnx_file_is_a_session_error() {
    let d = scratch("garbage");
    std::fs::write(d.join("wab_head.onnx"), b"not a model").unwrap();
    std::fs::write(d.join("decoder_model_merged.onnx"), b"not a model").unwrap();
    assert!(matches!(
        load(&d),
        Err(AdapterError::Onnx(OnnxError::Session { .. }))
    ));
}

#[test]
fn wrong_images_are_errors() {
    let mut t = load(&fixture_dir()).unwrap();
    let rgba = vec![0u8; 64 * 64 * 4];
    let o = Observation {
        image: ImageView::new(64, 64, 4, &rgba).unwrap(),
        instruction: "pick",
        step: 0,
        proprio: &[],
    };
    let e = t.encode_image(&o).unwrap_err().to_string();
    assert!(e.contains("3 channels"), "{e}");
    assert!(
        ImageView::new(64, 64, 3, &rgba).is_err(),
        "buffer size mismatch"
    );
    // Another size is resized, like the reference processors do.
    let big = vec![128u8; 96 * 80 * 3];
    let o = Observation {
        image: ImageView::new(96, 80, 3, &big).unwrap(),
        instruction: "pick",
        step: 0,
        proprio: &[],
    };
    assert_eq!(t.encode_image(&o).unwrap().data.len(), 64 * 64);
}

#[test]
fn nan_logits_are_an_error_not_a_token() {
    let mut t = load(&fixture_dir()).unwrap();
    let img = vec![0u8; 64 * 64 * 3];
    let o = Observation {
        image: ImageView::new(64, 64, 3, &img).unwrap(),
        instruction: "pick",
        step: 0,
        proprio: &[],
    };
    let p = PatchEmbeddings {
        grid: (8, 8),
        width: 64,
        data: vec![f32::NAN; 64 * 64],
    };
    let e = t.prefill(&o, &p).unwrap_err();
    let e = e.downcast::<AdapterError>().unwrap();
    assert!(matches!(*e, AdapterError::Logits { .. }), "{e}");
    // Wrong patch count is an error too.
    let p = PatchEmbeddings {
        grid: (4, 4),
        width: 64,
        data: vec![0.0; 16 * 64],
    };
    assert!(t.prefill(&o, &p).is_err());
}

#[test]
fn incompatible_drafters_are_refused() {
    let d = scratch("drafter-vocab");
    edit_manifest(&d.join("drafter"), |m| {
        m["vocab_size"] = 600.into();
    });
    let r = OnnxDrafter::load(
        &d.join("drafter"),
        &d,
        DraftMode::Chain(3),
        &RuntimeOptions::default(),
    );
    assert!(
        matches!(r, Err(AdapterError::Incompatible(ref s)) if s.contains("vocabulary")),
        "{r:?}"
    );

    let d = scratch("drafter-actions");
    edit_manifest(&d.join("drafter"), |m| {
        m["action"] = serde_json::json!({"codec": "openvla_bins", "vocab_base": 32000, "bins": 256, "dims": 7});
    });
    let r = OnnxDrafter::load(
        &d.join("drafter"),
        &d,
        DraftMode::Chain(3),
        &RuntimeOptions::default(),
    );
    assert!(
        matches!(r, Err(AdapterError::Incompatible(ref s)) if s.contains("action")),
        "{r:?}"
    );

    let d = scratch("drafter-target");
    edit_manifest(&d.join("drafter"), |m| {
        m["target"] = "some-other-model".into();
    });
    let r = OnnxDrafter::load(
        &d.join("drafter"),
        &d,
        DraftMode::Chain(3),
        &RuntimeOptions::default(),
    );
    assert!(matches!(r, Err(AdapterError::Incompatible(_))), "{r:?}");
}

#[test]
fn malformed_configs_are_clear_errors() {
    assert!(PolicyConfig::parse("[target\ndir = 1").is_err());
    let e = PolicyConfig::parse("[target]\ndir = \"x\"\n[verifier]\nkind = \"rho\"\nrhoo = 3\n")
        .unwrap_err();
    assert!(e.contains("rhoo"), "{e}");
    let mut c = PolicyConfig::parse("[target]\ndir = \"x\"").unwrap();
    c.base = fixture_dir();
    c.target.dir = ".".into();
    c.verifier.kind = "rho".into();
    let e = c.build().err().unwrap().to_string();
    assert!(e.contains("verifier.rho is required"), "{e}");
    c.verifier.kind = "nope".into();
    assert!(c
        .build()
        .err()
        .unwrap()
        .to_string()
        .contains("verifier.kind"));
    c.verifier.kind = "exact".into();
    c.target.unnorm_key = Some("bridge_orig".into());
    let e = c.build().err().unwrap().to_string();
    assert!(
        e.contains("unknown unnorm_key") && e.contains("libero_object"),
        "{e}"
    );
}

#[test]
fn bundled_configs_build_and_agree_losslessly() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let img = vec![90u8; 64 * 64 * 3];
    let o = Observation {
        image: ImageView::new(64, 64, 3, &img).unwrap(),
        instruction: "put the bowl on the plate",
        step: 0,
        proprio: &[],
    };
    let mut ar = PolicyConfig::load(&root.join("tiny-ar.toml"))
        .unwrap()
        .build()
        .unwrap();
    let want = ar.act(&o).unwrap().tokens;
    for f in ["tiny-exact-tree.toml", "tiny-exact-chain.toml"] {
        let mut p = PolicyConfig::load(&root.join(f)).unwrap().build().unwrap();
        assert_eq!(p.act(&o).unwrap().tokens, want, "{f}");
    }
    let mut p = PolicyConfig::load(&root.join("tiny-rho10-tree.toml"))
        .unwrap()
        .build()
        .unwrap();
    assert_eq!(p.act(&o).unwrap().tokens.len(), 7);
}
