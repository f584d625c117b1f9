//! 8-bit planar YUV to RGB8 (HWC), computed as FFmpeg's libswscale
//! converts `yuv420p` to `rgb24` when it is not asked for anything else
//! (what the FFmpeg decoder of this crate, and PyAV's `to_ndarray("rgb24")`
//! for untagged video, do): the BT.601 matrix (`SWS_CS_DEFAULT`), limited
//! ("TV") range unless told otherwise, each chroma sample used as is for
//! the pixels it covers (no interpolation), and the fixed-point arithmetic
//! of libswscale's x86 `yuv420_rgb24` kernels (`yuv_2_rgb.asm`) with the
//! coefficients `ff_yuv2rgb_c_init_tables` derives:
//!
//! ```text
//! y' = ((8·Y − yOffset) · yCoeff) >> 16
//! R  = clip(y' + ((8·V − 1024) · vrCoeff >> 16))
//! G  = clip(y' + ((8·U − 1024) · ugCoeff >> 16) + ((8·V − 1024) · vgCoeff >> 16))
//! B  = clip(y' + ((8·U − 1024) · ubCoeff >> 16))
//! ```
//!
//! For 4:2:0 with an even height and for 4:2:2 this is libswscale's
//! unscaled path and the result is bit-identical (the feature build's
//! tests compare the two); other layouts (odd heights, 4:4:4, 4:0:0) go
//! through libswscale's general scaler there, which rounds differently by
//! at most a few levels.

/// The BT.601 coefficients libswscale uses by default
/// (`ff_yuv2rgb_coeffs[SWS_CS_DEFAULT]`, 16.16 fixed point): crv, cbu,
/// cgu, cgv.
const BT601: [i64; 4] = [104597, 132201, 25675, 53279];

/// `roundToInt16` of libswscale's `yuv2rgb.c`.
fn round_to_i16(f: i64) -> i16 {
    ((f + (1 << 15)) >> 16).clamp(i16::MIN.into(), i16::MAX.into()) as i16
}

/// One plane: its samples and its stride (bytes per row).
pub(crate) type Plane<'a> = (&'a [u8], usize);

/// Per-value lookup tables of one conversion: every term of the formula
/// above depends on one 8-bit sample.
#[derive(Clone, Debug)]
pub(crate) struct YuvToRgb {
    y: [i16; 256],
    vr: [i16; 256],
    ub: [i16; 256],
    /// ug[U] + vg[V] are added per pixel.
    ug: [i16; 256],
    vg: [i16; 256],
}

fn pmulhw(a: i32, b: i16) -> i16 {
    ((a * i32::from(b)) >> 16) as i16
}

impl YuvToRgb {
    /// BT.601, limited range (`full_range` false) or full range.
    pub(crate) fn bt601(full_range: bool) -> Self {
        let [mut crv, mut cbu, cgu, cgv] = BT601;
        let (mut cgu, mut cgv) = (-cgu, -cgv);
        let (cy, oy) = if full_range {
            crv = crv * 224 / 255;
            cbu = cbu * 224 / 255;
            cgu = cgu * 224 / 255;
            cgv = cgv * 224 / 255;
            (1i64 << 16, 0i64)
        } else {
            ((1i64 << 16) * 255 / 219, 16i64 << 16)
        };
        let y_coeff = round_to_i16(cy * (1 << 13));
        let vr_coeff = round_to_i16(crv * (1 << 13));
        let ub_coeff = round_to_i16(cbu * (1 << 13));
        let ug_coeff = round_to_i16(cgu * (1 << 13));
        let vg_coeff = round_to_i16(cgv * (1 << 13));
        let y_offset = i32::from(round_to_i16(oy * (1 << 3)));
        let mut t = YuvToRgb {
            y: [0; 256],
            vr: [0; 256],
            ub: [0; 256],
            ug: [0; 256],
            vg: [0; 256],
        };
        for v in 0..256i32 {
            let i = v as usize;
            let c = (v << 3) - 1024;
            t.y[i] = pmulhw((v << 3) - y_offset, y_coeff);
            t.vr[i] = pmulhw(c, vr_coeff);
            t.ub[i] = pmulhw(c, ub_coeff);
            t.ug[i] = pmulhw(c, ug_coeff);
            t.vg[i] = pmulhw(c, vg_coeff);
        }
        t
    }

