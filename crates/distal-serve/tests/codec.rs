//! The codec against bytes written by `openpi_client.msgpack_numpy.packb`
//! (openpi-client 0.1.2, msgpack 1.2.4, numpy 1.26.4; the Python that made
//! each is in the comment above it), round trips of every dtype, and bad
//! input.

use distal_serve::codec::{self, CodecError, Dtype, Limits, Map, NdArray, Number, Scalar, Value};
use proptest::prelude::*;

fn hex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

fn map(entries: Vec<(&str, Value)>) -> Value {
    let mut m = Map::new();
    for (k, v) in entries {
        m.insert(k, v);
    }
    Value::Map(m)
}

fn dec(b: &[u8]) -> Result<Value, CodecError> {
    codec::decode(b, &Limits::default())
}

// {"actions": np.array([[0, 1], [2, 3]], dtype=np.float32)}
const F32_2X2: &str = "81a7616374696f6e7384c40b5f5f6e6461727261795f5fc3c40464617461c410000000000000803f0000004000004040c4056474797065a33c6634c4057368617065920202";
// {"img": np.arange(6, dtype=np.uint8).reshape(1, 2, 3)}
const U8_IMG: &str = "81a3696d6784c40b5f5f6e6461727261795f5fc3c40464617461c406000102030405c4056474797065a37c7531c405736861706593010203";
// {"x": np.int32(-3)}
const NPGENERIC_I32: &str =
    "81a17883c40d5f5f6e7067656e657269635f5fc3c40464617461fdc4056474797065a33c6934";
// {"b": np.array([True, False])}
const BOOL_ARR: &str = "81a16284c40b5f5f6e6461727261795f5fc3c40464617461c4020100c4056474797065a37c6231c40573686170659102";
// {"prompt": "hi", "n": 300, "neg": -5, "f": 0.25, "none": None, "t": (1, 2)}
const MIXED: &str =
    "86a670726f6d7074a26869a16ecd012ca36e6567fba166cb3fd0000000000000a46e6f6e65c0a174920102";
// {"h": np.array([1.0, -2.0], dtype=">f2")}
const F16_BE: &str = "81a16884c40b5f5f6e6461727261795f5fc3c40464617461c4043c00c000c4056474797065a33e6632c40573686170659102";

#[test]
fn encodes_exactly_as_the_python_packer() {
    let cases = [
        (
            F32_2X2,
            map(vec![(
                "actions",
                Value::Array(NdArray::from_f32(vec![2, 2], &[0.0, 1.0, 2.0, 3.0]).unwrap()),
            )]),
        ),
        (
            U8_IMG,
            map(vec![(
                "img",
                Value::Array(NdArray::from_u8(vec![1, 2, 3], (0..6).collect()).unwrap()),
            )]),
        ),
        (
            NPGENERIC_I32,
            map(vec![(
                "x",
                Value::Scalar(Scalar {
                    dtype: Dtype::I32,
                    value: Number::Int(-3),
                }),
            )]),
        ),
        (
            BOOL_ARR,
            map(vec![(
                "b",
                Value::Array(NdArray::new(Dtype::Bool, vec![2], vec![1, 0]).unwrap()),
            )]),
        ),
        (
            MIXED,
            map(vec![
                ("prompt", Value::Str("hi".into())),
                ("n", Value::Int(300)),
                ("neg", Value::Int(-5)),
                ("f", Value::Float(0.25)),
                ("none", Value::Nil),
                ("t", Value::List(vec![Value::Int(1), Value::Int(2)])),
            ]),
        ),
    ];
    for (bytes, value) in cases {
        assert_eq!(codec::encode(&value), hex(bytes), "encoding {value:?}");
        assert_eq!(dec(&hex(bytes)).unwrap(), value, "decoding {bytes}");
    }
}

#[test]
fn big_endian_half_floats_decode_and_re_encode() {
    let v = dec(&hex(F16_BE)).unwrap();
    let a = v.as_map().unwrap().get("h").unwrap().as_array().unwrap();
    assert_eq!(a.dtype(), Dtype::F16);
    assert!(a.big_endian());
    assert_eq!(a.dtype_str(), ">f2");
    assert_eq!(a.to_f32().unwrap(), vec![1.0, -2.0]);
    assert_eq!(codec::encode(&v), hex(F16_BE));
}

