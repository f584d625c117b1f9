//! GEMM rate of the exact kNN's candidate product by block shape: one
//! thread multiplies a block of `queries` rows by 100 000 rows of dimension
//! `dim` (default 1152, the benchmark's anchor; 64 is the PCA bound's), as
//! faer products over `cols` rows at a time
//! into one wide row-major output, which is what `knn::kernel::gemm_abt`
//! does. Run two at once to see both cores of a 2-core machine loaded.
//!
//! ```sh
//! cargo run --release -p distal-core --example gemm_shapes -- 83 100000   # before: one product
//! cargo run --release -p distal-core --example gemm_shapes -- 256 1024    # the full path's blocks
//! ```
//!
//! docs/PERFORMANCE.md ("The GEMM's shape") records what it measured.

use faer::{Accum, MatMut, MatRef, Par, linalg::matmul::matmul};
use std::time::Instant;

const N: usize = 100_000;
const REPEATS: usize = 3;

fn arg(i: usize, default: usize) -> usize {
    match std::env::args().nth(i) {
        None => default,
        Some(s) => match s.parse() {
            Ok(v) if v > 0 => v,
            _ => {
                eprintln!(
                    "usage: gemm_shapes [QUERIES (1..=4096)] [COLS (≥ 1)] [DIM (≥ 1)]; got `{s}`"
                );
                std::process::exit(2);
            }
        },
    }
}

fn main() {
    let m = arg(1, 83).min(4096);
    let cols = arg(2, N).min(N);
    let d = arg(3, 1152);
    // Values in [-0.5, 0.5): the rate does not depend on them.
    let fill = |len: usize, mul: usize| -> Vec<f32> {
        (0..len)
            .map(|i| (i.wrapping_mul(mul) % 1000) as f32 / 1000.0 - 0.5)
            .collect()
    };
    let x = fill(N * d, 2_654_435_761);
    let q = fill(m * d, 40_503);
    let mut dst = vec![0f32; m * N];
    let t = Instant::now();
    for _ in 0..REPEATS {
        let a = MatRef::from_row_major_slice(&q, m, d);
        let mut c = MatMut::from_row_major_slice_mut(&mut dst, m, N);
        for start in (0..N).step_by(cols) {
            let nn = cols.min(N - start);
            let b = MatRef::from_column_major_slice(&x[start * d..(start + nn) * d], d, nn);
            matmul(
                c.as_mut().subcols_mut(start, nn),
                Accum::Replace,
                a,
                b,
                1.0f32,
                Par::Seq,
            );
        }
    }
    let s = t.elapsed().as_secs_f64() / REPEATS as f64;
    let gflops = 2.0 * (m * N * d) as f64 / s / 1e9;
    println!(
        "queries {m}, dimension {d}, {cols} rows per product: {s:.3} s, {gflops:.1} GFLOP/s (one thread)"
    );
}
