//! Python bindings of wasd: the module `wasd`.
//!
//! ```python
//! import numpy as np, wasd
//! policy = wasd.Policy.from_config("configs/tiny-exact-tree.toml")
//! # a variant without writing a file: TOML merged over the config
//! noskip = wasd.Policy.from_config("configs/tiny-heisd.toml", overrides="[verifier.heisd.skip]\nenabled = false")
//! action, stats = policy.act(image, "pick up the bowl", step=0)  # image: uint8 [H, W, 3]
//! policy.reset()                                                   # new episode
//! # a target that declares `proprio` in its manifest also takes the robot state
//! if policy.proprio_dim:
//!     action, stats = policy.act(image, "pick up the bowl", step=1, proprio=obs["robot0_gripper_qpos"])
//! ```
//!
//! `act` copies the image, releases the GIL for the whole decode, and returns the
//! un-normalized action (`float32[7]`, gripper in OpenVLA's `[0, 1]` convention) and a dict of
//! the query's statistics. Bad input (dtype, shape, a non-array, a malformed or missing
//! `proprio`, an instruction too long for the model's positions) raises `ValueError`; every other
//! failure raises `RuntimeError` carrying the Rust error message. A policy that keeps episode state
//! (`has_episode_state`: KERV, the HeiSD hybrid drafter, prefill reuse) needs `reset()` at every episode start.

use std::path::PathBuf;
use std::sync::Mutex;
use std::time::Duration;

