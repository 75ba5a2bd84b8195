//! PNG images of a BOP dataset: 8-bit RGB, 16-bit depth (raw units × `depth_scale` = mm) and
//! binary masks (0 / 255). Writes are atomic.

use super::{BopError, Result};
use png::{BitDepth, ColorType, Transformations};
use std::io::Cursor;
use std::path::Path;

/// 8-bit RGB, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

/// 16-bit single-channel image (depth), row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Gray16Image {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u16>,
}

/// A binary mask, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Mask {
    pub width: u32,
    pub height: u32,
    pub data: Vec<bool>,
}

impl Mask {
    pub fn count(&self) -> usize {
        self.data.iter().filter(|&&b| b).count()
    }
}

fn encode(
    path: &Path,
    width: u32,
    height: u32,
    color: ColorType,
    depth: BitDepth,
    data: &[u8],
) -> Result<()> {
    let buf = encode_bytes(width, height, color, depth, data)
        .map_err(|e| BopError::invalid(path, format!("PNG encoding failed: {e}")))?;
    x0_core::fsutil::atomic_write(path, &buf).map_err(|e| BopError::io(path, e))
}

fn encode_bytes(
    width: u32,
    height: u32,
    color: ColorType,
    depth: BitDepth,
    data: &[u8],
) -> std::result::Result<Vec<u8>, png::EncodingError> {
    let mut buf = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut buf, width, height);
        enc.set_color(color);
        enc.set_depth(depth);
        enc.set_compression(png::Compression::Fast);
        let mut w = enc.write_header()?;
        w.write_image_data(data)?;
    }
    Ok(buf)
}

struct Decoded {
    width: u32,
    height: u32,
    color: ColorType,
    depth: BitDepth,
    data: Vec<u8>,
}

/// Refuse a header (`what`) that claims more pixels than are ever read, before decoding.
fn check_pixels(path: &Path, what: &str, w: u32, h: u32) -> Result<()> {
    if w as u64 * h as u64 > super::MAX_PIXELS {
        return Err(BopError::invalid(
            path,
            format!(
                "{what} claims {w}x{h} pixels; at most {} are read",
                super::MAX_PIXELS
            ),
        ));
    }
    Ok(())
}

fn decode(path: &Path, expand: bool) -> Result<Decoded> {
    let bytes = std::fs::read(path).map_err(|e| BopError::io(path, e))?;
    let file_len = bytes.len() as u64;
    let mut dec = png::Decoder::new(Cursor::new(bytes));
    dec.set_transformations(if expand {
        Transformations::EXPAND
    } else {
        Transformations::IDENTITY
    });
    let bad = |e: png::DecodingError| BopError::invalid(path, format!("not a readable PNG: {e}"));
    let mut reader = dec.read_info().map_err(bad)?;
    let (w, h) = (reader.info().width, reader.info().height);
    check_pixels(path, "PNG header (IHDR)", w, h)?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| BopError::invalid(path, "PNG too large"))?;
    // Deflate expands at most about 1032:1: a frame larger than that cannot be in the file.
    let possible = file_len.saturating_mul(1100).saturating_add(1 << 20);
    if size as u64 > possible {
        return Err(BopError::invalid(
            path,
            format!(
                "PNG header (IHDR) claims {w}x{h} pixels ({size} bytes decoded), more than \
                 the file's {file_len} bytes can hold; the file is truncated or corrupt"
            ),
        ));
    }
    let mut data = vec![0; size];
    let info = reader.next_frame(&mut data).map_err(bad)?;
    data.truncate(info.line_size * info.height as usize);
    Ok(Decoded {
        width: info.width,
        height: info.height,
        color: info.color_type,
        depth: info.bit_depth,
        data,
    })
}

impl RgbImage {
    pub fn new(width: u32, height: u32) -> Self {
        RgbImage {
            width,
            height,
            data: vec![0; (width * height * 3) as usize],
        }
    }

