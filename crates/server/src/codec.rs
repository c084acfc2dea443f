//! The wire format of OpenVLA's `vla-scripts/deploy.py`: requests with a json-numpy image,
//! the plain and the double-encoded (`{"encoded": "<json>"}`) forms, and json-numpy actions.
//!
//! A json-numpy array is `{"__numpy__": base64(raw C-order bytes), "dtype": numpy descr,
//! "shape": [..]}`. Requests carry a `uint8` `[H, W, 3]` image; answers a `float64` `[7]`
//! action (`"<f8"`, little endian).
//!
//! A wasd extension (OpenVLA's server has none): an optional `"proprio"`, the robot state for a
//! target that declares `proprio` in its manifest, as a JSON array of numbers or a json-numpy
//! 1-D `float32` / `float64` array (what `json_numpy` writes for an `ndarray`). Absent or `null`:
//! none given.

use base64::engine::general_purpose::STANDARD as B64;
use base64::Engine as _;
use serde_json::{Map, Value};

/// Largest accepted image side (pixels), far above any VLA camera.
pub const MAX_SIDE: usize = 1 << 14;

/// dtype descriptors accepted for the image (all one-byte unsigned).
const U8_DESCRS: [&str; 5] = ["|u1", "<u1", ">u1", "u1", "uint8"];

/// Most values a `proprio` may hold (far above any robot state).
pub const MAX_PROPRIO: usize = 4096;

/// A decoded `/act` request.
#[derive(Debug, Clone, PartialEq)]
pub struct ActRequest {
    /// Image rows.
    pub height: usize,
    /// Image columns.
    pub width: usize,
    /// `height * width * 3` RGB bytes, row-major.
    pub pixels: Vec<u8>,
    /// The task instruction.
    pub instruction: String,
    /// Un-normalization key (None: the config's).
    pub unnorm_key: Option<String>,
    /// Robot state (`"proprio"`), as float32, every value finite; empty when absent or `null`.
    pub proprio: Vec<f32>,
    /// Whether the request came double-encoded (`{"encoded": "..."}`); the answer then is too.
    pub encoded: bool,
    /// `session`, `step`, `reset` (a wasd extension, see [`crate::session`]).
    pub session: crate::session::SessionFields,
}

/// Why a request body is not a valid `/act` request. Every variant is the client's fault (4xx).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RequestError {
    /// Not JSON at all.
    #[error("body is not valid JSON: {0}")]
    Json(String),
    /// JSON, but not the request's structure.
    #[error("{0}")]
    Format(String),
    /// The image is not `uint8`.
    #[error("image dtype {0} is not uint8 (expected \"|u1\")")]
    Dtype(String),
    /// The image is not `[H, W, 3]`.
    #[error("image shape {0} is not [H, W, 3] with 1 <= H, W <= {MAX_SIDE}")]
    Shape(String),
    /// `__numpy__` is not base64.
    #[error("image __numpy__ is not valid base64: {0}")]
    Base64(String),
    /// `proprio` is not a vector of finite numbers.
    #[error("proprio: {0}")]
    Proprio(String),
    /// The decoded bytes do not fill the shape.
    #[error("image data has {got} bytes, but shape [{height}, {width}, 3] needs {expected}")]
    Length {
        /// Rows.
        height: usize,
        /// Columns.
        width: usize,
        /// Bytes the shape needs.
        expected: usize,
        /// Bytes decoded.
        got: usize,
    },
}

/// A JSON syntax error; one near a `NaN` / `Infinity` (Python's `json.dumps` writes them for
/// non-finite floats) says that JSON has no such numbers.
fn json_error(e: serde_json::Error, text: &[u8]) -> RequestError {
    // As a JSON value (after `[`, `,`, `:` or a space, maybe signed), not inside base64 text.
    let bare = |w: &[u8]| {
        text.windows(w.len()).enumerate().any(|(i, x)| {
            x == w
                && matches!(
                    text[..i].iter().rev().find(|&&c| c != b'-' && c != b'+'),
                    Some(b'[' | b',' | b':' | b' ' | b'\n' | b'\t')
                )
        })
    };
    if bare(b"NaN") || bare(b"Infinity") {
        RequestError::Json(format!(
            "{e} (JSON has no NaN or Infinity: every number, proprio included, must be finite)"
        ))
    } else {
        RequestError::Json(e.to_string())
    }
}

