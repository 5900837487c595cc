//! Depth images: a 16-bit greyscale PNG back-projected through a pinhole camera.

use super::FormatError;

const DEPTH: &str = "depth PNG";

/// The largest accepted width and height, checked from the PNG header before decoding: it
/// bounds the decode buffer to 8192² × 2 bytes = 128 MiB.
const MAX_SIDE: u32 = 8192;

/// Pinhole camera intrinsics for back-projecting a depth image, in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Depth units per metre: 1000 for millimetres.
    pub depth_scale: f64,
    /// Metres; points farther are dropped. 0 = no cut.
    pub depth_max: f64,
}

impl Intrinsics {
    /// Checked intrinsics: focal lengths and scale positive, centre finite, cut not negative.
    pub fn new(
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        depth_scale: f64,
        depth_max: f64,
    ) -> Result<Self, FormatError> {
        let k = Intrinsics {
            fx,
            fy,
            cx,
            cy,
            depth_scale,
            depth_max,
        };
        k.check()?;
        Ok(k)
    }

    /// The fields are public, so `depth_png_points` checks them again rather than trusting
    /// that `new` built them.
    fn check(&self) -> Result<(), FormatError> {
        let bad = |name: &str, v: f64, rule: &str| {
            Err(FormatError::BadIntrinsics(format!(
                "{name} must be {rule}, got {v}"
            )))
        };
        for (name, v) in [
            ("fx", self.fx),
            ("fy", self.fy),
            ("depth_scale", self.depth_scale),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(name, v, "a positive number");
            }
        }
        for (name, v) in [("cx", self.cx), ("cy", self.cy)] {
            if !v.is_finite() {
                return bad(name, v, "a finite number");
            }
        }
        if !(self.depth_max.is_finite() && self.depth_max >= 0.0) {
            return bad("depth_max", self.depth_max, "zero or a positive number");
        }
        Ok(())
    }
}