    pub fn write_png(&self, path: &Path) -> Result<()> {
        encode(
            path,
            self.width,
            self.height,
            ColorType::Rgb,
            BitDepth::Eight,
            &self.data,
        )
    }

    /// The image as PNG bytes, for embedding (the report's gallery); `None` where the buffer
    /// does not match the size.
    pub fn png_bytes(&self) -> Option<Vec<u8>> {
        encode_bytes(
            self.width,
            self.height,
            ColorType::Rgb,
            BitDepth::Eight,
            &self.data,
        )
        .ok()
    }

    /// Read any 8-bit PNG (gray, gray+alpha, RGB, RGBA, palette) as RGB.
    pub fn read_png(path: &Path) -> Result<Self> {
        let d = decode(path, true)?;
        if d.depth != BitDepth::Eight {
            return Err(BopError::invalid(
                path,
                format!("expected an 8-bit image, got {:?}", d.depth),
            ));
        }
        let n = (d.width * d.height) as usize;
        let mut data = Vec::with_capacity(n * 3);
        let ch = match d.color {
            ColorType::Grayscale => 1,
            ColorType::GrayscaleAlpha => 2,
            ColorType::Rgb => 3,
            ColorType::Rgba => 4,
            ColorType::Indexed => {
                return Err(BopError::invalid(path, "palette PNG could not be expanded"));
            }
        };
        for px in d.data.chunks_exact(ch) {
            if ch < 3 {
                data.extend_from_slice(&[px[0], px[0], px[0]]);
            } else {
                data.extend_from_slice(&px[..3]);
            }
        }
        Ok(RgbImage {
            width: d.width,
            height: d.height,
            data,
        })
    }
}

impl RgbImage {
    /// Read an RGB image by extension: PNG, or JPEG (HANDAL and the PBR splits use `.jpg`).
    /// Grayscale images are expanded to RGB.
    pub fn read(path: &Path) -> Result<Self> {
        let ext = path
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase())
            .unwrap_or_default();
        match ext.as_str() {
            "png" => Self::read_png(path),
            "jpg" | "jpeg" => Self::read_jpeg(path),
            "tif" | "tiff" => Self::read_tiff(path),
            other => Err(BopError::invalid(
                path,
                format!("unsupported image type .{other}; expected .png, .jpg or .tif"),
            )),
        }
    }

    /// Read an 8- or 16-bit TIFF (gray, gray+alpha, RGB, RGBA; ITODD's `gray/*.tif`) as
    /// 8-bit RGB, 16-bit samples scaled to their top byte. Its claimed size is checked before
    /// anything is decoded.
    pub fn read_tiff(path: &Path) -> Result<Self> {
        use image::{ColorType as C, ImageDecoder};
        let bytes = std::fs::read(path).map_err(|e| BopError::io(path, e))?;
        let bad =
            |e: image::ImageError| BopError::invalid(path, format!("not a readable TIFF: {e}"));
        let mut dec = image::codecs::tiff::TiffDecoder::new(Cursor::new(bytes)).map_err(bad)?;
        let (w, h) = dec.dimensions();
        check_pixels(path, "TIFF", w, h)?;
        let mut limits = image::Limits::default();
        limits.max_alloc = Some(super::MAX_PIXELS * 8);
        dec.set_limits(limits).map_err(bad)?;
        let color = dec.color_type();
        let (ch, wide) = match color {
            C::L8 => (1, false),
            C::La8 => (2, false),
            C::Rgb8 => (3, false),
            C::Rgba8 => (4, false),
            C::L16 => (1, true),
            C::La16 => (2, true),
            C::Rgb16 => (3, true),
            C::Rgba16 => (4, true),
            other => {
                return Err(BopError::invalid(
                    path,
                    format!("TIFF of {other:?} samples; expected 8- or 16-bit gray or RGB"),
                ));
            }
        };
        let mut raw = vec![0u8; dec.total_bytes() as usize];
        dec.read_image(&mut raw).map_err(bad)?;
        // 16-bit samples in native byte order: keep the most significant byte.
        let samples: Vec<u8> = if wide {
            raw.chunks_exact(2)
                .map(|b| (u16::from_ne_bytes([b[0], b[1]]) >> 8) as u8)
                .collect()
        } else {
            raw
        };
        let data = samples
            .chunks_exact(ch)
            .flat_map(|px| {
                if ch < 3 {
                    [px[0]; 3]
                } else {
                    [px[0], px[1], px[2]]
                }
            })
            .collect();
        Ok(RgbImage {
            width: w,
            height: h,
            data,
        })
    }

    pub fn read_jpeg(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| BopError::io(path, e))?;
        let mut dec = jpeg_decoder::Decoder::new(Cursor::new(bytes));
        let pixels = dec
            .decode()
            .map_err(|e| BopError::invalid(path, format!("not a readable JPEG: {e}")))?;
        let info = dec
            .info()
            .ok_or_else(|| BopError::invalid(path, "JPEG without image info"))?;
        let (width, height) = (info.width as u32, info.height as u32);
        let data = match info.pixel_format {
            jpeg_decoder::PixelFormat::RGB24 => pixels,
            jpeg_decoder::PixelFormat::L8 => pixels.iter().flat_map(|&g| [g, g, g]).collect(),
            other => {
                return Err(BopError::invalid(
                    path,
                    format!("JPEG pixel format {other:?}; expected RGB or grayscale"),
                ));
            }
        };
        Ok(RgbImage {
            width,
            height,
            data,
        })
    }
}