use numpy::{PyArray1, PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::exceptions::{PyFileNotFoundError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use wasd_adapters::{DynPolicy, PolicyConfig, ProprioSpec};
use wasd_spec_loop::{ActionOutput, ImageView, Observation};

/// A decoding policy (target, world bias, drafter, verifier) assembled from a TOML config.
#[pyclass(module = "wasd")]
struct Policy {
    inner: Mutex<DynPolicy>,
    cfg: PolicyConfig,
    lossless: bool,
    autoregressive: bool,
    proprio: Option<ProprioSpec>,
}

fn runtime_err(e: impl std::fmt::Display) -> PyErr {
    PyRuntimeError::new_err(e.to_string())
}

/// An error made without the GIL, raised once it is held again.
enum PyErrMsg {
    /// Bad input: `ValueError`.
    Value(String),
    /// Anything else: `RuntimeError`.
    Runtime(String),
}

impl PyErrMsg {
    fn runtime(e: impl std::fmt::Display) -> Self {
        PyErrMsg::Runtime(e.to_string())
    }

    fn into_py(self) -> PyErr {
        match self {
            PyErrMsg::Value(m) => PyValueError::new_err(m),
            PyErrMsg::Runtime(m) => PyRuntimeError::new_err(m),
        }
    }
}

/// Copies an HWC `uint8` RGB numpy array (any strides) into `(height, width, bytes)`.
fn image_bytes(image: &Bound<'_, PyAny>) -> PyResult<(usize, usize, Vec<u8>)> {
    let describe = |o: &Bound<'_, PyAny>| -> String {
        let dtype = o
            .getattr("dtype")
            .map(|d| d.to_string())
            .unwrap_or_else(|_| "?".into());
        let shape = o
            .getattr("shape")
            .map(|d| d.to_string())
            .unwrap_or_else(|_| "?".into());
        format!("dtype {dtype}, shape {shape}")
    };
    let Ok(any) = image.cast::<numpy::PyUntypedArray>() else {
        let ty = image
            .get_type()
            .name()
            .map(|n| n.to_string())
            .unwrap_or_else(|_| "?".into());
        return Err(PyValueError::new_err(format!(
            "image must be a numpy uint8 array of shape (H, W, 3), got a {ty}"
        )));
    };
    let shape = any.shape().to_vec();
    let Ok(arr) = image.cast::<PyArrayDyn<u8>>() else {
        return Err(PyValueError::new_err(format!(
            "image must be a numpy uint8 array of shape (H, W, 3), got {}",
            describe(image)
        )));
    };
    if shape.len() != 3 || shape[2] != 3 || shape[0] == 0 || shape[1] == 0 {
        return Err(PyValueError::new_err(format!(
            "image must be a numpy uint8 array of shape (H, W, 3) with H, W > 0, got {}",
            describe(image)
        )));
    }
    let ro = arr.readonly();
    let data = match ro.as_slice() {
        Ok(s) => s.to_vec(),
        // Not C-contiguous (e.g. a flipped view): copy in logical order.
        Err(_) => ro.as_array().iter().copied().collect(),
    };
    Ok((shape[0], shape[1], data))
}

/// A robot-state vector: any 1-D sequence of numbers (list, tuple, numpy array of any numeric
/// dtype), as float32, every value finite. `None` gives an empty vector (none given).
fn proprio_values(proprio: Option<&Bound<'_, PyAny>>) -> PyResult<Vec<f32>> {
    let Some(p) = proprio.filter(|p| !p.is_none()) else {
        return Ok(Vec::new());
    };
    let py = p.py();
    let bad = |why: String| {
        PyValueError::new_err(format!(
            "proprio must be a 1-D sequence of finite numbers: {why}"
        ))
    };
    if p.is_instance_of::<pyo3::types::PyString>() || p.is_instance_of::<pyo3::types::PyBytes>() {
        return Err(bad(format!(
            "got a {}",
            p.get_type()
                .name()
                .map(|n| n.to_string())
                .unwrap_or_default()
        )));
    }
    let np = py.import("numpy")?;
    let arr = np
        .call_method1("asarray", (p, "float64"))
        .map_err(|e| bad(e.value(py).to_string()))?;
    let arr = arr
        .cast::<PyArrayDyn<f64>>()
        .map_err(|_| bad("not convertible to a float64 array".into()))?;
    if arr.ndim() != 1 {
        return Err(bad(format!("got shape {:?}", arr.shape())));
    }
    let values: Vec<f64> = arr.readonly().as_array().iter().copied().collect();
    let mut out = Vec::with_capacity(values.len());
    for (i, v) in values.into_iter().enumerate() {
        let f = v as f32;
        if !f.is_finite() {
            return Err(bad(format!("proprio[{i}] is {v} (as float32: {f})")));
        }
        out.push(f);
    }
    Ok(out)
}

fn us(d: Duration) -> f64 {
    d.as_secs_f64() * 1e6
}

fn stats_dict<'py>(
    py: Python<'py>,
    out: &ActionOutput,
    lossless: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let s = &out.stats;
    let t = &s.times;
    let d = PyDict::new(py);
    d.set_item("tokens", out.tokens.clone())?;
    d.set_item(
        "sources",
        PyList::new(py, out.sources.iter().map(|x| format!("{x:?}")))?,
    )?;
    d.set_item("target_passes", s.target_passes)?;
    d.set_item("drafter_calls", s.drafter_calls)?;
    d.set_item("drafter_passes", s.drafter_passes)?;
    d.set_item("rounds", s.rounds)?;
    d.set_item("skipped_rounds", s.skipped_rounds)?;
    d.set_item("draft_tokens", s.draft_tokens)?;
    d.set_item("accepted_tokens", s.accepted_tokens())?;
    d.set_item("accepted_per_round", s.accepted_per_round.clone())?;
    d.set_item("accepted_per_position", s.accepted_per_position.clone())?;
    d.set_item("similarity_per_round", s.similarity_per_round.clone())?;
    d.set_item("filled_tokens", s.filled_tokens)?;
    d.set_item("reused_prefill_rows", s.reused_prefill_rows)?;
    d.set_item("mean_accepted_length", s.mean_accepted_length())?;
    d.set_item(
        "modes",
        PyList::new(py, s.modes.iter().map(|m| format!("{m:?}")))?,
    )?;
    d.set_item("lossless", lossless)?;
    let tu = PyDict::new(py);
    for (k, v) in [
        ("vision", t.vision),
        ("world_bias", t.world_bias),
        ("prefill", t.prefill),
        ("draft", t.draft),
        ("score", t.score),
        ("verify", t.verify),
        ("commit", t.commit),
        ("decode", t.decode),
        ("glue", t.glue()),
        ("total", t.total),
    ] {
        tu.set_item(k, us(v))?;
    }
    d.set_item("time_us", tu)?;
    Ok(d)
}