#[test]
fn every_dtype_round_trips_with_its_values() {
    let cases: Vec<(Dtype, Vec<u8>, Vec<f64>)> = vec![
        (Dtype::Bool, vec![0, 1, 1], vec![0.0, 1.0, 1.0]),
        (Dtype::U8, vec![0, 7, 255], vec![0.0, 7.0, 255.0]),
        (Dtype::I8, vec![0, 0x80, 0xff], vec![0.0, -128.0, -1.0]),
        (
            Dtype::U16,
            [1u16, 65535, 2]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
            vec![1.0, 65535.0, 2.0],
        ),
        (
            Dtype::I16,
            [-1i16, 300, 2]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
            vec![-1.0, 300.0, 2.0],
        ),
        (
            Dtype::U32,
            [4_000_000_000u32, 0, 1]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
            vec![4e9, 0.0, 1.0],
        ),
        (
            Dtype::I32,
            [-7i32, 0, 1 << 30]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
            vec![-7.0, 0.0, (1u64 << 30) as f64],
        ),
        (
            Dtype::U64,
            [1u64 << 40, 0, 3]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
            vec![(1u64 << 40) as f64, 0.0, 3.0],
        ),
        (
            Dtype::I64,
            [-(1i64 << 40), 0, 3]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
            vec![-((1u64 << 40) as f64), 0.0, 3.0],
        ),
        (
            Dtype::F16,
            [0.5f32, -3.0, 1024.0]
                .iter()
                .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
                .collect(),
            vec![0.5, -3.0, 1024.0],
        ),
        (
            Dtype::F32,
            [0.1f32, -2.5, 1e30]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
            vec![f64::from(0.1f32), -2.5, f64::from(1e30f32)],
        ),
        (
            Dtype::F64,
            [0.1f64, -2.5, 1e300]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
            vec![0.1, -2.5, 1e300],
        ),
    ];
    for (dt, data, want) in cases {
        let a = NdArray::new(dt, vec![3, 1], data).unwrap();
        let v = map(vec![("a", Value::Array(a.clone()))]);
        let back = dec(&codec::encode(&v)).unwrap();
        let b = back.as_map().unwrap().get("a").unwrap().as_array().unwrap();
        assert_eq!(b, &a, "{dt}");
        assert_eq!(b.to_f64(), want, "{dt}");
        assert_eq!(Dtype::parse(dt.numpy_str()).unwrap(), (dt, false));
    }
}

#[test]
fn numpy_scalars_of_every_kind() {
    for (dt, n) in [
        (Dtype::Bool, Number::Bool(true)),
        (Dtype::U64, Number::UInt(u64::MAX)),
        (Dtype::I8, Number::Int(-1)),
        (Dtype::F32, Number::Float(0.5)),
    ] {
        let v = map(vec![(
            "s",
            Value::Scalar(Scalar {
                dtype: dt,
                value: n,
            }),
        )]);
        assert_eq!(dec(&codec::encode(&v)).unwrap(), v);
    }
}

fn ndarray_bytes(dtype: &str, shape: &[u64], data: &[u8]) -> Vec<u8> {
    // Built by hand through rmpv so malformed arrays can be written.
    use rmpv::Value as V;
    let v = V::Map(vec![(
        V::from("a"),
        V::Map(vec![
            (V::Binary(b"__ndarray__".to_vec()), V::Boolean(true)),
            (V::Binary(b"data".to_vec()), V::Binary(data.to_vec())),
            (V::Binary(b"dtype".to_vec()), V::from(dtype)),
            (
                V::Binary(b"shape".to_vec()),
                V::Array(shape.iter().map(|&d| V::from(d)).collect()),
            ),
        ]),
    )]);
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, &v).unwrap();
    out
}

