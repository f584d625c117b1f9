//! The msgpack-numpy decoder on arbitrary bytes: it must never panic, and
//! whatever it accepts must re-encode to bytes that decode to the same
//! encoding (the codec is a fixed point after one round).
#![no_main]

#[allow(dead_code)]
#[path = "../../src/codec.rs"]
mod codec;

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let limits = codec::Limits {
        max_depth: 32,
        max_array_bytes: 1 << 20,
    };
    if let Ok(v) = codec::decode(data, &limits) {
        let once = codec::encode(&v);
        let back = codec::decode(&once, &limits).expect("re-encoded bytes must decode");
        assert_eq!(codec::encode(&back), once, "encoding is not stable");
    }
});
