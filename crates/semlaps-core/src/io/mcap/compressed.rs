//! Decoding compressed images: JPEG and PNG colour, and depth as image_transport's
//! `compressedDepth` writes it (a 12-byte quantisation header, then a 16-bit PNG in
//! millimetres) or as a plain 16-bit grey PNG.

use std::io::Cursor;

use zune_jpeg::zune_core::colorspace::ColorSpace;
use zune_jpeg::zune_core::options::DecoderOptions;
use zune_jpeg::JpegDecoder;

use super::ros::CompressedImage;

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
    let png = if is_depth(&im.format) {
        if !im.format.starts_with("16UC1") && !im.format.starts_with("mono16") {
            return Err(format!("unsupported compressed depth '{}' (only 16UC1 is)", im.format));
        }
        if im.format.contains("rvl") {
            return Err("compressedDepth rvl is not supported (use png)".into());
        }
        im.data.get(12..).ok_or("compressedDepth message shorter than its header")?
    } else {
        im.data
    };
    let (w, h, channels, depth16, data) = png_pixels(png)?;
    if channels != 1 || !depth16 {
        return Err(format!(
            "depth PNG must be 16-bit grey, got {channels} channel(s) of {} bits",
            if depth16 { 16 } else { 8 }
        ));
    }
    let depth = data.chunks_exact(2).map(|b| u16::from_be_bytes([b[0], b[1]]) as f32 / 1000.0).collect();
    Ok((w, h, depth))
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
