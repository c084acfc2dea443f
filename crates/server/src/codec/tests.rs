use super::*;
use proptest::prelude::*;

fn err(body: &str) -> RequestError {
    decode_request(body.as_bytes()).unwrap_err()
}

#[test]
fn each_malformation_has_its_own_error() {
    assert!(matches!(err("{not json"), RequestError::Json(_)));
    assert!(matches!(err("[1,2]"), RequestError::Format(_)));
    let ok = encode_request(2, 2, &[7; 12], "x", None, false);
    assert_eq!(decode_request(ok.as_bytes()).unwrap().pixels, vec![7; 12]);
    let f32 = ok.replace("|u1", "<f4");
    assert!(matches!(err(&f32), RequestError::Dtype(_)));
    let shape = ok.replace("[2,2,3]", "[2,6]");
    assert!(matches!(err(&shape), RequestError::Shape(_)));
    let rgba = ok.replace("[2,2,3]", "[1,3,4]");
    assert!(matches!(err(&rgba), RequestError::Shape(_)));
    let len = ok.replace("[2,2,3]", "[2,3,3]");
    assert!(matches!(err(&len), RequestError::Length { got: 12, .. }));
    let b64 = encode_request(2, 2, &[7; 12], "x", None, false);
    let v: Value = serde_json::from_str(&b64).unwrap();
    let bad = b64.replace(v["image"]["__numpy__"].as_str().unwrap(), "!!!!####");
    assert!(matches!(err(&bad), RequestError::Base64(_)));
    let two = r#"{"encoded": "{}", "instruction": "x"}"#;
    assert!(matches!(err(two), RequestError::Format(_)));
}

