//! ScanNet's sensor stream (`.sens`, version 4): a header (sensor name, colour and depth
//! intrinsics and extrinsics as 4x4 float matrices, compression types, image sizes, depth
//! shift, frame count), then per frame the camera-to-world pose, two timestamps and the
//! compressed colour (JPEG, PNG or raw RGB) and depth (zlib or raw uint16) payloads.
//! All little-endian. Opening indexes the frames by seeking past their payloads, so
//! memory stays small; a file cut short keeps the frames before the cut, with a warning.

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use crate::{Error, Result};

#[derive(Clone, Debug, PartialEq)]
pub struct SensHeader {
    pub version: u32,
    pub sensor_name: String,
    /// Row-major 4x4 matrices.
    pub intrinsic_color: [f32; 16],
    pub extrinsic_color: [f32; 16],
    pub intrinsic_depth: [f32; 16],
    pub extrinsic_depth: [f32; 16],
    /// -1 unknown, 0 raw, 1 png, 2 jpeg.
    pub color_compression: i32,
    /// -1 unknown, 0 raw uint16, 1 zlib uint16, 2 occi (unsupported).
    pub depth_compression: i32,
    pub color_width: u32,
    pub color_height: u32,
    pub depth_width: u32,
    pub depth_height: u32,
    /// Depth units per metre (1000 for millimetres).
    pub depth_shift: f32,
    pub frames: u64,
}

#[derive(Clone, Copy, Debug)]
struct Entry {
    offset: u64,
    color_size: u64,
    depth_size: u64,
    pose: [f32; 16],
    timestamp_color: u64,
    timestamp_depth: u64,
}

/// One decoded frame: colour RGB at the colour size, depth in metres at the depth size.
pub struct SensFrame {
    pub pose: [f32; 16],
    pub timestamp_color: u64,
    pub timestamp_depth: u64,
    pub color: Vec<u8>,
    pub depth: Vec<f32>,
}

pub struct SensFile {
    pub path: PathBuf,
    pub header: SensHeader,
    pub warnings: Vec<String>,
    entries: Vec<Entry>,
    file: BufReader<File>,
}

struct Le<'a, R: Read> {
    r: &'a mut R,
    path: &'a Path,
}

impl<R: Read> Le<'_, R> {
    fn bytes<const N: usize>(&mut self, what: &str) -> Result<[u8; N]> {
        let mut b = [0u8; N];
        self.r.read_exact(&mut b).map_err(|e| truncated(self.path, what, e))?;
        Ok(b)
    }
    fn u32(&mut self, what: &str) -> Result<u32> {
        Ok(u32::from_le_bytes(self.bytes(what)?))
    }
    fn i32(&mut self, what: &str) -> Result<i32> {
        Ok(i32::from_le_bytes(self.bytes(what)?))
    }
    fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(self.bytes(what)?))
    }
    fn f32(&mut self, what: &str) -> Result<f32> {
        Ok(f32::from_le_bytes(self.bytes(what)?))
    }
    fn mat(&mut self, what: &str) -> Result<[f32; 16]> {
        let mut m = [0.0; 16];
        for v in &mut m {
            *v = self.f32(what)?;
        }
        Ok(m)
    }
}

fn truncated(path: &Path, what: &str, e: std::io::Error) -> Error {
    Error::invalid(format!("{}: cannot read {what} ({e}): not a .sens file, or cut short", path.display()))
}

