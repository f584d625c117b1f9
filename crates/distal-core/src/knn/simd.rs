//! Runtime-dispatched SIMD kernels of the exact search's own loops.
//!
//! The candidate GEMMs are faer's (which dispatches on the CPU by itself);
//! the loops around them are distal's: turning dot products into lower
//! bounds, the filter scans of the two-round refine (`knn/kernel.rs`), and
//! the exact f64 rescoring. Compiled for baseline x86-64 they run in SSE2. This
//! module compiles them again for two x86-64 microarchitecture levels with
//! [`pulp`], and picks one at run time:
//!
//! | kernel | instructions | pulp token |
//! |---|---|---|
//! | `scalar` | baseline (SSE2 on x86-64): the reference | – |
//! | `v3` | AVX2 + FMA (x86-64-v3) | [`pulp::x86::V3`] |
//! | `v4` | AVX-512 F/BW/CD/DQ/VL (x86-64-v4) | [`pulp::x86::V4`] |
//!
//! Every kernel gives bit-identical results: the same f32/f64 operations on
//! the same operands in the same order, only several lanes at a time (no
//! FMA contraction, no reassociation; the f64 rescoring keeps the reference's
//! eight partial sums and their final combination tree). The filter scans
//! test 32 lower bounds at a time against the *current* threshold and then
//! re-test every flagged row exactly as the reference does; since the
//! thresholds only shrink, a row the vector test skips is one the reference
//! skips too. So the rows rescored, their order, the k returned and the
//! counters are the same.
//!
//! The choice: [`DISTAL_KNN_KERNEL`](KERNEL_ENV) = `auto` (default: the best
//! the CPU has), `scalar`, `v3` or `v4`; a kernel the CPU lacks is an error,
//! not a silent fallback. [`kernel_info`] reports the choice and the CPU
//! features detected.

use serde::{Deserialize, Serialize};

use crate::error::{Result, invalid};

/// The environment variable that selects the kernel: `auto` (default),
/// `scalar`, `v3` or `v4`.
pub const KERNEL_ENV: &str = "DISTAL_KNN_KERNEL";

/// A kernel set of the exact search (see the module docs of `knn::simd`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kernel {
    /// Baseline code, the reference (SSE2 on x86-64).
    Scalar,
    /// AVX2 + FMA (x86-64-v3).
    V3,
    /// AVX-512 F/BW/CD/DQ/VL (x86-64-v4).
    V4,
}

impl Kernel {
    /// Every kernel distal has, best last.
    pub const ALL: [Kernel; 3] = [Kernel::Scalar, Kernel::V3, Kernel::V4];

    /// Its name, as `DISTAL_KNN_KERNEL` spells it.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Scalar => "scalar",
            Kernel::V3 => "v3",
            Kernel::V4 => "v4",
        }
    }

    /// What it needs of the CPU.
    pub fn requires(self) -> &'static str {
        match self {
            Kernel::Scalar => "nothing beyond the build target",
            Kernel::V3 => "x86-64 with AVX2 and FMA",
            Kernel::V4 => "x86-64 with AVX-512 F, BW, CD, DQ and VL",
        }
    }

    /// Whether this CPU (and this build) can run it.
    pub fn is_supported(self) -> bool {
        Arch::new(self).is_some()
    }

    /// The kernels this CPU can run, scalar first.
    pub fn supported() -> Vec<Kernel> {
        Kernel::ALL
            .into_iter()
            .filter(|k| k.is_supported())
            .collect()
    }

    /// The best kernel this CPU can run (what `auto` selects).
    pub fn best() -> Kernel {
        *Kernel::supported()
            .last()
            .expect("the scalar kernel is always supported")
    }

    /// Resolves a `DISTAL_KNN_KERNEL` value (`auto`, `scalar`, `v3` or
    /// `v4`; surrounding spaces and case are ignored) to a kernel this CPU
    /// can run. An unknown name, or a kernel the CPU lacks, is an error that
    /// names the variable and the kernels this CPU supports.
    pub fn from_request(value: &str) -> Result<Kernel> {
        let v = value.trim().to_ascii_lowercase();
        let supported = supported_list();
        let kernel = match v.as_str() {
            "auto" | "" => return Ok(Kernel::best()),
            "scalar" => Kernel::Scalar,
            "v3" => Kernel::V3,
            "v4" => Kernel::V4,
            _ => {
                return Err(invalid(format!(
                    "{KERNEL_ENV}={value:?}: unknown kNN kernel (expected auto, scalar, v3 or v4); \
                     this CPU supports: {supported}"
                )));
            }
        };
        if !kernel.is_supported() {
            return Err(invalid(format!(
                "{KERNEL_ENV}={value:?}: this CPU cannot run the {} kernel (it needs {}); \
                 this CPU supports: {supported}",
                kernel.name(),
                kernel.requires()
            )));
        }
        Ok(kernel)
    }

    /// The process-wide choice: `DISTAL_KNN_KERNEL` if set, else `auto`.
    pub fn from_env() -> Result<Kernel> {
        match std::env::var(KERNEL_ENV) {
            Ok(v) => Kernel::from_request(&v),
            Err(std::env::VarError::NotPresent) => Ok(Kernel::best()),
            Err(std::env::VarError::NotUnicode(v)) => Err(invalid(format!(
                "{KERNEL_ENV}={v:?} is not valid UTF-8 (expected auto, scalar, v3 or v4); \
                 this CPU supports: {}",
                supported_list()
            ))),
        }
    }
}

