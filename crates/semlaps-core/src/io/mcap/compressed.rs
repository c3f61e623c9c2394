//! Decoding compressed images: JPEG and PNG colour, and depth as image_transport's
//! `compressedDepth` writes it (16UC1 millimetres or 32FC1 quantised inverse depth, as
//! PNG or RVL) or as a plain 16-bit grey PNG.

use std::io::Cursor;

use zune_jpeg::zune_core::colorspace::ColorSpace;
use zune_jpeg::zune_core::options::DecoderOptions;
use zune_jpeg::JpegDecoder;

use super::ros::CompressedImage;

/// The largest depth image side accepted from a compressed stream.
const MAX_SIDE: usize = 16384;

/// Whether a CompressedImage's format says it holds depth.
pub fn is_depth(format: &str) -> bool {
    format.contains("compressedDepth")
}

/// (width, height, RGB bytes).
pub fn decode_color(im: &CompressedImage) -> Result<(usize, usize, Vec<u8>), String> {
    let f = im.format.to_ascii_lowercase();
    if f.contains("png") {
        let (w, h, channels, depth16, data) = png_pixels(im.data)?;
        if depth16 {
            return Err("16-bit PNG on a colour topic (a depth image?)".into());
        }
        let rgb = match channels {
            1 => data.iter().flat_map(|&g| [g, g, g]).collect(),
            2 => data.chunks_exact(2).flat_map(|p| [p[0], p[0], p[0]]).collect(),
            3 => data,
            4 => data.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect(),
            c => return Err(format!("PNG with {c} channels")),
        };
        return Ok((w, h, rgb));
    }
    if f.contains("jpeg") || f.contains("jpg") || f.is_empty() {
        let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
        let mut decoder = JpegDecoder::new_with_options(Cursor::new(im.data), options);
        let rgb = decoder.decode().map_err(|e| format!("bad JPEG: {e:?}"))?;
        let (w, h) = decoder.dimensions().ok_or("bad JPEG: no size")?;
        if rgb.len() != w * h * 3 {
            return Err(format!("JPEG decoded to {} bytes for {w}x{h}", rgb.len()));
        }
        return Ok((w, h, rgb));
    }
    Err(format!("unsupported compressed colour format '{}'", im.format))
}

/// (width, height, depth in metres, 0 = invalid).
pub fn decode_depth(im: &CompressedImage) -> Result<(usize, usize, Vec<f32>), String> {
    if !is_depth(&im.format) {
        let (w, h, mm) = png_u16(im.data)?; // a plain 16-bit PNG in millimetres
        return Ok((w, h, mm.iter().map(|&v| v as f32 / 1000.0).collect()));
    }
    // image_transport's compressedDepth: a 12-byte header (compression format as int32,
    // then the inverse-depth quantisation parameters a and b as float32, little-endian),
    // then a 16-bit image as PNG or RVL: millimetres for 16UC1; for 32FC1 the quantised
    // inverse depth q = a / depth + b, so depth = a / (q - b), and q = 0 where invalid.
    let float = if im.format.starts_with("32FC1") {
        true
    } else if im.format.starts_with("16UC1") || im.format.starts_with("mono16") {
        false
    } else {
        return Err(format!("unsupported compressed depth '{}' (16UC1 and 32FC1 are)", im.format));
    };
    let (header, body) = (im.data.get(..12), im.data.get(12..));
    let (Some(header), Some(body)) = (header, body) else {
        return Err("compressedDepth message shorter than its header".into());
    };
    let (w, h, samples) = if im.format.contains("rvl") { rvl_u16(body)? } else { png_u16(body)? };
    let depth = if float {
        let a = f32::from_le_bytes([header[4], header[5], header[6], header[7]]);
        let b = f32::from_le_bytes([header[8], header[9], header[10], header[11]]);
        let metres = |q: u16| {
            let d = a / (q as f32 - b);
            if q != 0 && d.is_finite() && d > 0.0 {
                d
            } else {
                0.0
            }
        };
        samples.iter().map(|&q| metres(q)).collect()
    } else {
        samples.iter().map(|&v| v as f32 / 1000.0).collect()
    };
    Ok((w, h, depth))
}