fn format(msg: impl Into<String>) -> RequestError {
    RequestError::Format(msg.into())
}

/// Decodes a request body (plain or double-encoded).
pub fn decode_request(body: &[u8]) -> Result<ActRequest, RequestError> {
    let v: Value = serde_json::from_slice(body).map_err(|e| json_error(e, body))?;
    let obj = v
        .as_object()
        .ok_or_else(|| format("the request must be a JSON object"))?;
    if let Some(enc) = obj.get("encoded") {
        if obj.len() != 1 {
            return Err(format(
                "`encoded` must be the only key of a double-encoded request",
            ));
        }
        let text = enc
            .as_str()
            .ok_or_else(|| format("`encoded` must be a string holding the request's JSON"))?;
        let inner: Value =
            serde_json::from_str(text).map_err(|e| match json_error(e, text.as_bytes()) {
                RequestError::Json(m) => RequestError::Json(format!("in `encoded`: {m}")),
                other => other,
            })?;
        let inner = inner
            .as_object()
            .ok_or_else(|| format("`encoded` must hold a JSON object"))?;
        if inner.contains_key("encoded") {
            return Err(format("`encoded` requests cannot be nested"));
        }
        return decode_fields(inner, true);
    }
    decode_fields(obj, false)
}

fn decode_fields(obj: &Map<String, Value>, encoded: bool) -> Result<ActRequest, RequestError> {
    let image = obj
        .get("image")
        .ok_or_else(|| format("missing `image` (a json-numpy uint8 [H, W, 3] array)"))?;
    let instruction = match obj.get("instruction") {
        Some(Value::String(s)) => s.clone(),
        Some(_) => return Err(format("`instruction` must be a string")),
        None => return Err(format("missing `instruction`")),
    };
    let unnorm_key = match obj.get("unnorm_key") {
        None | Some(Value::Null) => None,
        Some(Value::String(s)) => Some(s.clone()),
        Some(_) => return Err(format("`unnorm_key` must be a string")),
    };
    let proprio = match obj.get("proprio") {
        None | Some(Value::Null) => Vec::new(),
        Some(v) => decode_proprio(v)?,
    };
    let session = crate::session::decode_session_fields(obj)?;
    let (height, width, pixels) = decode_image(image)?;
    Ok(ActRequest {
        height,
        width,
        pixels,
        instruction,
        unnorm_key,
        proprio,
        encoded,
        session,
    })
}

fn proprio_err(msg: impl Into<String>) -> RequestError {
    RequestError::Proprio(msg.into())
}