impl std::fmt::Display for Kernel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The kernels this CPU can run, as `scalar, v3, …` (for error messages).
pub(crate) fn supported_list() -> String {
    Kernel::supported()
        .iter()
        .map(|k| k.name())
        .collect::<Vec<_>>()
        .join(", ")
}

/// The kernel selection of this process, for logs and benchmark reports.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct KernelInfo {
    /// The kernel searches use (`DISTAL_KNN_KERNEL`, or the best supported).
    pub selected: Kernel,
    /// The value of `DISTAL_KNN_KERNEL` (`auto` when unset).
    pub requested: String,
    /// The kernels this CPU can run.
    pub supported: Vec<Kernel>,
    /// The CPU features detected at run time that matter to the kernels
    /// (and to the GEMM: faer picks AVX-512 or AVX2 on its own).
    pub cpu_flags: Vec<&'static str>,
}

impl std::fmt::Display for KernelInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let names: Vec<&str> = self.supported.iter().map(|k| k.name()).collect();
        write!(
            f,
            "kNN kernel {} ({KERNEL_ENV}={}; this CPU supports {}; CPU flags: {})",
            self.selected,
            self.requested,
            names.join(", "),
            if self.cpu_flags.is_empty() {
                "none detected".to_string()
            } else {
                self.cpu_flags.join(" ")
            }
        )
    }
}

/// The kernel this process's searches use and the CPU features detected.
/// Errors as [`Kernel::from_env`] does on a bad `DISTAL_KNN_KERNEL`.
pub fn kernel_info() -> Result<KernelInfo> {
    let requested = match std::env::var(KERNEL_ENV) {
        Ok(v) => v,
        Err(std::env::VarError::NotPresent) => "auto".to_string(),
        Err(std::env::VarError::NotUnicode(v)) => v.to_string_lossy().into_owned(),
    };
    Ok(KernelInfo {
        selected: Kernel::from_env()?,
        requested,
        supported: Kernel::supported(),
        cpu_flags: cpu_flags(),
    })
}

/// The CPU's model name (Linux: the first `model name` of /proc/cpuinfo),
/// if it can be read.
pub fn cpu_model() -> Option<String> {
    let s = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    s.lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.split_once(':'))
        .map(|(_, v)| v.trim().to_string())
}

/// The SIMD-relevant CPU features detected at run time.
pub fn cpu_flags() -> Vec<&'static str> {
    #[cfg(target_arch = "x86_64")]
    {
        let mut v = Vec::new();
        macro_rules! probe {
            ($($f:tt),*) => {$(
                if std::arch::is_x86_feature_detected!($f) {
                    v.push($f);
                }
            )*};
        }
        probe!(
            "sse2",
            "sse4.2",
            "avx",
            "avx2",
            "fma",
            "f16c",
            "avx512f",
            "avx512bw",
            "avx512cd",
            "avx512dq",
            "avx512vl",
            "avx512vnni",
            "avx512bf16",
            "avx512fp16"
        );
        // AMX ("amx-tile", "amx-bf16") is left out: detecting it through
        // `is_x86_feature_detected!` is still unstable (x86_amx_intrinsics)
        // in Rust 1.95, and no kernel here uses it.
        v
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        Vec::new()
    }
}

/// A kernel resolved on this CPU, holding pulp's proof that its
/// instructions are available.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Arch {
    Scalar,
    #[cfg(target_arch = "x86_64")]
    V3(pulp::x86::V3),
    #[cfg(target_arch = "x86_64")]
    V4(pulp::x86::V4),
}

