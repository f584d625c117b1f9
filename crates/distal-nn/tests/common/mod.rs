//! Helpers shared by the parity tests against the Python references.

use candle_core::{DType, Tensor};

/// Elementwise relative error of `got` against the reference `want`:
/// `|got − want| ≤ tol·(|want| + 0.01·max|want|)` must hold everywhere (the
/// floor keeps entries near zero from dominating). Panics naming `what`
/// with the worst error.
pub fn assert_close(got: &Tensor, want: &Tensor, tol: f32, what: &str) {
    assert_eq!(got.dims(), want.dims(), "{what}: shape");
    let flat = |t: &Tensor| {
        t.to_dtype(DType::F32)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1::<f32>())
            .unwrap()
    };
    let (g, w) = (flat(got), flat(want));
    let scale = w.iter().fold(0f32, |m, x| m.max(x.abs()));
    let worst = g
        .iter()
        .zip(&w)
        .map(|(a, b)| (a - b).abs() / (b.abs() + 0.01 * scale))
        .fold(0f32, f32::max);
    assert!(worst <= tol, "{what}: relative error {worst:e} > {tol:e}");
}