impl Gray16Image {
    pub fn write_png(&self, path: &Path) -> Result<()> {
        let bytes: Vec<u8> = self.data.iter().flat_map(|v| v.to_be_bytes()).collect();
        encode(
            path,
            self.width,
            self.height,
            ColorType::Grayscale,
            BitDepth::Sixteen,
            &bytes,
        )
    }

    /// Read a 16-bit single-channel PNG (BOP depth).
    pub fn read_png(path: &Path) -> Result<Self> {
        let d = decode(path, false)?;
        if d.color != ColorType::Grayscale || d.depth != BitDepth::Sixteen {
            return Err(BopError::invalid(
                path,
                format!(
                    "expected a 16-bit grayscale depth PNG, got {:?} {:?}",
                    d.color, d.depth
                ),
            ));
        }
        let data = d
            .data
            .chunks_exact(2)
            .map(|b| u16::from_be_bytes([b[0], b[1]]))
            .collect();
        Ok(Gray16Image {
            width: d.width,
            height: d.height,
            data,
        })
    }
}

impl Mask {
    pub fn write_png(&self, path: &Path) -> Result<()> {
        let bytes: Vec<u8> = self.data.iter().map(|&b| if b { 255 } else { 0 }).collect();
        encode(
            path,
            self.width,
            self.height,
            ColorType::Grayscale,
            BitDepth::Eight,
            &bytes,
        )
    }