    /// Convert one frame into `out` (`w × h × 3` bytes, rows packed).
    /// `y`, `u`, `v` are the planes with their strides (bytes per row);
    /// chroma sample `(x >> ss_x, y >> ss_y)` covers pixel `(x, y)`.
    /// Without chroma planes (4:0:0) every pixel is grey. Fails (writing
    /// nothing) when a plane is shorter than the sizes say.
    pub(crate) fn convert(
        &self,
        w: usize,
        h: usize,
        y: Plane<'_>,
        uv: Option<(Plane<'_>, Plane<'_>)>,
        (ss_x, ss_y): (u32, u32),
        out: &mut Vec<u8>,
    ) -> Result<(), String> {
        let cw = (w + (1 << ss_x) - 1) >> ss_x;
        let ch = (h + (1 << ss_y) - 1) >> ss_y;
        let fits = |(p, stride): Plane<'_>, pw: usize, ph: usize| {
            ph == 0 || (stride >= pw && p.len() >= (ph - 1) * stride + pw)
        };
        if !fits(y, w, h) || uv.is_some_and(|(u, v)| !fits(u, cw, ch) || !fits(v, cw, ch)) {
            return Err(format!(
                "decoded {w}x{h} picture has planes shorter than its size"
            ));
        }
        out.clear();
        out.resize(w * h * 3, 0);
        let clip = |x: i16| x.clamp(0, 255) as u8;
        for (row, dst) in out.chunks_exact_mut(w * 3).enumerate() {
            let ys = &y.0[row * y.1..row * y.1 + w];
            match uv {
                Some(((u, us), (v, vs))) => {
                    let cr = row >> ss_y;
                    let us = &u[cr * us..cr * us + cw];
                    let vs = &v[cr * vs..cr * vs + cw];
                    for (x, (px, &yy)) in dst.chunks_exact_mut(3).zip(ys).enumerate() {
                        let (cu, cv) = (us[x >> ss_x] as usize, vs[x >> ss_x] as usize);
                        let yv = self.y[yy as usize];
                        let g = self.ug[cu].saturating_add(self.vg[cv]);
                        px[0] = clip(yv.saturating_add(self.vr[cv]));
                        px[1] = clip(yv.saturating_add(g));
                        px[2] = clip(yv.saturating_add(self.ub[cu]));
                    }
                }
                None => {
                    for (px, &yy) in dst.chunks_exact_mut(3).zip(ys) {
                        let g = clip(self.y[yy as usize]);
                        px.copy_from_slice(&[g, g, g]);
                    }
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn libswscale_coefficients_and_reference_colours() {
        let t = YuvToRgb::bt601(false);
        // Limited range: black and white levels map to 0 and 255, grey
        // stays grey.
        let mut out = Vec::new();
        for (yv, want) in [(16u8, 0u8), (235, 255), (126, 128)] {
            t.convert(
                2,
                2,
                (&[yv; 4], 2),
                Some(((&[128], 1), (&[128], 1))),
                (1, 1),
                &mut out,
            )
            .unwrap();
            assert!(out.iter().all(|&p| p == want), "Y={yv}: {out:?}");
        }
        // Saturated red in BT.601 limited range: Y 81, U 90, V 240.
        t.convert(
            2,
            2,
            (&[81; 4], 2),
            Some(((&[90], 1), (&[240], 1))),
            (1, 1),
            &mut out,
        )
        .unwrap();
        assert!(
            out[0] >= 250 && out[1] <= 2 && out[2] <= 2,
            "{:?}",
            &out[..3]
        );
        // The integer coefficients libswscale derives (13 fractional bits).
        assert_eq!(t.y[16], 0);
        assert_eq!(t.vr[255], ((1016 * 13075) >> 16) as i16);
        // Full range: Y is used as is.
        let f = YuvToRgb::bt601(true);
        f.convert(
            2,
            2,
            (&[77; 4], 2),
            Some(((&[128], 1), (&[128], 1))),
            (1, 1),
            &mut out,
        )
        .unwrap();
        assert!(out.iter().all(|&p| p == 77), "{out:?}");
        // 4:0:0.
        t.convert(1, 1, (&[235], 1), None, (0, 0), &mut out)
            .unwrap();
        assert_eq!(out, [255, 255, 255]);
    }

    #[test]
    fn chroma_covers_its_block() {
        let t = YuvToRgb::bt601(false);
        // 4x2 luma of one level, two chroma columns of different colours.
        let (u, v) = ([90u8, 128], [240u8, 128]);
        let mut out = Vec::new();
        t.convert(
            4,
            2,
            (&[120; 8], 4),
            Some(((&u, 2), (&v, 2))),
            (1, 1),
            &mut out,
        )
        .unwrap();
        let px = |x: usize, y: usize| &out[(y * 4 + x) * 3..(y * 4 + x) * 3 + 3];
        assert_eq!(px(0, 0), px(1, 1));
        assert_eq!(px(2, 0), px(3, 1));
        assert_ne!(px(1, 0), px(2, 0));
        // Short planes are an error, not a panic.
        assert!(
            t.convert(
                4,
                2,
                (&[120; 7], 4),
                Some(((&u, 2), (&v, 2))),
                (1, 1),
                &mut out
            )
            .is_err()
        );
        assert!(
            t.convert(
                4,
                4,
                (&[120; 16], 4),
                Some(((&u, 2), (&v, 2))),
                (1, 1),
                &mut out
            )
            .is_err()
        );
    }

    /// Every (Y, U, V) through libswscale (as the FFmpeg decoder converts)
    /// and through this table: the same bytes.
    #[cfg(feature = "ffmpeg")]
    #[test]
    fn identical_to_libswscale() {
        use crate::video::ffmpeg::{Scaler, init};
        use ffmpeg_next::format::Pixel;
        use ffmpeg_next::frame::Video;
        use ffmpeg_next::software::scaling;
        init();
        // 512x512 luma, 256x256 chroma: every (U, V) pair once, luma
        // levels spread so that every Y meets many chroma pairs.
        let (w, h) = (512usize, 512usize);
        let mut src = Video::new(Pixel::YUV420P, w as u32, h as u32);
        let (ys, us, vs) = (src.stride(0), src.stride(1), src.stride(2));
        for y in 0..h {
            for x in 0..w {
                src.data_mut(0)[y * ys + x] = ((x * 7 + y * 13 + (x ^ y)) % 256) as u8;
            }
        }
        for y in 0..h / 2 {
            for x in 0..w / 2 {
                src.data_mut(1)[y * us + x] = x as u8;
                src.data_mut(2)[y * vs + x] = y as u8;
            }
        }
        let mut sc = Scaler(
            scaling::Context::get(
                Pixel::YUV420P,
                w as u32,
                h as u32,
                Pixel::RGB24,
                w as u32,
                h as u32,
                scaling::Flags::BILINEAR,
            )
            .unwrap(),
        );
        let mut rgb = Video::empty();
        sc.0.run(&src, &mut rgb).unwrap();
        let mut want = Vec::with_capacity(w * h * 3);
        for y in 0..h {
            want.extend_from_slice(&rgb.data(0)[y * rgb.stride(0)..y * rgb.stride(0) + w * 3]);
        }
        let mut got = Vec::new();
        YuvToRgb::bt601(false)
            .convert(
                w,
                h,
                (src.data(0), ys),
                Some(((src.data(1), us), (src.data(2), vs))),
                (1, 1),
                &mut got,
            )
            .unwrap();
        let differ = got.iter().zip(&want).filter(|(a, b)| a != b).count();
        assert_eq!(
            differ,
            0,
            "{differ} of {} bytes differ from libswscale",
            want.len()
        );
    }
}
