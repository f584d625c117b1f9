//! PNG encode/decode of [`RgbImage`] (the `png` crate).

use crate::value::RgbImage;

/// PNG compression effort for image features.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum PngCompression {
    /// Fast (fdeflate); larger files. Good for recording from a simulator.
    Fast,
    /// The `png` crate's balanced default.
    #[default]
    Balanced,
    /// Smallest files, slowest.
    High,
}

pub(crate) fn encode_png(img: &RgbImage, level: PngCompression) -> Result<Vec<u8>, String> {
    let mut out = Vec::with_capacity(img.as_bytes().len() / 2 + 64);
    {
        let mut enc = png::Encoder::new(&mut out, img.width(), img.height());
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(match level {
            PngCompression::Fast => png::Compression::Fast,
            PngCompression::Balanced => png::Compression::Balanced,
            PngCompression::High => png::Compression::High,
        });
        let mut w = enc.write_header().map_err(|e| e.to_string())?;
        w.write_image_data(img.as_bytes())
            .map_err(|e| e.to_string())?;
        w.finish().map_err(|e| e.to_string())?;
    }
    Ok(out)
}

/// Decode a PNG to RGB8 the way PIL's `convert("RGB")` does for the
/// common cases: 16-bit is reduced to 8, palettes expanded, gray
/// replicated, alpha dropped.
pub(crate) fn decode_png(bytes: &[u8]) -> Result<RgbImage, String> {
    if !bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        let head: Vec<String> = bytes.iter().take(4).map(|b| format!("{b:02x}")).collect();
        return Err(format!(
            "not a PNG (starts with {}); only PNG-encoded images are supported",
            head.join(" ")
        ));
    }
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::normalize_to_color8());
    let mut reader = dec.read_info().map_err(|e| e.to_string())?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| "PNG too large".to_string())?;
    let mut buf = vec![0u8; size];
    let info = reader.next_frame(&mut buf).map_err(|e| e.to_string())?;
    buf.truncate(info.buffer_size());
    if info.bit_depth != png::BitDepth::Eight {
        return Err(format!("unexpected PNG bit depth {:?}", info.bit_depth));
    }
    let (w, h) = (info.width, info.height);
    let n = w as usize * h as usize;
    let rgb = match info.color_type {
        png::ColorType::Rgb => buf,
        png::ColorType::Rgba => {
            let mut out = Vec::with_capacity(n * 3);
            for px in buf.chunks_exact(4) {
                out.extend_from_slice(&px[..3]);
            }
            out
        }
        png::ColorType::Grayscale => {
            let mut out = Vec::with_capacity(n * 3);
            for &g in &buf {
                out.extend_from_slice(&[g, g, g]);
            }
            out
        }
        png::ColorType::GrayscaleAlpha => {
            let mut out = Vec::with_capacity(n * 3);
            for px in buf.chunks_exact(2) {
                out.extend_from_slice(&[px[0], px[0], px[0]]);
            }
            out
        }
        other => return Err(format!("unexpected PNG color type {other:?}")),
    };
    // Rows are tightly packed at 8 bits: line_size == width * channels.
    RgbImage::new(w, h, rgb).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trip_bit_exact() {
        let (w, h) = (7u32, 5u32);
        let data: Vec<u8> = (0..w * h * 3).map(|i| (i * 37 % 251) as u8).collect();
        let img = RgbImage::new(w, h, data).unwrap();
        for level in [
            PngCompression::Fast,
            PngCompression::Balanced,
            PngCompression::High,
        ] {
            let png = encode_png(&img, level).unwrap();
            assert_eq!(decode_png(&png).unwrap(), img);
        }
        assert!(
            decode_png(b"\xff\xd8\xff\xe0 jpeg")
                .unwrap_err()
                .contains("not a PNG")
        );
    }
}
