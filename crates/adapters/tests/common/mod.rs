//! Helpers shared by the adapters' integration tests (each test binary uses a part): the fixture
//! directories, scratch copies of them with an edited manifest, and the tensors of a
//! `reference.safetensors`.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use safetensors::SafeTensors;
use wasd_adapters::{AdapterError, OnnxTarget, RuntimeOptions};

/// The repository's `fixtures/`.
pub fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures")
}

/// The repository root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A deterministic RGB test image (xorshift bytes from `seed`).
pub fn test_image(seed: u64, h: usize, w: usize) -> Vec<u8> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..h * w * 3)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 56) as u8
        })
        .collect()
}

/// `fixtures/tiny`.
pub fn tiny_dir() -> PathBuf {
    fixtures().join("tiny")
}

/// Copies the directory tree `src` to `dst`.
pub fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        let to = dst.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to);
        } else {
            std::fs::copy(e.path(), to).unwrap();
        }
    }
}

/// A fresh, empty, unique temp path `wasd-PREFIX-<pid>-<n>-TAG` (not created).
pub fn scratch_dir(prefix: &str, tag: &str) -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let d = std::env::temp_dir().join(format!(
        "wasd-{prefix}-{}-{}-{tag}",
        std::process::id(),
        N.fetch_add(1, Ordering::SeqCst)
    ));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// Rewrites `dir/manifest.json` through `f`.
pub fn edit_manifest(dir: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let p = dir.join("manifest.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

/// Loads the target at `dir` with the default runtime options.
pub fn load(dir: &Path) -> Result<OnnxTarget, AdapterError> {
    OnnxTarget::load(dir, &RuntimeOptions::default())
}

/// The tensors (and metadata) of a fixture's `reference.safetensors`.
pub struct Reference {
    bytes: Vec<u8>,
    /// The file's `__metadata__`.
    pub meta: HashMap<String, String>,
}

impl Reference {
    /// `dir/reference.safetensors`.
    pub fn load(dir: &Path) -> Reference {
        let bytes = std::fs::read(dir.join("reference.safetensors")).unwrap();
        let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
        let meta = meta.metadata().clone().unwrap_or_default();
        Reference { bytes, meta }
    }
    fn st(&self) -> SafeTensors<'_> {
        SafeTensors::deserialize(&self.bytes).unwrap()
    }
    fn raw(&self, name: &str) -> Vec<u8> {
        self.st()
            .tensor(name)
            .unwrap_or_else(|_| panic!("no tensor {name}"))
            .data()
            .to_vec()
    }
    /// A float32 tensor, flattened.
    pub fn f32(&self, name: &str) -> Vec<f32> {
        let d = self.raw(name);
        d.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    }
    /// A float64 tensor, flattened.
    pub fn f64(&self, name: &str) -> Vec<f64> {
        let d = self.raw(name);
        d.chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect()
    }
    /// An int64 tensor, flattened.
    pub fn i64(&self, name: &str) -> Vec<i64> {
        let d = self.raw(name);
        d.chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
            .collect()
    }
    /// A uint8 tensor's bytes.
    pub fn u8(&self, name: &str) -> Vec<u8> {
        self.raw(name)
    }
    /// An int64 tensor of token ids.
    pub fn tokens(&self, name: &str) -> Vec<u32> {
        self.i64(name).into_iter().map(|x| x as u32).collect()
    }
}