/// A 16-bit grey PNG as (width, height, samples).
fn png_u16(data: &[u8]) -> Result<(usize, usize, Vec<u16>), String> {
    let (w, h, channels, depth16, data) = png_pixels(data)?;
    if channels != 1 || !depth16 {
        return Err(format!(
            "depth PNG must be 16-bit grey, got {channels} channel(s) of {} bits",
            if depth16 { 16 } else { 8 }
        ));
    }
    Ok((w, h, data.chunks_exact(2).map(|b| u16::from_be_bytes([b[0], b[1]])).collect()))
}

/// RVL (Wilson 2017, "Fast Lossless Depth Image Compression") as image_transport stores
/// it: width and height as uint32, then 32-bit little-endian words of 4-bit nibbles, most
/// significant first. Values are variable-length: 3 bits per nibble, low bits first, the
/// nibble's top bit saying another follows. The image is runs of (zeros, non-zeros), the
/// non-zeros as zigzag-coded differences from the previous non-zero pixel.
fn rvl_u16(data: &[u8]) -> Result<(usize, usize, Vec<u16>), String> {
    let short = || "RVL depth cut short".to_string();
    let size = |at: usize| data.get(at..at + 4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize);
    let (w, h) = (size(0).ok_or_else(short)?, size(4).ok_or_else(short)?);
    // Runs of invalid pixels cost almost nothing, so the data size bounds nothing: the
    // image size itself is capped.
    if w > MAX_SIDE || h > MAX_SIDE {
        return Err(format!("RVL image claims {w}x{h} pixels (at most {MAX_SIDE} a side)"));
    }
    let n = w * h;
    let mut nibbles = Nibbles { words: &data[8..], next: 0, word: 0, left: 0 };
    let mut out = Vec::with_capacity(n.min(data.len().saturating_mul(8)));
    let mut previous: u16 = 0;
    while out.len() < n {
        let zeros = nibbles.value().ok_or_else(short)? as usize;
        if zeros > n - out.len() {
            return Err("RVL run longer than the image".into());
        }
        out.resize(out.len() + zeros, 0);
        let nonzeros = nibbles.value().ok_or_else(short)? as usize;
        if nonzeros > n - out.len() {
            return Err("RVL run longer than the image".into());
        }
        for _ in 0..nonzeros {
            let zigzag = nibbles.value().ok_or_else(short)?;
            let delta = (zigzag >> 1) as i32 ^ -((zigzag & 1) as i32);
            previous = (previous as i32).wrapping_add(delta) as u16;
            out.push(previous);
        }
    }
    Ok((w, h, out))
}

struct Nibbles<'a> {
    words: &'a [u8],
    next: usize,
    word: u32,
    left: u32,
}

impl Nibbles<'_> {
    fn nibble(&mut self) -> Option<u32> {
        if self.left == 0 {
            let b = self.words.get(self.next..self.next + 4)?;
            self.word = u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            self.next += 4;
            self.left = 8;
        }
        let n = self.word >> 28;
        self.word <<= 4;
        self.left -= 1;
        Some(n)
    }

    /// One variable-length value (None: cut short, or longer than 32 bits).
    fn value(&mut self) -> Option<u32> {
        let mut value = 0u32;
        for shift in (0..32).step_by(3) {
            let n = self.nibble()?;
            value |= (n & 7).checked_shl(shift)?;
            if n & 8 == 0 {
                return Some(value);
            }
        }
        None
    }
}

/// (width, height, channels, 16-bit?, samples as stored: 16-bit ones big-endian).
fn png_pixels(data: &[u8]) -> Result<(usize, usize, usize, bool, Vec<u8>), String> {
    let mut decoder = png::Decoder::new(Cursor::new(data));
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder.read_info().map_err(|e| format!("bad PNG: {e}"))?;
    let size = reader.output_buffer_size().ok_or("bad PNG: image too large")?;
    let mut buf = vec![0; size];
    let info = reader.next_frame(&mut buf).map_err(|e| format!("bad PNG: {e}"))?;
    buf.truncate(info.buffer_size());
    let channels = info.color_type.samples();
    Ok((info.width as usize, info.height as usize, channels, info.bit_depth == png::BitDepth::Sixteen, buf))
}