#[test]
fn bad_input_gives_clear_errors() {
    let good = hex(F32_2X2);
    // Truncated.
    let e = dec(&good[..good.len() - 3]).unwrap_err();
    assert!(matches!(e, CodecError::Msgpack(_)), "{e}");
    // Trailing bytes.
    let mut t = good.clone();
    t.push(0xc0);
    assert_eq!(dec(&t).unwrap_err(), CodecError::Trailing(1));
    // Empty and garbage.
    assert!(matches!(dec(&[]).unwrap_err(), CodecError::Msgpack(_)));
    assert!(matches!(
        dec(&[0x92, 0x01]).unwrap_err(),
        CodecError::Msgpack(_)
    ));
    // Wrong dtype.
    let e = dec(&ndarray_bytes("<c8", &[1], &[0; 8])).unwrap_err();
    assert!(e.to_string().contains("dtype \"<c8\""), "{e}");
    let e = dec(&ndarray_bytes("|O", &[1], &[0; 8])).unwrap_err();
    assert!(e.to_string().contains("dtype"), "{e}");
    // Data that does not fill the shape.
    let e = dec(&ndarray_bytes("<f4", &[2, 2], &[0; 12])).unwrap_err();
    assert!(e.to_string().contains("needs 16"), "{e}");
    // A shape whose product overflows.
    let e = dec(&ndarray_bytes("<f4", &[u64::MAX, 2], &[0; 8])).unwrap_err();
    assert!(e.to_string().contains("overflows"), "{e}");
    // Over the array limit.
    let small = Limits {
        max_array_bytes: 8,
        ..Limits::default()
    };
    let e = codec::decode(&ndarray_bytes("<f4", &[4], &[0; 16]), &small).unwrap_err();
    assert_eq!(e, CodecError::TooLarge { bytes: 16, max: 8 });
    // A non-string key: {1: 2}.
    assert!(matches!(
        dec(&[0x81, 0x01, 0x02]).unwrap_err(),
        CodecError::Key(_)
    ));
    // Nesting deeper than the limit: 100 nested one-element lists.
    let mut deep = vec![0x91u8; 100];
    deep.push(0xc0);
    assert_eq!(dec(&deep).unwrap_err(), CodecError::TooDeep { max: 32 });
    // An ext type.
    assert_eq!(dec(&[0xd4, 0x01, 0x00]).unwrap_err(), CodecError::Ext);
    // A list claiming 2^32-1 elements with none present: no huge allocation.
    assert!(matches!(
        dec(&[0xdd, 0xff, 0xff, 0xff, 0xff]).unwrap_err(),
        CodecError::Msgpack(_)
    ));
}

/// `levels` nested one-entry maps under `key` (a msgpack bin or str
/// header with its bytes), the innermost holding `leaf`.
fn nested_maps(levels: usize, key: &[u8], leaf: &[u8]) -> Vec<u8> {
    let mut b = Vec::new();
    for _ in 0..levels {
        b.push(0x81);
        b.extend_from_slice(key);
    }
    b.extend_from_slice(leaf);
    b
}

#[test]
fn the_depth_limit_counts_levels_whatever_the_keys() {
    let limits = Limits::default();
    let array = ndarray_bytes("<f4", &[1], &[0; 4]);
    for key in [&[0xc5, 0, 0][..], &[0xa0][..], &[0xa1, b'k'][..]] {
        // `max_depth` levels of maps decode, with a plain leaf or with
        // `{"a": array}` (two levels, the array being a map), and so do
        // their re-encodings (keys as str).
        for (levels, leaf) in [
            (limits.max_depth, &[0x00][..]),
            (limits.max_depth - 2, &array),
        ] {
            let v = dec(&nested_maps(levels, key, leaf)).unwrap();
            assert_eq!(dec(&codec::encode(&v)).unwrap(), v, "key {key:?}");
        }
        // One more level is refused, with the same error either way.
        for (levels, leaf) in [
            (limits.max_depth + 1, &[0x00][..]),
            (limits.max_depth - 1, &array),
        ] {
            assert_eq!(
                dec(&nested_maps(levels, key, leaf)).unwrap_err(),
                CodecError::TooDeep { max: 32 },
                "key {key:?}"
            );
        }
    }
    // The fuzzer's find (2026-12-14): 15 maps under empty bin keys decoded,
    // but their re-encoding with str keys went over rmpv's depth budget.
    let found = nested_maps(15, &[0xc5, 0, 0], &[0x00]);
    let fuzz = Limits {
        max_depth: 32,
        max_array_bytes: 1 << 20,
    };
    let v = codec::decode(&found, &fuzz).unwrap();
    assert_eq!(codec::decode(&codec::encode(&v), &fuzz).unwrap(), v);
}