/// Decodes a 16-bit greyscale depth PNG and back-projects every measured pixel, row by row, to
/// the camera frame: z = d / depth_scale, x = (u - cx) z / fx, y = (v - cy) z / fy with u the
/// column and v the row. This is Open3D's `create_from_depth_image` with its default identity
/// extrinsic. Zero means no measurement and is skipped.
pub fn depth_png_points(bytes: &[u8], k: &Intrinsics) -> Result<Vec<[f64; 3]>, FormatError> {
    k.check()?;
    let decode_error = |e: png::DecodingError| match e {
        png::DecodingError::IoError(_) => FormatError::truncated(DEPTH, "image data ends early"),
        e => FormatError::malformed(DEPTH, e.to_string()),
    };
    let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
        .read_info()
        .map_err(decode_error)?;
    let info = reader.info();
    let (width, height) = (info.width, info.height);
    if width > MAX_SIDE || height > MAX_SIDE {
        let detail = format!("{width}x{height} image exceeds the {MAX_SIDE}x{MAX_SIDE} limit");
        return Err(FormatError::unsupported(DEPTH, detail));
    }
    let refused = match info.color_type {
        png::ColorType::Grayscale if info.bit_depth == png::BitDepth::Sixteen => None,
        png::ColorType::Grayscale => Some(format!("{}-bit grey", info.bit_depth as u8)),
        png::ColorType::GrayscaleAlpha => Some("grey and alpha".to_owned()),
        png::ColorType::Rgb => Some("RGB".to_owned()),
        png::ColorType::Rgba => Some("RGBA".to_owned()),
        png::ColorType::Indexed => Some("palette".to_owned()),
    };
    if let Some(kind) = refused {
        let expected = if info.color_type == png::ColorType::Grayscale {
            "16-bit"
        } else {
            "16-bit grey"
        };
        let detail = format!("{kind} image, expected {expected}");
        return Err(FormatError::unsupported(DEPTH, detail));
    }
    // Within MAX_SIDE the size always fits; `None` cannot come back here.
    let mut buf = vec![0; reader.output_buffer_size().unwrap_or(0)];
    let frame = reader.next_frame(&mut buf).map_err(decode_error)?;
    let mut out = Vec::new();
    for (v, row) in buf.chunks_exact(frame.line_size).enumerate() {
        for (u, px) in row.chunks_exact(2).enumerate() {
            let d = u16::from_be_bytes([px[0], px[1]]);
            let z = f64::from(d) / k.depth_scale;
            if d == 0 || (k.depth_max > 0.0 && z > k.depth_max) {
                continue;
            }
            out.push([
                (u as f64 - k.cx) * z / k.fx,
                (v as f64 - k.cy) * z / k.fy,
                z,
            ]);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::super::FormatError;
    use super::{Intrinsics, depth_png_points};

    fn png(
        width: u32,
        height: u32,
        color: png::ColorType,
        depth: png::BitDepth,
        data: &[u8],
    ) -> Vec<u8> {
        let mut out = Vec::new();
        let mut encoder = png::Encoder::new(&mut out, width, height);
        encoder.set_color(color);
        encoder.set_depth(depth);
        encoder
            .write_header()
            .unwrap()
            .write_image_data(data)
            .unwrap();
        out
    }

    fn depth16(width: u32, height: u32, depths: &[u16]) -> Vec<u8> {
        let data: Vec<u8> = depths.iter().flat_map(|d| d.to_be_bytes()).collect();
        png(
            width,
            height,
            png::ColorType::Grayscale,
            png::BitDepth::Sixteen,
            &data,
        )
    }

    #[test]
    fn back_projects_like_open3d() {
        // 3 x 2 image; 0 is no measurement, 9000 mm lies beyond the 5 m cut.
        let bytes = depth16(3, 2, &[1000, 0, 2000, 500, 9000, 4000]);
        let k = Intrinsics::new(100.0, 200.0, 1.0, 0.5, 1000.0, 5.0).unwrap();
        let points = depth_png_points(&bytes, &k).unwrap();
        let expected = [
            [(0.0 - 1.0) * 1.0 / 100.0, (0.0 - 0.5) * 1.0 / 200.0, 1.0],
            [(2.0 - 1.0) * 2.0 / 100.0, (0.0 - 0.5) * 2.0 / 200.0, 2.0],
            [(0.0 - 1.0) * 0.5 / 100.0, (1.0 - 0.5) * 0.5 / 200.0, 0.5],
            [(2.0 - 1.0) * 4.0 / 100.0, (1.0 - 0.5) * 4.0 / 200.0, 4.0],
        ];
        assert_eq!(points, expected);
        let no_cut = Intrinsics {
            depth_max: 0.0,
            ..k
        };
        assert_eq!(depth_png_points(&bytes, &no_cut).unwrap().len(), 5);
    }

    #[test]
    fn refuses_other_images_and_bad_intrinsics() {
        let k = Intrinsics::new(1.0, 1.0, 0.0, 0.0, 1000.0, 0.0).unwrap();
        let grey8 = png(
            2,
            2,
            png::ColorType::Grayscale,
            png::BitDepth::Eight,
            &[1; 4],
        );
        let err = depth_png_points(&grey8, &k).unwrap_err();
        assert_eq!(
            err.to_string(),
            "depth PNG: 8-bit grey image, expected 16-bit"
        );
        let rgb16 = png(1, 1, png::ColorType::Rgb, png::BitDepth::Sixteen, &[1; 6]);
        assert!(matches!(
            depth_png_points(&rgb16, &k),
            Err(FormatError::Unsupported { .. })
        ));
        let full = depth16(4, 4, &[1234; 16]);
        let cut = depth_png_points(&full[..full.len() - 20], &k);
        assert!(cut.is_err(), "{cut:?}");
        assert!(depth_png_points(b"not a png", &k).is_err());
        let err = Intrinsics::new(0.0, 1.0, 0.0, 0.0, 1000.0, 0.0).unwrap_err();
        assert_eq!(
            err.to_string(),
            "camera intrinsics: fx must be a positive number, got 0"
        );
        assert!(Intrinsics::new(1.0, 1.0, f64::NAN, 0.0, 1000.0, 0.0).is_err());
        assert!(Intrinsics::new(1.0, 1.0, 0.0, 0.0, -1.0, 0.0).is_err());
        let bad = Intrinsics {
            depth_scale: 0.0,
            ..k
        };
        assert!(matches!(
            depth_png_points(&full, &bad),
            Err(FormatError::BadIntrinsics(_))
        ));
    }

    #[test]
    fn refuses_oversized_images_before_decoding() {
        // Only the header claims 9000 x 1: the check must come before the data is needed.
        let mut bytes = depth16(1, 1, &[1]);
        bytes[16..20].copy_from_slice(&9000u32.to_be_bytes());
        let crc = png_crc(&bytes[12..29]);
        bytes[29..33].copy_from_slice(&crc.to_be_bytes());
        let k = Intrinsics::new(1.0, 1.0, 0.0, 0.0, 1.0, 0.0).unwrap();
        let err = depth_png_points(&bytes, &k).unwrap_err();
        assert_eq!(
            err.to_string(),
            "depth PNG: 9000x1 image exceeds the 8192x8192 limit"
        );
    }

    /// The CRC-32 PNG puts after each chunk, to rewrite the IHDR above.
    fn png_crc(bytes: &[u8]) -> u32 {
        !bytes.iter().fold(!0u32, |mut crc, &b| {
            crc ^= u32::from(b);
            for _ in 0..8 {
                crc = if crc & 1 == 1 {
                    (crc >> 1) ^ 0xEDB8_8320
                } else {
                    crc >> 1
                };
            }
            crc
        })
    }
}