impl Arch {
    /// The kernel's token, if this CPU has its instructions.
    pub(crate) fn new(kernel: Kernel) -> Option<Arch> {
        match kernel {
            Kernel::Scalar => Some(Arch::Scalar),
            #[cfg(target_arch = "x86_64")]
            Kernel::V3 => pulp::x86::V3::try_new().map(Arch::V3),
            #[cfg(target_arch = "x86_64")]
            Kernel::V4 => pulp::x86::V4::try_new().map(Arch::V4),
            #[cfg(not(target_arch = "x86_64"))]
            _ => None,
        }
    }
}

/// The vector operations the dispatched loops are written in, for one
/// instruction set. Each is bit-identical to the scalar reference.
pub(crate) trait Lanes: Copy {
    /// `Σ (a_i − b_i)²` in f64, exactly as [`super::kernel::sq_dist_f64`].
    fn sq_dist(self, a: &[f32], b: &[f32]) -> f64;
    /// Bit `i` set iff `v[i] <= t` (IEEE: false for NaN).
    fn mask_le(self, v: &[f32; 32], t: f32) -> u32;
    /// Bit `i` set iff `v[i] < t` (IEEE: false for NaN).
    fn mask_lt(self, v: &[f32; 32], t: f32) -> u32;
    /// One row of [`super::kernel::dots_to_lower_bounds`].
    fn bounds_row(self, row: &mut [f32], q: RowScalars, x: BoundCols<'_>, coeff: f32);
}

/// The query's terms of one lower-bound row.
#[derive(Clone, Copy)]
pub(crate) struct RowScalars {
    pub norm2: f32,
    pub scale: f32,
    /// The residual norm ρ_q, on the PCA path.
    pub rho: Option<f32>,
}

/// The indexed rows' terms of the lower bounds (each of length N).
#[derive(Clone, Copy)]
pub(crate) struct BoundCols<'a> {
    pub norm2: &'a [f32],
    pub scale: &'a [f32],
    /// Residual norms ρ_x, on the PCA path.
    pub rho: Option<&'a [f32]>,
}

