//! The images of a BOP dataset: 8-bit RGB (PNG, JPEG, TIFF), 16-bit depth PNGs (raw units ×
//! `depth_scale` = mm) and binary masks (0 / 255), all read and written through the `image`
//! crate. A file's header is checked before anything is decoded (never more than
//! [`super::MAX_PIXELS`] pixels, nor for PNG more than its compressed bytes can hold), the
//! decoder's allocations are limited, and writes are atomic.

use super::{BopError, Result};
use image::codecs::jpeg::JpegDecoder;
use image::codecs::png::{CompressionType, FilterType, PngDecoder, PngEncoder};
use image::codecs::tiff::TiffDecoder;
use image::{DynamicImage, ExtendedColorType, ImageDecoder, ImageEncoder};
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

/// The image file formats of BOP datasets.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    Png,
    /// HANDAL, HOT3D and the PBR splits.
    Jpeg,
    /// ITODD's `gray/*.tif`.
    Tiff,
}

impl Format {
    /// The format a file's extension names.
    pub fn of(path: &Path) -> Result<Self> {
        let ext = path
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase())
            .unwrap_or_default();
        match ext.as_str() {
            "png" => Ok(Format::Png),
            "jpg" | "jpeg" => Ok(Format::Jpeg),
            "tif" | "tiff" => Ok(Format::Tiff),
            other => Err(BopError::invalid(
                path,
                format!("unsupported image type .{other}; expected .png, .jpg or .tif"),
            )),
        }
    }

    fn name(self) -> &'static str {
        match self {
            Format::Png => "PNG",
            Format::Jpeg => "JPEG",
            Format::Tiff => "TIFF",
        }
    }

    /// What an error about the claimed size names.
    fn header(self) -> &'static str {
        match self {
            Format::Png => "PNG header (IHDR)",
            Format::Jpeg => "JPEG header",
            Format::Tiff => "TIFF",
        }
    }
}

fn encode(
    path: &Path,
    width: u32,
    height: u32,
    color: ExtendedColorType,
    data: &[u8],
) -> Result<()> {
    let buf = encode_bytes(width, height, color, data)
        .map_err(|e| BopError::invalid(path, format!("PNG encoding failed: {e}")))?;
    x0_core::fsutil::atomic_write(path, &buf).map_err(|e| BopError::io(path, e))
}

/// PNG bytes of `data` (16-bit samples in native byte order), fast compression.
fn encode_bytes(
    width: u32,
    height: u32,
    color: ExtendedColorType,
    data: &[u8],
) -> std::result::Result<Vec<u8>, image::ImageError> {
    let mut buf = Vec::new();
    PngEncoder::new_with_quality(&mut buf, CompressionType::Fast, FilterType::Adaptive)
        .write_image(data, width, height, color)?;
    Ok(buf)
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

/// Decode an image file of `format`, its claimed size checked first.
fn decode(path: &Path, format: Format) -> Result<DynamicImage> {
    let bytes = std::fs::read(path).map_err(|e| BopError::io(path, e))?;
    let file_len = bytes.len() as u64;
    let bad = unreadable(path, format);
    let cursor = Cursor::new(bytes);
    match format {
        Format::Png => checked_decode(
            path,
            PngDecoder::new(cursor).map_err(bad)?,
            format,
            file_len,
        ),
        Format::Jpeg => checked_decode(
            path,
            JpegDecoder::new(cursor).map_err(bad)?,
            format,
            file_len,
        ),
        Format::Tiff => checked_decode(
            path,
            TiffDecoder::new(cursor).map_err(bad)?,
            format,
            file_len,
        ),
    }
}

fn unreadable(path: &Path, format: Format) -> impl Fn(image::ImageError) -> BopError + '_ {
    move |e| BopError::invalid(path, format!("not a readable {}: {e}", format.name()))
}

/// Decode after the header's checks: the pixel count, and for a deflate-compressed PNG the
/// decoded size against the most the file's `file_len` bytes can expand to.
fn checked_decode(
    path: &Path,
    mut dec: impl ImageDecoder,
    format: Format,
    file_len: u64,
) -> Result<DynamicImage> {
    let (w, h) = dec.dimensions();
    let what = format.header();
    check_pixels(path, what, w, h)?;
    let size = dec.total_bytes();
    // Deflate expands at most about 1032:1: a frame larger than that cannot be in the file.
    if format == Format::Png && size > file_len.saturating_mul(1100).saturating_add(1 << 20) {
        return Err(BopError::invalid(
            path,
            format!(
                "{what} claims {w}x{h} pixels ({size} bytes decoded), more than the file's \
                 {file_len} bytes can hold; the file is truncated or corrupt"
            ),
        ));
    }
    let mut limits = image::Limits::default();
    limits.max_alloc = Some(super::MAX_PIXELS * 8);
    dec.set_limits(limits).map_err(unreadable(path, format))?;
    DynamicImage::from_decoder(dec).map_err(unreadable(path, format))
}

/// Samples of an 8- or 16-bit image (16-bit: the top byte) with their channel count, or the
/// image's colour type where it is neither.
fn samples8(img: DynamicImage) -> std::result::Result<(usize, Vec<u8>), image::ColorType> {
    let top = |v: Vec<u16>| v.into_iter().map(|s| (s >> 8) as u8).collect();
    Ok(match img {
        DynamicImage::ImageLuma8(b) => (1, b.into_raw()),
        DynamicImage::ImageLumaA8(b) => (2, b.into_raw()),
        DynamicImage::ImageRgb8(b) => (3, b.into_raw()),
        DynamicImage::ImageRgba8(b) => (4, b.into_raw()),
        DynamicImage::ImageLuma16(b) => (1, top(b.into_raw())),
        DynamicImage::ImageLumaA16(b) => (2, top(b.into_raw())),
        DynamicImage::ImageRgb16(b) => (3, top(b.into_raw())),
        DynamicImage::ImageRgba16(b) => (4, top(b.into_raw())),
        other => return Err(other.color()),
    })
}