#[test]
fn proprio_is_a_vector_of_finite_numbers() {
    let with = |p: &str| {
        let ok = encode_request(2, 2, &[7; 12], "x", None, false);
        format!("{},\"proprio\":{p}}}", &ok[..ok.len() - 1])
    };
    let ok = |p: &str| decode_request(with(p).as_bytes()).unwrap().proprio;
    assert_eq!(ok("[0.25, -1, 3e-2]"), vec![0.25, -1.0, 0.03]);
    assert!(ok("null").is_empty() && ok("[]").is_empty());
    assert!(
        decode_request(encode_request(2, 2, &[7; 12], "x", None, false).as_bytes())
            .unwrap()
            .proprio
            .is_empty()
    );
    // json-numpy, as `json_numpy` writes an ndarray: float64 and float32.
    let f64s: Vec<u8> = [0.5f64, -2.0]
        .iter()
        .flat_map(|x| x.to_le_bytes())
        .collect();
    let np = format!(
        r#"{{"__numpy__": "{}", "dtype": "<f8", "shape": [2]}}"#,
        B64.encode(&f64s)
    );
    assert_eq!(ok(&np), vec![0.5, -2.0]);
    let f32s: Vec<u8> = [0.125f32, 4.0, 1.5]
        .iter()
        .flat_map(|x| x.to_le_bytes())
        .collect();
    let np = format!(
        r#"{{"__numpy__": "{}", "dtype": "<f4", "shape": [3]}}"#,
        B64.encode(&f32s)
    );
    assert_eq!(ok(&np), vec![0.125, 4.0, 1.5]);
    let nan: Vec<u8> = [0.5f32, f32::NAN]
        .iter()
        .flat_map(|x| x.to_le_bytes())
        .collect();
    let np_nan = format!(
        r#"{{"__numpy__": "{}", "dtype": "<f4", "shape": [2]}}"#,
        B64.encode(&nan)
    );
    for (bad, why) in [
        (r#"["a", 1]"#.to_string(), "element 0"),
        ("[1, [2]]".into(), "element 1"),
        ("[1, null]".into(), "element 1"),
        ("\"0.5,0.5\"".into(), "JSON array"),
        ("0.5".into(), "JSON array"),
        (r#"{"a": 1}"#.into(), "JSON array"),
        ("[1e300]".into(), "finite float32"),
        (np_nan, "finite float32"),
        (
            r#"{"__numpy__": "AAAA", "dtype": "|u1", "shape": [3]}"#.into(),
            "float32 or float64",
        ),
        (
            r#"{"__numpy__": "AAAAAAAAAAA=", "dtype": "<f4", "shape": [1, 2]}"#.into(),
            "1-D",
        ),
        (
            r#"{"__numpy__": "AAAAAAAAAAA=", "dtype": "<f4", "shape": [3]}"#.into(),
            "needs 12",
        ),
    ] {
        match decode_request(with(&bad).as_bytes()) {
            Err(e @ RequestError::Proprio(_)) => {
                assert!(e.to_string().contains(why), "{bad}: {e}")
            }
            other => panic!("{bad}: {other:?}"),
        }
    }
    // NaN is not JSON: the body is refused as invalid JSON, saying so.
    match decode_request(with("[NaN, 1]").as_bytes()) {
        Err(e @ RequestError::Json(_)) => assert!(e.to_string().contains("no NaN"), "{e}"),
        other => panic!("{other:?}"),
    }
}

#[test]
fn answers_round_trip() {
    let a = [0.5, -1.25, 3.0, 0.0, 1e-9, -0.0, 1.0];
    for enc in [false, true] {
        assert_eq!(decode_answer(encode_answer(&a, enc).as_bytes()).unwrap(), a);
    }
    assert_eq!(
        encode_action(&[1.0]).to_string(),
        r#"{"__numpy__":"AAAAAAAA8D8=","dtype":"<f8","shape":[1]}"#
    );
}

proptest! {
    #[test]
    fn arbitrary_bytes_never_panic(body in proptest::collection::vec(any::<u8>(), 0..512)) {
        let _ = decode_request(&body);
    }

    #[test]
    fn arbitrary_json_never_panics(v in json_value()) {
        let _ = decode_request(v.to_string().as_bytes());
        let wrapped = serde_json::json!({ "image": v.clone(), "instruction": "x" });
        let _ = decode_request(wrapped.to_string().as_bytes());
        let img = serde_json::json!({ "image": { "__numpy__": "AAAA", "dtype": "|u1", "shape": v.clone() }, "instruction": "x" });
        let _ = decode_request(img.to_string().as_bytes());
        let enc = serde_json::json!({ "encoded": v.to_string() });
        let _ = decode_request(enc.to_string().as_bytes());
        let p = serde_json::json!({ "image": { "__numpy__": "AAAA", "dtype": "|u1", "shape": [1, 1, 3] }, "instruction": "x", "proprio": v.clone() });
        let _ = decode_request(p.to_string().as_bytes());
        let pn = serde_json::json!({ "image": { "__numpy__": "AAAA", "dtype": "|u1", "shape": [1, 1, 3] }, "instruction": "x", "proprio": { "__numpy__": "AAAAAAAAAAA=", "dtype": "<f4", "shape": v.clone() } });
        let _ = decode_request(pn.to_string().as_bytes());
    }

    #[test]
    fn valid_requests_round_trip(
        h in 1usize..8, w in 1usize..8, seed in any::<u8>(),
        instruction in ".{0,40}", key in proptest::option::of("[a-z_]{1,12}"), encoded in any::<bool>(),
    ) {
        let pixels: Vec<u8> = (0..h * w * 3).map(|i| (i as u8).wrapping_mul(31) ^ seed).collect();
        let body = encode_request(h, w, &pixels, &instruction, key.as_deref(), encoded);
        let r = decode_request(body.as_bytes()).unwrap();
        prop_assert_eq!(r, ActRequest { height: h, width: w, pixels, instruction, unnorm_key: key, proprio: Vec::new(), encoded, session: Default::default() });
    }

    #[test]
    fn proprio_round_trips_bitwise(p in proptest::collection::vec(-1e30f32..1e30, 0..8), encoded in any::<bool>()) {
        let body = encode_request_with_proprio(2, 1, &[3; 6], "x", None, &p, encoded);
        let r = decode_request(body.as_bytes()).unwrap();
        prop_assert_eq!(r.proprio.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), p.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
    }

    #[test]
    fn truncated_or_mutated_requests_never_panic(cut in 0usize..200, flip in 0usize..200, byte in any::<u8>(), encoded in any::<bool>()) {
        let body = encode_request(3, 2, &[9; 18], "pick", Some("k"), encoded).into_bytes();
        let _ = decode_request(&body[..cut.min(body.len())]);
        let mut m = body.clone();
        let i = flip % m.len();
        m[i] = byte;
        let _ = decode_request(&m);
    }

    #[test]
    fn answers_round_trip_bitwise(a in proptest::collection::vec(any::<f64>(), 0..16), encoded in any::<bool>()) {
        let back = decode_answer(encode_answer(&a, encoded).as_bytes()).unwrap();
        prop_assert_eq!(back.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), a.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
    }
}

fn json_value() -> impl Strategy<Value = Value> {
    let leaf = prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::Bool),
        any::<i64>().prop_map(Value::from),
        any::<f64>().prop_map(Value::from),
        ".{0,12}".prop_map(Value::String),
        Just(Value::String("|u1".into())),
        Just(Value::String("AAAA".into())),
    ];
    leaf.prop_recursive(3, 24, 6, |inner| {
        prop_oneof![
            proptest::collection::vec(inner.clone(), 0..6).prop_map(Value::Array),
            proptest::collection::btree_map(
                prop_oneof![
                    Just("image".to_string()),
                    Just("instruction".to_string()),
                    Just("__numpy__".to_string()),
                    Just("dtype".to_string()),
                    Just("shape".to_string()),
                    Just("encoded".to_string()),
                    Just("unnorm_key".to_string()),
                    Just("proprio".to_string()),
                    "[a-z]{1,4}",
                ],
                inner,
                0..6
            )
            .prop_map(|m| Value::Object(m.into_iter().collect())),
        ]
    })
}