#[pymethods]
impl Policy {
    /// Loads a TOML policy config (paths inside resolve against its folder) and every model.
    /// `overrides` (TOML text) is merged over the file first: tables key by key, other values
    /// replaced (`PolicyConfig::load_with_overrides`).
    #[staticmethod]
    #[pyo3(signature = (path, overrides = None))]
    fn from_config(py: Python<'_>, path: PathBuf, overrides: Option<String>) -> PyResult<Policy> {
        if !path.is_file() {
            return Err(PyFileNotFoundError::new_err(format!(
                "policy config {} does not exist",
                path.display()
            )));
        }
        let (cfg, policy, proprio) = py
            .detach(|| -> Result<_, String> {
                let cfg =
                    PolicyConfig::load_with_overrides(&path, overrides.as_deref().unwrap_or(""))
                        .map_err(|e| e.to_string())?;
                let policy = cfg.build().map_err(|e| e.to_string())?;
                let proprio = cfg.target_proprio().map_err(|e| e.to_string())?;
                Ok((cfg, policy, proprio))
            })
            .map_err(PyRuntimeError::new_err)?;
        Ok(Policy {
            lossless: policy.is_lossless(),
            autoregressive: policy.is_autoregressive(),
            inner: Mutex::new(policy),
            cfg,
            proprio,
        })
    }

    /// Decodes one action: `(float32[action_dim] numpy array, stats dict)`. The GIL is released
    /// while decoding. `proprio`: the robot state (a 1-D sequence of finite numbers, sent as
    /// float32) for a target that declares one (`proprio_dim`); required there, ignored by other
    /// targets.
    #[pyo3(signature = (image, instruction, step = 0, proprio = None))]
    fn act<'py>(
        &self,
        py: Python<'py>,
        image: &Bound<'py, PyAny>,
        instruction: &str,
        step: i64,
        proprio: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<(Bound<'py, PyArray1<f32>>, Bound<'py, PyDict>)> {
        if step < 0 {
            return Err(PyValueError::new_err(format!(
                "step must be >= 0, got {step}"
            )));
        }
        let state = proprio_values(proprio)?;
        let (h, w, data) = image_bytes(image)?;
        let instruction = instruction.to_owned();
        let out = py
            .detach(|| -> Result<ActionOutput, PyErrMsg> {
                let view = ImageView::new(h, w, 3, &data).map_err(PyErrMsg::runtime)?;
                let obs = Observation {
                    image: view,
                    instruction: &instruction,
                    step: step as usize,
                    proprio: &state,
                };
                let mut p = self
                    .inner
                    .lock()
                    .map_err(|_| PyErrMsg::runtime("policy poisoned by an earlier panic"))?;
                p.act(&obs).map_err(|e| {
                    // Bad input (robot state, an instruction too long for the model's
                    // positions) is a ValueError, refused before any allocation it would size.
                    if let Some(pe) = wasd_adapters::proprio_error(&e) {
                        PyErrMsg::Value(pe.to_string())
                    } else if let Some(ie) = wasd_adapters::instruction_error(&e) {
                        PyErrMsg::Value(ie.to_string())
                    } else {
                        PyErrMsg::runtime(e)
                    }
                })
            })
            .map_err(PyErrMsg::into_py)?;
        let action: Vec<f32> = out.action.iter().map(|&v| v as f32).collect();
        let stats = stats_dict(py, &out, self.lossless)?;
        Ok((PyArray1::from_vec(py, action), stats))
    }

    /// Starts a new episode (clears the target's prefill memory and the verifier's and drafter's state).
    fn reset(&self, py: Python<'_>) -> PyResult<()> {
        py.detach(|| {
            self.inner
                .lock()
                .map(|mut p| p.reset_episode())
                .map_err(|_| "policy poisoned by an earlier panic".to_string())
        })
        .map_err(runtime_err)
    }

    /// Does the policy keep state across an episode's actions (KERV, the HeiSD hybrid
    /// drafter, prefill reuse)? Then call `reset()` at the start of every episode, and use one `Policy` per
    /// concurrent episode.
    #[getter]
    fn has_episode_state(&self) -> PyResult<bool> {
        self.inner
            .lock()
            .map(|p| p.has_episode_state())
            .map_err(|_| runtime_err("policy poisoned by an earlier panic"))
    }

    /// Is decoding lossless (AR, or a lossless verifier)?
    #[getter]
    fn is_lossless(&self) -> bool {
        self.lossless
    }

    /// Is this the autoregressive baseline (no drafter)?
    #[getter]
    fn is_autoregressive(&self) -> bool {
        self.autoregressive
    }

    /// The config's label (`name`, or one derived from its parts).
    #[getter]
    fn name(&self) -> String {
        self.cfg.label()
    }

    /// The config file it was loaded from.
    #[getter]
    fn config_path(&self) -> PathBuf {
        self.cfg.path.clone()
    }