/// Interleaved samples of `ch` channels as RGB: gray repeated, alpha dropped.
fn to_rgb(ch: usize, samples: &[u8]) -> Vec<u8> {
    samples
        .chunks_exact(ch)
        .flat_map(|px| {
            if ch < 3 {
                [px[0]; 3]
            } else {
                [px[0], px[1], px[2]]
            }
        })
        .collect()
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
            ExtendedColorType::Rgb8,
            &self.data,
        )
    }

    /// The image as PNG bytes, for embedding (the report's gallery); `None` where the buffer
    /// does not match the size.
    pub fn png_bytes(&self) -> Option<Vec<u8>> {
        encode_bytes(self.width, self.height, ExtendedColorType::Rgb8, &self.data).ok()
    }

    /// Read any 8-bit PNG (gray, gray+alpha, RGB, RGBA, palette) as RGB.
    pub fn read_png(path: &Path) -> Result<Self> {
        let img = decode(path, Format::Png)?;
        if img.color().bytes_per_pixel() != img.color().channel_count() {
            return Err(BopError::invalid(
                path,
                format!("expected an 8-bit image, got {:?}", img.color()),
            ));
        }
        Self::from_decoded(path, Format::Png, img)
    }

    /// Read an RGB image by extension: PNG, JPEG (HANDAL and the PBR splits use `.jpg`), or
    /// TIFF (8- or 16-bit, ITODD's `gray/*.tif`; 16-bit samples scaled to their top byte).
    /// Grayscale images are expanded to RGB.
    pub fn read(path: &Path) -> Result<Self> {
        match Format::of(path)? {
            Format::Png => Self::read_png(path),
            format => Self::from_decoded(path, format, decode(path, format)?),
        }
    }

    fn from_decoded(path: &Path, format: Format, img: DynamicImage) -> Result<Self> {
        let (width, height) = (img.width(), img.height());
        let (ch, samples) = samples8(img).map_err(|c| {
            BopError::invalid(
                path,
                format!(
                    "{} of {c:?} samples; expected 8- or 16-bit gray or RGB",
                    format.name()
                ),
            )
        })?;
        Ok(RgbImage {
            width,
            height,
            data: to_rgb(ch, &samples),
        })
    }
}

impl Gray16Image {
    pub fn write_png(&self, path: &Path) -> Result<()> {
        let bytes: Vec<u8> = self.data.iter().flat_map(|v| v.to_ne_bytes()).collect();
        encode(
            path,
            self.width,
            self.height,
            ExtendedColorType::L16,
            &bytes,
        )
    }

    /// Read a 16-bit single-channel PNG (BOP depth).
    pub fn read_png(path: &Path) -> Result<Self> {
        match decode(path, Format::Png)? {
            DynamicImage::ImageLuma16(b) => Ok(Gray16Image {
                width: b.width(),
                height: b.height(),
                data: b.into_raw(),
            }),
            other => Err(BopError::invalid(
                path,
                format!(
                    "expected a 16-bit grayscale depth PNG, got {:?}",
                    other.color()
                ),
            )),
        }
    }
}

impl Mask {
    pub fn write_png(&self, path: &Path) -> Result<()> {
        let bytes: Vec<u8> = self.data.iter().map(|&b| if b { 255 } else { 0 }).collect();
        encode(path, self.width, self.height, ExtendedColorType::L8, &bytes)
    }

    /// Read a mask PNG; a pixel is set where its first channel is not zero.
    pub fn read_png(path: &Path) -> Result<Self> {
        let img = decode(path, Format::Png)?;
        let (width, height) = (img.width(), img.height());
        let ch = img.color().channel_count() as usize;
        let first_channel: Vec<bool> = if let Some(f) = img.as_flat_samples_u16() {
            f.samples.chunks_exact(ch).map(|p| p[0] != 0).collect()
        } else if let Some(f) = img.as_flat_samples_u8() {
            f.samples.chunks_exact(ch).map(|p| p[0] != 0).collect()
        } else {
            return Err(BopError::invalid(
                path,
                format!("mask PNG of {:?} samples", img.color()),
            ));
        };
        Ok(Mask {
            width,
            height,
            data: first_channel,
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
        let f = std::fs::File::create(&jpg).unwrap();
        image::codecs::jpeg::JpegEncoder::new_with_quality(f, 100)
            .write_image(&src.data, 16, 8, ExtendedColorType::Rgb8)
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
        // A gray JPEG (HOT3D's Quest3 `gray1/`): each pixel's gray in all three channels.
        let gray: Vec<u8> = (0..16 * 8).map(|i| (i * 2) as u8).collect();
        let f = std::fs::File::create(&jpg).unwrap();
        image::codecs::jpeg::JpegEncoder::new_with_quality(f, 100)
            .write_image(&gray, 16, 8, ExtendedColorType::L8)
            .unwrap();
        let back = RgbImage::read(&jpg).unwrap();
        assert!(
            back.data
                .chunks_exact(3)
                .all(|p| p[0] == p[1] && p[1] == p[2])
        );
        let err = (back.data.iter().step_by(3).zip(&gray))
            .map(|(a, b)| (*a as i32 - *b as i32).abs())
            .max()
            .unwrap();
        assert!(err < 8, "gray JPEG round trip error {err}");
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
