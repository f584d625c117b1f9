//! Camera images into model inputs, for the server, the CLI and the
//! pipelines alike: resizing to a model's square input (with the padding of
//! the model's stack, [`Padding`], or stretched), and the layout the models
//! read, `3 × S × S` floats in [-1, 1] per image ([`rgb8_to_chw`],
//! [`to_tensor`]).
//!
//! Pixels are RGB, rows top to bottom, `HWC` bytes unless a name says
//! otherwise; a byte `v` becomes `v / 127.5 − 1`. A non-square image keeps
//! its aspect ratio and is padded: with -1 as openpi pads it, or with -3 as
//! LeRobot's pi0.5 pads it ([`Padding`]); the same image's pixels are the
//! same in both, only the border differs.

use candle_core::{Device, Tensor};

/// What fills the border when an image is resized to a square with its
/// aspect ratio kept ([`resize_with_pad`]): each stack's own rule, which a
/// checkpoint trained by that stack saw in training.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Padding {
    /// openpi's `resize_with_pad`: black, padded on the image in bytes,
    /// so -1 after the scaling to [-1, 1].
    Openpi,
    /// LeRobot's pi0.5 (`PI05Policy._preprocess_images`, lerobot 0.4.4):
    /// `resize_with_pad_torch` pads the image while it is still in [0, 1]
    /// with -1, and the `* 2 − 1` that follows makes the border -3.
    LeRobot,
}

impl Padding {
    /// The value of a padded pixel in the output range.
    pub fn value(self) -> f32 {
        match self {
            Self::Openpi => -1.0,
            Self::LeRobot => -3.0,
        }
    }

    /// The rule's name (`openpi`, `lerobot`), as the CLI spells it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Openpi => "openpi",
            Self::LeRobot => "lerobot",
        }
    }
}

/// A slot with no image at all (a camera the observation lacks): -1, black,
/// in both stacks (it is masked out of the model's attention anyway).
pub const ABSENT: f32 = -1.0;

/// `cams` images of `size × size` (`cams × size × size × 3` bytes, HWC) →
/// `cams × 3 × size × size` floats in [-1, 1], without resizing.
pub fn rgb8_to_chw(src: &[u8], cams: usize, size: usize) -> Vec<f32> {
    let hw = size * size;
    let mut out = vec![0f32; cams * 3 * hw];
    for c in 0..cams {
        let img = &src[c * hw * 3..(c + 1) * hw * 3];
        let dst = &mut out[c * 3 * hw..(c + 1) * 3 * hw];
        for (p, px) in img.chunks_exact(3).enumerate() {
            for ch in 0..3 {
                dst[ch * hw + p] = f32::from(px[ch]) / 127.5 - 1.0;
            }
        }
    }
    out
}

/// An RGB8 image of `w × h` → `3 × s × s` floats in [-1, 1], resized with
/// its aspect ratio kept and padded as `pad` says ([`resize_with_pad`]). An
/// empty or short buffer gives an all-padding image.
pub fn rgb8_to_chw_padded(rgb: &[u8], w: usize, h: usize, s: usize, pad: Padding) -> Vec<f32> {
    if w == 0 || h == 0 || rgb.len() < w * h * 3 {
        return vec![pad.value(); 3 * s * s];
    }
    resize_with_pad(|y, x, c| f32::from(rgb[(y * w + x) * 3 + c]), h, w, s, pad)
}

/// Resize with padding, as openpi's `resize_with_pad` and LeRobot's
/// `resize_with_pad_torch`, of the `h × w` image whose pixels `px(y, x, c)`
/// are in [0, 255]: the longer side becomes `s` (the other
/// `⌊side·s/longer⌋`, as both stacks' `int(cur / ratio)`), bilinear with
/// half-pixel centres (torch's `align_corners=False`), centred on the
/// padding (the odd pixel after, as both); CHW floats in [-1, 1], the
/// border `pad.value()`. An `s × s` image is only rescaled.
pub fn resize_with_pad(
    px: impl Fn(usize, usize, usize) -> f32,
    h: usize,
    w: usize,
    s: usize,
    pad: Padding,
) -> Vec<f32> {
    let mut out = vec![pad.value(); 3 * s * s];
    if h == s && w == s {
        for y in 0..s {
            for x in 0..s {
                for c in 0..3 {
                    out[(c * s + y) * s + x] = px(y, x, c) / 127.5 - 1.0;
                }
            }
        }
        return out;
    }
    // Keep the aspect ratio: the longer side becomes s.
    let ratio = (w as f64 / s as f64).max(h as f64 / s as f64);
    let nh = ((h as f64 / ratio) as usize).clamp(1, s);
    let nw = ((w as f64 / ratio) as usize).clamp(1, s);
    let (oy, ox) = ((s - nh) / 2, (s - nw) / 2);
    for y in 0..nh {
        let sy = ((y as f64 + 0.5) * h as f64 / nh as f64 - 0.5).clamp(0.0, (h - 1) as f64);
        let (y0, fy) = (sy.floor() as usize, (sy - sy.floor()) as f32);
        let y1 = (y0 + 1).min(h - 1);
        for x in 0..nw {
            let sx = ((x as f64 + 0.5) * w as f64 / nw as f64 - 0.5).clamp(0.0, (w - 1) as f64);
            let (x0, fx) = (sx.floor() as usize, (sx - sx.floor()) as f32);
            let x1 = (x0 + 1).min(w - 1);
            for c in 0..3 {
                let top = px(y0, x0, c) * (1.0 - fx) + px(y0, x1, c) * fx;
                let bot = px(y1, x0, c) * (1.0 - fx) + px(y1, x1, c) * fx;
                let v = top * (1.0 - fy) + bot * fy;
                out[(c * s + oy + y) * s + ox + x] = v / 127.5 - 1.0;
            }
        }
    }
    out
}