/// The reference expression of one lower bound (shared by every kernel's
/// tail, and the definition the vector bodies reproduce lane by lane).
#[inline(always)]
pub(crate) fn bound_one(
    g: f32,
    qn: f32,
    xn: f32,
    qs: f32,
    xs: f32,
    dr: Option<f32>,
    coeff: f32,
) -> f32 {
    let s = qs + xs;
    match dr {
        None => (qn + xn) - 2.0 * g - coeff * s * s,
        Some(dr) => (qn + xn) - 2.0 * g + dr * dr - coeff * s * s,
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use core::arch::x86_64::{__m256, __m256d, __m512, __m512d, _CMP_LE_OQ, _CMP_LT_OQ};

    use pulp::bytemuck::cast;
    use pulp::x86::{V3, V4};
    use pulp::{Simd, as_arrays};

    use super::{BoundCols, Lanes, RowScalars, bound_one};

    /// The eight partial sums' combination tree of the reference.
    #[inline(always)]
    fn combine8(a: [f64; 8]) -> f64 {
        ((a[0] + a[4]) + (a[1] + a[5])) + ((a[2] + a[6]) + (a[3] + a[7]))
    }

    /// The reference's tail: the last `d mod 8` terms, added one by one.
    #[inline(always)]
    fn tail(mut s: f64, a: &[f32], b: &[f32]) -> f64 {
        for (x, y) in a.iter().zip(b) {
            let t = f64::from(*x) - f64::from(*y);
            s += t * t;
        }
        s
    }

    /// One lower-bound row in pulp's portable vectors (`S::f32s`: 8 lanes
    /// on V3, 16 on V4), lane by lane the expression of [`bound_one`]:
    /// `((qn + xn) − 2g [+ dr·dr]) − (coeff·s)·s`, `s = qs + xs`.
    #[inline(always)]
    fn bounds_row_simd<S: Simd>(
        simd: S,
        row: &mut [f32],
        q: RowScalars,
        x: BoundCols<'_>,
        coeff: f32,
    ) {
        let n = row.len();
        let (xn, xs) = (&x.norm2[..n], &x.scale[..n]);
        let (gh, gt) = S::as_mut_simd_f32s(row);
        let (nh, nt) = S::as_simd_f32s(xn);
        let (sh, st) = S::as_simd_f32s(xs);
        let qn = simd.splat_f32s(q.norm2);
        let qs = simd.splat_f32s(q.scale);
        let two = simd.splat_f32s(2.0);
        let c = simd.splat_f32s(coeff);
        match (q.rho, x.rho) {
            (Some(qr), Some(xr)) => {
                let (rh, rt) = S::as_simd_f32s(&xr[..n]);
                let qrv = simd.splat_f32s(qr);
                for (((g, &xn), &xs), &xr) in gh.iter_mut().zip(nh).zip(sh).zip(rh) {
                    let s = simd.add_f32s(qs, xs);
                    let dr = simd.sub_f32s(qrv, xr);
                    let t = simd.sub_f32s(simd.add_f32s(qn, xn), simd.mul_f32s(two, *g));
                    let t = simd.add_f32s(t, simd.mul_f32s(dr, dr));
                    *g = simd.sub_f32s(t, simd.mul_f32s(simd.mul_f32s(c, s), s));
                }
                for (((g, &xn), &xs), &xr) in gt.iter_mut().zip(nt).zip(st).zip(rt) {
                    *g = bound_one(*g, q.norm2, xn, q.scale, xs, Some(qr - xr), coeff);
                }
            }
            _ => {
                for ((g, &xn), &xs) in gh.iter_mut().zip(nh).zip(sh) {
                    let s = simd.add_f32s(qs, xs);
                    let t = simd.sub_f32s(simd.add_f32s(qn, xn), simd.mul_f32s(two, *g));
                    *g = simd.sub_f32s(t, simd.mul_f32s(simd.mul_f32s(c, s), s));
                }
                for ((g, &xn), &xs) in gt.iter_mut().zip(nt).zip(st) {
                    *g = bound_one(*g, q.norm2, xn, q.scale, xs, None, coeff);
                }
            }
        }
    }

    /// The bit mask of the 32 lanes of `v` that compare by `P` (an AVX
    /// comparison predicate) against `t`, lane `i` in bit `i`.
    #[inline(always)]
    fn mask_cmp<const P: i32>(s: V3, v: &[f32; 32], t: f32) -> u32 {
        let avx = s.avx;
        let tv = avx._mm256_set1_ps(t);
        let (c, _) = as_arrays::<8, f32>(v);
        let mut m = 0u32;
        for (i, c) in c.iter().enumerate() {
            let c: __m256 = cast(*c);
            let bits = avx._mm256_movemask_ps(avx._mm256_cmp_ps::<P>(c, tv));
            m |= (bits as u32) << (8 * i);
        }
        m
    }

    /// [`mask_cmp`] with AVX-512's mask registers (two 16-lane halves).
    #[inline(always)]
    fn mask_cmp_512<const P: i32>(s: V4, v: &[f32; 32], t: f32) -> u32 {
        let f = s.avx512f;
        let tv = f._mm512_set1_ps(t);
        let (c, _) = as_arrays::<16, f32>(v);
        let lo: __m512 = cast(c[0]);
        let hi: __m512 = cast(c[1]);
        let ml = f._mm512_cmp_ps_mask::<P>(lo, tv);
        let mh = f._mm512_cmp_ps_mask::<P>(hi, tv);
        u32::from(ml) | (u32::from(mh) << 16)
    }

    impl Lanes for V3 {
        #[inline(always)]
        fn sq_dist(self, a: &[f32], b: &[f32]) -> f64 {
            let avx = self.avx;
            let (ca, ra) = as_arrays::<8, f32>(a);
            let (cb, rb) = as_arrays::<8, f32>(b);
            // Lanes 0–3 hold the reference's acc[0..4], lanes 4–7 acc[4..8].
            let mut lo = avx._mm256_setzero_pd();
            let mut hi = lo;
            for (x, y) in ca.iter().zip(cb) {
                let (x, y): (__m256, __m256) = (cast(*x), cast(*y));
                let xl = avx._mm256_cvtps_pd(avx._mm256_castps256_ps128(x));
                let yl = avx._mm256_cvtps_pd(avx._mm256_castps256_ps128(y));
                let xh = avx._mm256_cvtps_pd(avx._mm256_extractf128_ps::<1>(x));
                let yh = avx._mm256_cvtps_pd(avx._mm256_extractf128_ps::<1>(y));
                let tl = avx._mm256_sub_pd(xl, yl);
                let th = avx._mm256_sub_pd(xh, yh);
                lo = avx._mm256_add_pd(lo, avx._mm256_mul_pd(tl, tl));
                hi = avx._mm256_add_pd(hi, avx._mm256_mul_pd(th, th));
            }
            let lo: [f64; 4] = cast::<__m256d, _>(lo);
            let hi: [f64; 4] = cast::<__m256d, _>(hi);
            let acc = [lo[0], lo[1], lo[2], lo[3], hi[0], hi[1], hi[2], hi[3]];
            tail(combine8(acc), ra, rb)
        }

        #[inline(always)]
        fn mask_le(self, v: &[f32; 32], t: f32) -> u32 {
            mask_cmp::<_CMP_LE_OQ>(self, v, t)
        }

        #[inline(always)]
        fn mask_lt(self, v: &[f32; 32], t: f32) -> u32 {
            mask_cmp::<_CMP_LT_OQ>(self, v, t)
        }

        #[inline(always)]
        fn bounds_row(self, row: &mut [f32], q: RowScalars, x: BoundCols<'_>, coeff: f32) {
            bounds_row_simd(self, row, q, x, coeff);
        }
    }

    impl Lanes for V4 {
        #[inline(always)]
        fn sq_dist(self, a: &[f32], b: &[f32]) -> f64 {
            let f = self.avx512f;
            let (ca, ra) = as_arrays::<8, f32>(a);
            let (cb, rb) = as_arrays::<8, f32>(b);
            // Lane i holds the reference's acc[i].
            let mut acc = f._mm512_setzero_pd();
            for (x, y) in ca.iter().zip(cb) {
                let (x, y): (__m256, __m256) = (cast(*x), cast(*y));
                let t = f._mm512_sub_pd(f._mm512_cvtps_pd(x), f._mm512_cvtps_pd(y));
                acc = f._mm512_add_pd(acc, f._mm512_mul_pd(t, t));
            }
            tail(combine8(cast::<__m512d, [f64; 8]>(acc)), ra, rb)
        }

        #[inline(always)]
        fn mask_le(self, v: &[f32; 32], t: f32) -> u32 {
            mask_cmp_512::<_CMP_LE_OQ>(self, v, t)
        }

        #[inline(always)]
        fn mask_lt(self, v: &[f32; 32], t: f32) -> u32 {
            mask_cmp_512::<_CMP_LT_OQ>(self, v, t)
        }

        #[inline(always)]
        fn bounds_row(self, row: &mut [f32], q: RowScalars, x: BoundCols<'_>, coeff: f32) {
            bounds_row_simd(self, row, q, x, coeff);
        }
    }
}

/// The largest f32 `c` with `f64::from(c) <= t`, so that for every f32 `v`,
/// `v <= c` exactly when `f64::from(v) <= t` (the reference's test).
///
/// `t as f32` rounds to nearest, so it is the largest f32 not above `t`
/// (round-down) or the smallest not below it (round-up); in the second case,
/// when it exceeds `t`, the f32 just below it is the round-down.
pub(crate) fn f32_at_most(t: f64) -> f32 {
    if t.is_nan() {
        return f32::NAN;
    }
    let c = t as f32;
    if f64::from(c) > t { c.next_down() } else { c }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_at_most_matches_the_f64_comparison() {
        let ts = [
            0.0,
            -0.0,
            1.0,
            1.0 + 1e-12,
            1.0 - 1e-12,
            0.1,
            3.4e38,
            3.5e38,
            1e300,
            f64::INFINITY,
            1e-45,
            7e-46,
            1e-50,
            -1e-50,
            -2.5,
        ];
        for &t in &ts {
            let c = f32_at_most(t);
            assert!(f64::from(c) <= t, "{t}: {c}");
            // Every f32 near c agrees with the f64 test.
            let mut v = c.next_down().next_down();
            for _ in 0..5 {
                assert_eq!(v <= c, f64::from(v) <= t, "t = {t:e}, v = {v:e}");
                v = v.next_up();
            }
        }
    }

    #[test]
    fn unknown_and_unsupported_requests_are_clear_errors() {
        let e = Kernel::from_request("avx9").unwrap_err().to_string();
        assert!(
            e.contains(KERNEL_ENV) && e.contains("unknown") && e.contains("scalar"),
            "{e}"
        );
        assert_eq!(Kernel::from_request("scalar").unwrap(), Kernel::Scalar);
        assert_eq!(Kernel::from_request(" Auto ").unwrap(), Kernel::best());
        for k in Kernel::ALL {
            match Kernel::from_request(k.name()) {
                Ok(got) => {
                    assert!(k.is_supported());
                    assert_eq!(got, k);
                }
                Err(e) => {
                    assert!(!k.is_supported());
                    let e = e.to_string();
                    assert!(
                        e.contains(KERNEL_ENV) && e.contains("cannot run") && e.contains("scalar"),
                        "{e}"
                    );
                }
            }
        }
    }
}