    /// The resolved target model directory.
    #[getter]
    fn target_dir(&self) -> PathBuf {
        self.cfg.target_dir()
    }

    /// Values of the robot state the target takes (`proprio.dim` of its manifest), or `None`
    /// when it takes none (then `act` ignores `proprio`).
    #[getter]
    fn proprio_dim(&self) -> Option<usize> {
        self.proprio.as_ref().map(|p| p.dim)
    }

    /// What the robot state is (`proprio.name`, e.g. `gripper_qpos`), or `None`.
    #[getter]
    fn proprio_name(&self) -> Option<String> {
        self.proprio.as_ref().map(|p| p.name.clone())
    }

    /// The resolved drafter directory, if any.
    #[getter]
    fn drafter_dir(&self) -> Option<PathBuf> {
        self.cfg.drafter.dir.as_ref().map(|d| {
            if d.is_absolute() {
                d.clone()
            } else {
                self.cfg.base.join(d)
            }
        })
    }

    fn __repr__(&self) -> String {
        format!(
            "wasd.Policy({:?}, config={:?}, {})",
            self.cfg.label(),
            self.cfg.path.display().to_string(),
            if self.lossless { "lossless" } else { "lossy" }
        )
    }
}

/// HeiSD's hybrid boundary offline: the statistics of the fused metric's terms over every full
/// window of `trajectories` (each a sequence of `[x, y, z]` positions, oldest first, e.g. the
/// integrated Δxyz of demonstration actions, as the hybrid drafter records executed actions),
/// and for each boundary in `taus` the share of those windows that would select retrieval
/// under these statistics and `alpha`. Returns a dict: `window`, `windows`, `stationary`,
/// `collinear`, `radius` / `path` (`{"min", "p95"}` or `None`), `retrieval_share` (list of
/// `(tau, share)` tuples).
#[pyfunction]
#[pyo3(signature = (trajectories, window = 15, alpha = 0.5, taus = None))]
fn fused_metric_statistics<'py>(
    py: Python<'py>,
    trajectories: Vec<Vec<[f64; 3]>>,
    window: usize,
    alpha: f64,
    taus: Option<Vec<f64>>,
) -> PyResult<Bound<'py, PyDict>> {
    use wasd_verifiers::{window_statistics, FusedMetricConfig, NormRange};
    if window < 2 {
        return Err(PyValueError::new_err(format!(
            "window must be at least 2 (got {window})"
        )));
    }
    if !(0.0..=1.0).contains(&alpha) {
        return Err(PyValueError::new_err(format!(
            "alpha must be in [0, 1] (got {alpha})"
        )));
    }
    if trajectories
        .iter()
        .flatten()
        .flatten()
        .any(|x| !x.is_finite())
    {
        return Err(PyValueError::new_err(
            "trajectories hold a non-finite value",
        ));
    }
    let (st, values) = py.detach(|| {
        let st = window_statistics(&trajectories, window);
        let defaults = FusedMetricConfig::default();
        let cfg = FusedMetricConfig {
            window,
            alpha,
            radius: st.radius.unwrap_or(defaults.radius),
            path: st.path.unwrap_or(defaults.path),
            ..defaults
        };
        (st, cfg.values(&trajectories))
    });
    let d = PyDict::new(py);
    d.set_item("window", window)?;
    d.set_item("windows", st.windows)?;
    d.set_item("stationary", st.stationary)?;
    d.set_item("collinear", st.collinear)?;
    let range = |r: Option<NormRange>| -> PyResult<Option<Bound<'py, PyDict>>> {
        r.map(|r| {
            let x = PyDict::new(py);
            x.set_item("min", r.min)?;
            x.set_item("p95", r.p95)?;
            Ok(x)
        })
        .transpose()
    };
    d.set_item("radius", range(st.radius)?)?;
    d.set_item("path", range(st.path)?)?;
    let shares: Vec<(f64, f64)> = taus
        .unwrap_or_default()
        .into_iter()
        .map(|t| {
            let n = values.iter().filter(|&&f| f >= t).count();
            (
                t,
                if values.is_empty() {
                    0.0
                } else {
                    n as f64 / values.len() as f64
                },
            )
        })
        .collect();
    d.set_item("retrieval_share", shares)?;
    Ok(d)
}

/// Python bindings of wasd.
#[pymodule]
fn wasd(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Policy>()?;
    m.add_function(wrap_pyfunction!(fused_metric_statistics, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