    /// Read a mask PNG; any non-zero pixel is set.
    pub fn read_png(path: &Path) -> Result<Self> {
        let d = decode(path, true)?;
        let ch = match d.color {
            ColorType::Grayscale => 1,
            ColorType::GrayscaleAlpha => 2,
            ColorType::Rgb => 3,
            ColorType::Rgba => 4,
            ColorType::Indexed => 1,
        };
        let bps = if d.depth == BitDepth::Sixteen { 2 } else { 1 };
        let data = d
            .data
            .chunks_exact(ch * bps)
            .map(|px| px[..bps].iter().any(|&b| b != 0))
            .collect();
        Ok(Mask {
            width: d.width,
            height: d.height,
            data,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let rgb = RgbImage {
            width: 3,
            height: 2,
            data: (0..18).map(|i| i * 13).collect(),
        };
        let p = dir.path().join("a.png");
        rgb.write_png(&p).unwrap();
        assert_eq!(RgbImage::read_png(&p).unwrap(), rgb);
        let d = Gray16Image {
            width: 2,
            height: 2,
            data: vec![0, 1, 40000, 65535],
        };
        d.write_png(&p).unwrap();
        assert_eq!(Gray16Image::read_png(&p).unwrap(), d);
        assert!(RgbImage::read_png(&p).is_err());
        let m = Mask {
            width: 2,
            height: 3,
            data: vec![true, false, false, true, true, true],
        };
        m.write_png(&p).unwrap();
        assert_eq!(Mask::read_png(&p).unwrap(), m);
        let jpg = dir.path().join("a.jpg");
        let src = RgbImage {
            width: 16,
            height: 8,
            data: (0..16 * 8 * 3).map(|i| (i % 200) as u8).collect(),
        };
        jpeg_encoder::Encoder::new_file(&jpg, 100)
            .unwrap()
            .encode(&src.data, 16, 8, jpeg_encoder::ColorType::Rgb)
            .unwrap();
        let back = RgbImage::read(&jpg).unwrap();
        assert_eq!((back.width, back.height), (16, 8));
        let err: i32 = back
            .data
            .iter()
            .zip(&src.data)
            .map(|(a, b)| (*a as i32 - *b as i32).abs())
            .max()
            .unwrap();
        assert!(err < 40, "JPEG round trip error {err}");
        std::fs::write(&p, b"not a png").unwrap();
        assert!(
            Mask::read_png(&p)
                .unwrap_err()
                .to_string()
                .contains("a.png")
        );
    }
}

#[cfg(test)]
mod tiff_tests {
    use super::*;
    use image::ImageEncoder;

    fn write_tiff(path: &Path, w: u32, h: u32, data: &[u8], color: image::ExtendedColorType) {
        let f = std::fs::File::create(path).unwrap();
        image::codecs::tiff::TiffEncoder::new(f)
            .write_image(data, w, h, color)
            .unwrap();
    }

    #[test]
    fn gray_and_rgb_tiffs_read_as_rgb_and_a_gray_only_scene_is_found() {
        let dir = tempfile::tempdir().unwrap();
        let scene = dir.path().join("000001");
        std::fs::create_dir_all(scene.join("gray")).unwrap();
        // ITODD-style: an 8-bit gray TIFF in gray/, no rgb/.
        let gray: Vec<u8> = (0..12).map(|i| i * 20).collect();
        let p = scene.join("gray/000003.tif");
        write_tiff(&p, 4, 3, &gray, image::ExtendedColorType::L8);
        let sl = crate::layout::SceneLayout::new(scene.clone());
        let found = sl.find_colour_image(3).unwrap();
        assert_eq!(found, p);
        let img = RgbImage::read(&found).unwrap();
        assert_eq!((img.width, img.height), (4, 3));
        assert_eq!(&img.data[..6], &[0, 0, 0, 20, 20, 20]);
        // 16-bit RGB: the top byte of each sample.
        let rgb16: Vec<u8> = [0x1234u16, 0xabcd, 0xff00]
            .iter()
            .flat_map(|v| v.to_ne_bytes())
            .collect();
        let p16 = dir.path().join("c.tiff");
        write_tiff(&p16, 1, 1, &rgb16, image::ExtendedColorType::Rgb16);
        assert_eq!(RgbImage::read(&p16).unwrap().data, [0x12, 0xab, 0xff]);
        // Neither rgb/ nor gray/ has it: the error names rgb/ and says gray/ was tried.
        let e = sl.find_colour_image(4).unwrap_err().to_string();
        assert!(e.contains("rgb") && e.contains("nor in gray/"), "{e}");
        // Not a TIFF: named, never a panic.
        let junk = dir.path().join("junk.tif");
        std::fs::write(&junk, b"II*\0garbage").unwrap();
        let e = RgbImage::read(&junk).unwrap_err().to_string();
        assert!(
            e.contains("junk.tif") && e.contains("not a readable TIFF"),
            "{e}"
        );
    }
}