/// `proprio`: a JSON array of numbers or a json-numpy 1-D float32 / float64 array; every value
/// must be finite as float32.
fn decode_proprio(v: &Value) -> Result<Vec<f32>, RequestError> {
    const EXPECTED: &str =
        "expected a JSON array of numbers or a json-numpy 1-D float32/float64 array";
    let values: Vec<f64> = match v {
        Value::Array(a) => {
            if a.len() > MAX_PROPRIO {
                return Err(proprio_err(format!(
                    "{} values, more than the {MAX_PROPRIO} allowed",
                    a.len()
                )));
            }
            a.iter()
                .enumerate()
                .map(|(i, x)| {
                    x.as_f64().ok_or_else(|| {
                        proprio_err(format!("element {i} is {x}, not a number ({EXPECTED})"))
                    })
                })
                .collect::<Result<_, _>>()?
        }
        Value::Object(o) if o.contains_key("__numpy__") => {
            let data = o
                .get("__numpy__")
                .and_then(Value::as_str)
                .ok_or_else(|| proprio_err("`proprio.__numpy__` must be a base64 string"))?;
            let width = match o.get("dtype").and_then(Value::as_str) {
                Some("<f4" | "float32") => 4,
                Some("<f8" | "float64") => 8,
                _ => {
                    return Err(proprio_err(format!(
                        "dtype {} is not float32 or float64 (\"<f4\" or \"<f8\")",
                        o.get("dtype").map(|d| d.to_string()).unwrap_or_default()
                    )))
                }
            };
            let n = match o
                .get("shape")
                .and_then(Value::as_array)
                .map(|a| a.as_slice())
            {
                Some([n]) => n
                    .as_u64()
                    .and_then(|n| usize::try_from(n).ok())
                    .filter(|&n| n <= MAX_PROPRIO),
                _ => None,
            }
            .ok_or_else(|| {
                proprio_err(format!(
                    "shape {} is not [n] with n <= {MAX_PROPRIO} (a 1-D array)",
                    o.get("shape").map(|d| d.to_string()).unwrap_or_default()
                ))
            })?;
            if data.len() / 4 * 3 > n * width + 3 {
                return Err(proprio_err(format!(
                    "data is longer than shape [{n}] needs"
                )));
            }
            let bytes = B64
                .decode(data)
                .map_err(|e| proprio_err(format!("`__numpy__` is not valid base64: {e}")))?;
            if bytes.len() != n * width {
                return Err(proprio_err(format!(
                    "data has {} bytes, but shape [{n}] needs {}",
                    bytes.len(),
                    n * width
                )));
            }
            if width == 4 {
                bytes
                    .chunks_exact(4)
                    .map(|c| f64::from(f32::from_le_bytes(c.try_into().expect("4 bytes"))))
                    .collect()
            } else {
                bytes
                    .chunks_exact(8)
                    .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
                    .collect()
            }
        }
        other => return Err(proprio_err(format!("got {other} ({EXPECTED})"))),
    };
    values
        .iter()
        .enumerate()
        .map(|(i, &x)| {
            let f = x as f32;
            if f.is_finite() {
                Ok(f)
            } else {
                Err(proprio_err(format!(
                    "element {i} is {x}, not a finite float32"
                )))
            }
        })
        .collect()
}

fn decode_image(v: &Value) -> Result<(usize, usize, Vec<u8>), RequestError> {
    let img = v.as_object().ok_or_else(|| {
        format("`image` must be a json-numpy object {\"__numpy__\", \"dtype\", \"shape\"}")
    })?;
    let data = img
        .get("__numpy__")
        .and_then(Value::as_str)
        .ok_or_else(|| format("`image.__numpy__` must be a base64 string"))?;
    let dtype = img
        .get("dtype")
        .ok_or_else(|| format("missing `image.dtype`"))?;
    match dtype.as_str() {
        Some(d) if U8_DESCRS.contains(&d) => {}
        _ => return Err(RequestError::Dtype(dtype.to_string())),
    }
    let shape = img
        .get("shape")
        .ok_or_else(|| format("missing `image.shape`"))?;
    let dims: Option<Vec<usize>> = shape.as_array().and_then(|a| {
        a.iter()
            .map(|d| d.as_u64().and_then(|x| usize::try_from(x).ok()))
            .collect()
    });
    let (height, width) = match dims.as_deref() {
        Some(&[h, w, 3]) if (1..=MAX_SIDE).contains(&h) && (1..=MAX_SIDE).contains(&w) => (h, w),
        _ => return Err(RequestError::Shape(shape.to_string())),
    };
    let expected = height * width * 3;
    // Reject before decoding when the length cannot match (base64: 4 chars per 3 bytes).
    if data.len() / 4 * 3 > expected + 3 {
        return Err(RequestError::Length {
            height,
            width,
            expected,
            got: data.len() / 4 * 3,
        });
    }
    let pixels = B64
        .decode(data)
        .map_err(|e| RequestError::Base64(e.to_string()))?;
    if pixels.len() != expected {
        return Err(RequestError::Length {
            height,
            width,
            expected,
            got: pixels.len(),
        });
    }
    Ok((height, width, pixels))
}