impl SensFile {
    pub fn open(path: &Path) -> Result<Self> {
        let io = |source| Error::Io { path: path.to_path_buf(), source };
        let f = File::open(path).map_err(io)?;
        let size = f.metadata().map_err(io)?.len();
        let mut file = BufReader::new(f);
        let mut r = Le { r: &mut file, path };
        let version = r.u32("the version")?;
        if version != 4 {
            return Err(Error::invalid(format!("{}: .sens version {version}, expected 4", path.display())));
        }
        let name_len = r.u64("the sensor name")?;
        if name_len > 4096 {
            return Err(Error::invalid(format!(
                "{}: sensor name of {name_len} bytes: not a .sens file",
                path.display()
            )));
        }
        let mut name = vec![0u8; name_len as usize];
        r.r.read_exact(&mut name).map_err(|e| truncated(path, "the sensor name", e))?;
        let header = SensHeader {
            version,
            sensor_name: String::from_utf8_lossy(&name).into_owned(),
            intrinsic_color: r.mat("the colour intrinsics")?,
            extrinsic_color: r.mat("the colour extrinsics")?,
            intrinsic_depth: r.mat("the depth intrinsics")?,
            extrinsic_depth: r.mat("the depth extrinsics")?,
            color_compression: r.i32("the colour compression")?,
            depth_compression: r.i32("the depth compression")?,
            color_width: r.u32("the colour width")?,
            color_height: r.u32("the colour height")?,
            depth_width: r.u32("the depth width")?,
            depth_height: r.u32("the depth height")?,
            depth_shift: r.f32("the depth shift")?,
            frames: r.u64("the frame count")?,
        };
        if !matches!(header.color_compression, 0..=2) || !matches!(header.depth_compression, 0 | 1) {
            return Err(Error::invalid(format!(
                "{}: unsupported compression (colour {}, depth {}; supported: colour raw/png/jpeg, depth raw/zlib)",
                path.display(),
                header.color_compression,
                header.depth_compression
            )));
        }
        if !(header.depth_shift.is_finite() && header.depth_shift > 0.0) {
            return Err(Error::invalid(format!("{}: depth shift {}", path.display(), header.depth_shift)));
        }
        let mut offset = file.stream_position().map_err(io)?;
        let mut entries = Vec::new();
        let mut warnings = Vec::new();
        for i in 0..header.frames {
            let mut r = Le { r: &mut file, path };
            let fixed = (|| -> Result<Entry> {
                let pose = r.mat("a pose")?;
                let timestamp_color = r.u64("a timestamp")?;
                let timestamp_depth = r.u64("a timestamp")?;
                let color_size = r.u64("a colour size")?;
                let depth_size = r.u64("a depth size")?;
                Ok(Entry { offset: 0, color_size, depth_size, pose, timestamp_color, timestamp_depth })
            })();
            let mut e = match fixed {
                Ok(e) => e,
                Err(_) => {
                    warnings.push(format!("{}: cut short after {i} of {} frames", path.display(), header.frames));
                    break;
                }
            };
            e.offset = offset + 16 * 4 + 4 * 8;
            let end = e.offset.checked_add(e.color_size).and_then(|x| x.checked_add(e.depth_size));
            match end {
                Some(end) if end <= size => {
                    file.seek(SeekFrom::Start(end)).map_err(io)?;
                    offset = end;
                    entries.push(e);
                }
                _ => {
                    warnings.push(format!("{}: cut short after {i} of {} frames", path.display(), header.frames));
                    break;
                }
            }
        }
        Ok(SensFile { path: path.to_path_buf(), header, warnings, entries, file })
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    pub fn pose(&self, i: usize) -> Option<[f32; 16]> {
        self.entries.get(i).map(|e| e.pose)
    }

    fn payloads(&mut self, i: usize) -> Result<(Entry, Vec<u8>, Vec<u8>)> {
        let e = *self
            .entries
            .get(i)
            .ok_or_else(|| Error::invalid(format!("frame {i} out of range (the file has {})", self.entries.len())))?;
        let io = |source| Error::Io { path: self.path.clone(), source };
        self.file.seek(SeekFrom::Start(e.offset)).map_err(io)?;
        let mut color = vec![0; e.color_size as usize];
        let mut depth = vec![0; e.depth_size as usize];
        self.file.read_exact(&mut color).map_err(io)?;
        self.file.read_exact(&mut depth).map_err(io)?;
        Ok((e, color, depth))
    }

    /// The raw payloads of frame `i` (colour as stored, depth as stored), for export.
    pub fn raw(&mut self, i: usize) -> Result<(Vec<u8>, Vec<u8>)> {
        let (_, c, d) = self.payloads(i)?;
        Ok((c, d))
    }

    pub fn frame(&mut self, i: usize) -> Result<SensFrame> {
        let (e, color, depth) = self.payloads(i)?;
        self.decode(i, e, color, depth)
    }

    /// Frames `indices`, read in turn and decoded in parallel (JPEG and zlib decoding is
    /// most of the time), colour resized to `color_size` (width, height) when given.
    /// One result per index, in order.
    pub fn frames(&mut self, indices: &[usize], color_size: Option<(usize, usize)>) -> Vec<Result<SensFrame>> {
        let payloads: Vec<_> = indices.iter().map(|&i| (i, self.payloads(i))).collect();
        let this = &*self;
        let (cw, ch) = (self.header.color_width as usize, self.header.color_height as usize);
        payloads
            .into_par_iter()
            .map(|(i, p)| {
                let mut f = p.and_then(|(e, color, depth)| this.decode(i, e, color, depth))?;
                if let Some((w, h)) = color_size.filter(|&size| size != (cw, ch)) {
                    f.color = resize_rgb(f.color, (cw, ch), (w, h))?;
                }
                Ok(f)
            })
            .collect()
    }

    fn decode(&self, i: usize, e: Entry, color: Vec<u8>, depth: Vec<u8>) -> Result<SensFrame> {
        let h = &self.header;
        let bad =
            |what: &str, why: String| Error::invalid(format!("{}: frame {i}: {what}: {why}", self.path.display()));
        let (cw, ch) = (h.color_width as usize, h.color_height as usize);
        let rgb = if h.color_compression == 0 {
            color
        } else {
            let im = super::mcap::ros::CompressedImage {
                header: super::mcap::ros::Header { stamp: 0, frame_id: String::new() },
                format: if h.color_compression == 1 { "png" } else { "jpeg" }.into(),
                data: &color,
            };
            let (w, hh, rgb) = super::mcap::compressed::decode_color(&im).map_err(|e| bad("colour", e))?;
            if (w, hh) != (cw, ch) {
                return Err(bad("colour", format!("{w}x{hh}, the header says {cw}x{ch}")));
            }
            rgb
        };
        if rgb.len() != cw * ch * 3 {
            return Err(bad("colour", format!("{} bytes for {cw}x{ch}", rgb.len())));
        }
        let raw = if h.depth_compression == 1 {
            let mut out = Vec::new();
            let limit = (h.depth_width as u64 * h.depth_height as u64 * 2 + 1) as usize;
            flate2::read::ZlibDecoder::new(&depth[..])
                .take(limit as u64)
                .read_to_end(&mut out)
                .map_err(|e| bad("depth", format!("bad zlib data ({e})")))?;
            out
        } else {
            depth
        };
        let n = h.depth_width as usize * h.depth_height as usize;
        if raw.len() != 2 * n {
            return Err(bad("depth", format!("{} bytes for {}x{}", raw.len(), h.depth_width, h.depth_height)));
        }
        let shift = h.depth_shift;
        let depth = raw.chunks_exact(2).map(|b| u16::from_le_bytes([b[0], b[1]]) as f32 / shift).collect();
        Ok(SensFrame {
            pose: e.pose,
            timestamp_color: e.timestamp_color,
            timestamp_depth: e.timestamp_depth,
            color: rgb,
            depth,
        })
    }
}

/// Bilinear resize of packed RGB8 (`from` and `to` are width, height), with the filter
/// widened when shrinking so that every source pixel counts.
fn resize_rgb(rgb: Vec<u8>, from: (usize, usize), to: (usize, usize)) -> Result<Vec<u8>> {
    use fast_image_resize::{images::Image, FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};
    let bad = |e: &dyn std::fmt::Display| Error::invalid(format!("cannot resize colour to {}x{}: {e}", to.0, to.1));
    if to.0 == 0 || to.1 == 0 {
        return Err(bad(&"empty size"));
    }
    let src = Image::from_vec_u8(from.0 as u32, from.1 as u32, rgb, PixelType::U8x3).map_err(|e| bad(&e))?;
    let mut dst = Image::new(to.0 as u32, to.1 as u32, PixelType::U8x3);
    let options = ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Bilinear));
    Resizer::new().resize(&src, &mut dst, &options).map_err(|e| bad(&e))?;
    Ok(dst.into_vec())
}