/// An RGB8 image of `w × h` stretched to `size × size` (the aspect ratio
/// not kept), bilinear with pixel centres aligned as torch's
/// `align_corners=False`, rounded back to bytes (HWC). An image of that
/// size is returned as it is.
pub fn resize_rgb8(src: &[u8], w: usize, h: usize, size: usize) -> Vec<u8> {
    if w == size && h == size {
        return src.to_vec();
    }
    let mut out = vec![0u8; size * size * 3];
    let sx = w as f32 / size as f32;
    let sy = h as f32 / size as f32;
    for y in 0..size {
        let fy = ((y as f32 + 0.5) * sy - 0.5).clamp(0.0, (h - 1) as f32);
        let (y0, ty) = (fy.floor() as usize, fy.fract());
        let y1 = (y0 + 1).min(h - 1);
        for x in 0..size {
            let fx = ((x as f32 + 0.5) * sx - 0.5).clamp(0.0, (w - 1) as f32);
            let (x0, tx) = (fx.floor() as usize, fx.fract());
            let x1 = (x0 + 1).min(w - 1);
            for c in 0..3 {
                let p = |yy: usize, xx: usize| f32::from(src[(yy * w + xx) * 3 + c]);
                let top = p(y0, x0) * (1.0 - tx) + p(y0, x1) * tx;
                let bot = p(y1, x0) * (1.0 - tx) + p(y1, x1) * tx;
                out[(y * size + x) * 3 + c] = (top * (1.0 - ty) + bot * ty).round() as u8;
            }
        }
    }
    out
}

/// CHW floats of `batch × cams` images of side `size` (as the functions
/// above make them, concatenated) as a `(batch, cams, 3, size, size)`
/// tensor.
pub fn to_tensor(
    chw: Vec<f32>,
    batch: usize,
    cams: usize,
    size: usize,
    device: &Device,
) -> candle_core::Result<Tensor> {
    Tensor::from_vec(chw, (batch, cams, 3, size, size), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bytes_map_to_the_signed_range_per_channel() {
        // One 1×1 image per camera, 2 cameras.
        let out = rgb8_to_chw(&[0, 255, 51, 255, 0, 0], 2, 1);
        assert_eq!(out, vec![-1.0, 1.0, 51.0 / 127.5 - 1.0, 1.0, -1.0, -1.0]);
    }

    #[test]
    fn resize_with_pad_keeps_aspect_and_pads() {
        // An 8 high × 4 wide white image into 4×4: 4 rows × 2 columns of
        // white, centred; the rest padding.
        let out = rgb8_to_chw_padded(&[255; 8 * 4 * 3], 4, 8, 4, Padding::Openpi);
        for y in 0..4 {
            for x in 0..4 {
                let v = out[y * 4 + x];
                if (1..3).contains(&x) {
                    assert!((v - 1.0).abs() < 1e-5, "({y},{x}) = {v}");
                } else {
                    assert_eq!(v, -1.0, "({y},{x})");
                }
            }
        }
        // 7 wide, 5 high into 4: the height becomes ⌊5/1.75⌋ = 2 (not 3),
        // centred at row 1.
        let out = rgb8_to_chw_padded(&[255; 7 * 5 * 3], 7, 5, 4, Padding::Openpi);
        let white: Vec<usize> = (0..4)
            .filter(|&y| (0..4).all(|x| (out[y * 4 + x] - 1.0).abs() < 1e-5))
            .collect();
        assert_eq!(white, vec![1, 2]);
        assert!(out[0..4].iter().chain(&out[12..16]).all(|&v| v == -1.0));
        assert_eq!(
            rgb8_to_chw_padded(&[], 0, 0, 2, Padding::Openpi),
            vec![-1.0; 12]
        );
    }

    #[test]
    fn lerobot_pads_with_minus_three_and_keeps_the_pixels() {
        // The same 8 × 4 image: identical pixels, a border of -3 instead
        // of -1 (LeRobot pads in [0, 1] with -1, then maps x to 2x − 1).
        let img: Vec<u8> = (0..8 * 4 * 3).map(|i| (i * 29 % 256) as u8).collect();
        let o = rgb8_to_chw_padded(&img, 4, 8, 4, Padding::Openpi);
        let l = rgb8_to_chw_padded(&img, 4, 8, 4, Padding::LeRobot);
        let mut border = 0;
        for (a, b) in o.iter().zip(&l) {
            if *a == -1.0 && *b == -3.0 {
                border += 1;
            } else {
                assert_eq!(a, b);
            }
        }
        assert_eq!(border, 3 * 4 * 2, "two columns of four rows per channel");
        // A square image has no border: both rules agree.
        let sq: Vec<u8> = (0..4 * 4 * 3).map(|i| i as u8).collect();
        assert_eq!(
            rgb8_to_chw_padded(&sq, 4, 4, 4, Padding::Openpi),
            rgb8_to_chw_padded(&sq, 4, 4, 4, Padding::LeRobot)
        );
    }

    #[test]
    fn stretch_is_bilinear_and_identity_at_size() {
        let img: Vec<u8> = (0..2 * 2 * 3).map(|i| (i * 20) as u8).collect();
        assert_eq!(resize_rgb8(&img, 2, 2, 2), img);
        // 2×1 (w × h) → 4×4: columns interpolate between the two pixels,
        // rows repeat the only row.
        let out = resize_rgb8(&[0, 0, 0, 200, 200, 200], 2, 1, 4);
        let row: Vec<u8> = (0..4).map(|x| out[x * 3]).collect();
        assert_eq!(row, vec![0, 50, 150, 200]);
        assert!((0..4).all(|y| out[y * 12..y * 12 + 12] == out[..12]));
    }
}