/// A json-numpy array value of `uint8` `[H, W, 3]` pixels (what `json_numpy.dumps` writes).
pub fn encode_image(height: usize, width: usize, pixels: &[u8]) -> Value {
    serde_json::json!({
        "__numpy__": B64.encode(pixels),
        "dtype": "|u1",
        "shape": [height, width, 3],
    })
}

/// The request body as OpenVLA clients send it (`encoded`: the double-encoded form).
pub fn encode_request(
    height: usize,
    width: usize,
    pixels: &[u8],
    instruction: &str,
    unnorm_key: Option<&str>,
    encoded: bool,
) -> String {
    encode_request_with_proprio(height, width, pixels, instruction, unnorm_key, &[], encoded)
}

/// [`encode_request`] with a robot state: `"proprio"` as a JSON array of numbers (left out when
/// `proprio` is empty).
pub fn encode_request_with_proprio(
    height: usize,
    width: usize,
    pixels: &[u8],
    instruction: &str,
    unnorm_key: Option<&str>,
    proprio: &[f32],
    encoded: bool,
) -> String {
    let mut m = Map::new();
    m.insert("image".into(), encode_image(height, width, pixels));
    m.insert("instruction".into(), Value::String(instruction.into()));
    if let Some(k) = unnorm_key {
        m.insert("unnorm_key".into(), Value::String(k.into()));
    }
    if !proprio.is_empty() {
        m.insert("proprio".into(), serde_json::json!(proprio));
    }
    let plain = Value::Object(m).to_string();
    if encoded {
        serde_json::json!({ "encoded": plain }).to_string()
    } else {
        plain
    }
}

/// `body` (an [`encode_request`] body, plain form) with `"session"` and, when given, `"step"`
/// and `"reset": true` added.
pub fn with_session(body: &str, session: &str, step: Option<usize>, reset: bool) -> String {
    let mut v: Value = serde_json::from_str(body).unwrap_or(Value::Null);
    if let Some(m) = v.as_object_mut() {
        m.insert("session".into(), Value::String(session.into()));
        if let Some(s) = step {
            m.insert("step".into(), s.into());
        }
        if reset {
            m.insert("reset".into(), true.into());
        }
    }
    v.to_string()
}

/// The action as a json-numpy `float64` array (`"<f8"`, shape `[len]`).
pub fn encode_action(action: &[f64]) -> Value {
    let bytes: Vec<u8> = action.iter().flat_map(|x| x.to_le_bytes()).collect();
    serde_json::json!({
        "__numpy__": B64.encode(bytes),
        "dtype": "<f8",
        "shape": [action.len()],
    })
}

/// The `/act` answer body: the json-numpy action, or for a double-encoded request a JSON string
/// holding it.
pub fn encode_answer(action: &[f64], encoded: bool) -> String {
    let v = encode_action(action).to_string();
    if encoded {
        Value::String(v).to_string()
    } else {
        v
    }
}

/// Reads a json-numpy `float64` vector (an `/act` answer, plain or as a JSON string).
pub fn decode_answer(body: &[u8]) -> Result<Vec<f64>, RequestError> {
    let mut v: Value =
        serde_json::from_slice(body).map_err(|e| RequestError::Json(e.to_string()))?;
    if let Value::String(s) = &v {
        v = serde_json::from_str(s).map_err(|e| RequestError::Json(e.to_string()))?;
    }
    let data = v
        .get("__numpy__")
        .and_then(Value::as_str)
        .ok_or_else(|| format("not a json-numpy array"))?;
    if v.get("dtype").and_then(Value::as_str) != Some("<f8") {
        return Err(RequestError::Dtype(
            v.get("dtype").map(|d| d.to_string()).unwrap_or_default(),
        ));
    }
    let bytes = B64
        .decode(data)
        .map_err(|e| RequestError::Base64(e.to_string()))?;
    if bytes.len() % 8 != 0 {
        return Err(format("float64 data length is not a multiple of 8"));
    }
    Ok(bytes
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect())
}

#[cfg(test)]
mod tests;