/// Every array in `v`, depth first.
fn arrays(v: &Value, out: &mut Vec<NdArray>) {
    match v {
        Value::Array(a) => out.push(a.clone()),
        Value::List(items) => items.iter().for_each(|x| arrays(x, out)),
        Value::Map(m) => m.iter().for_each(|(_, x)| arrays(x, out)),
        _ => {}
    }
}

#[test]
fn decode_bytes_shares_the_frame_and_equals_decode() {
    for case in [F32_2X2, U8_IMG, BOOL_ARR, F16_BE] {
        let frame = codec::Bytes::from(hex(case));
        let shared = codec::decode_bytes(&frame, &Limits::default()).unwrap();
        assert_eq!(shared, dec(&frame).unwrap(), "{case}");
        let mut found = Vec::new();
        arrays(&shared, &mut found);
        assert_eq!(found.len(), 1, "{case}");
        // The array's bytes lie inside the frame: no copy was made.
        let (lo, hi) = (
            frame.as_ptr() as usize,
            frame.as_ptr() as usize + frame.len(),
        );
        let d = found[0].data();
        let p = d.as_ptr() as usize;
        assert!(
            lo <= p && p + d.len() <= hi,
            "{case}: data not in the frame"
        );
    }
    // The decoded value outlives the frame handle it came from.
    let v = codec::decode_bytes(&codec::Bytes::from(hex(U8_IMG)), &Limits::default()).unwrap();
    let a = v.as_map().unwrap().get("img").unwrap().as_array().unwrap();
    assert_eq!(a.data(), &[0, 1, 2, 3, 4, 5]);
}

fn arb_value() -> impl Strategy<Value = Value> {
    let leaf = prop_oneof![
        Just(Value::Nil),
        any::<bool>().prop_map(Value::Bool),
        any::<i64>().prop_map(Value::Int),
        (i64::MAX as u64 + 1..=u64::MAX).prop_map(Value::UInt),
        any::<f64>()
            .prop_filter("NaN is not equal to itself", |f| !f.is_nan())
            .prop_map(Value::Float),
        ".{0,12}".prop_map(Value::Str),
        proptest::collection::vec(any::<u8>(), 0..16).prop_map(Value::Bin),
        (0usize..12, proptest::collection::vec(0usize..4, 0..3)).prop_map(|(d, shape)| {
            let dt = Dtype::ALL[d];
            let n: usize = shape.iter().product();
            let data: Vec<u8> = (0..n * dt.itemsize())
                .map(|i| (i * 37 % 251) as u8)
                .collect();
            Value::Array(NdArray::new(dt, shape, data).unwrap())
        }),
    ];
    leaf.prop_recursive(4, 32, 6, |inner| {
        prop_oneof![
            proptest::collection::vec(inner.clone(), 0..6).prop_map(Value::List),
            proptest::collection::vec(("[a-z/_]{1,10}", inner), 0..6).prop_map(|kv| {
                let mut m = Map::new();
                for (k, v) in kv {
                    m.insert(k, v);
                }
                Value::Map(m)
            }),
        ]
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn random_values_round_trip(v in arb_value()) {
        let bytes = codec::encode(&v);
        prop_assert_eq!(codec::decode_bytes(&codec::Bytes::from(bytes.clone()), &Limits::default()).unwrap(), v.clone());
        prop_assert_eq!(dec(&bytes).unwrap(), v);
    }

    /// The randomized stand-in for a fuzzer: arbitrary bytes, and valid
    /// messages with bytes flipped or cut, never panic the decoder.
    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
        let _ = dec(&bytes);
    }

    #[test]
    fn mutated_messages_never_panic(v in arb_value(), flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..6), cut in any::<usize>()) {
        let mut b = codec::encode(&v);
        for (i, x) in flips {
            if !b.is_empty() {
                let n = b.len();
                b[i % n] ^= x;
            }
        }
        let n = b.len();
        b.truncate(cut % (n + 1));
        let _ = dec(&b);
    }
}
