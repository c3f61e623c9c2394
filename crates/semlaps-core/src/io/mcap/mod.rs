//! RGB-D input from MCAP logs (ROS 2 bags and other recorders): colour and depth images
//! paired by time, intrinsics from camera info, camera poses from the transform tree or
//! a pose topic. Messages are streamed from the file (memory bounded by the largest
//! chunk); a log cut off by a crash yields what came before the cut, with a warning.
//!
//! - [`cdr`]: the CDR decoder; [`ros`]: the ROS 2 messages; [`tf`]: the transform tree;
//! - [`compressed`]: JPEG / PNG colour and `compressedDepth` PNG depth;
//! - [`foxglove`]: the Foxglove protobuf schemas, decoded into the same types;
//! - `index`: the first pass (stamps, camera infos, transforms), chunks in parallel;
//! - this module: topic choice, pairing, and decoding frames.

pub mod cdr;
pub mod compressed;
pub mod foxglove;
mod index;
pub mod ros;
mod stream;
pub mod tf;

use std::path::{Path, PathBuf};

use nalgebra::Isometry3;
use rustc_hash::FxHashMap;

use crate::{Error, Result};

/// Which topics and frames to use; `None` chooses automatically where that is unambiguous.
#[derive(Clone, Debug, Default)]
pub struct RgbdOptions {
    pub color_topic: Option<String>,
    pub depth_topic: Option<String>,
    pub info_topic: Option<String>,
    pub pose_topic: Option<String>,
    pub world_frame: Option<String>,
    pub camera_frame: Option<String>,
    /// Largest time difference between a colour and a depth image of one frame (default 20 ms).
    pub tolerance_ns: Option<i64>,
}

/// One decoded frame: colour (H x W x 3, RGB), depth (H x W, metres, 0 = invalid).
#[derive(Clone, Debug)]
pub struct RgbdFrame {
    pub stamp: i64,
    pub width: usize,
    pub height: usize,
    pub color: Vec<u8>,
    pub depth: Vec<f32>,
    pub pose: Isometry3<f64>,
}

#[derive(Clone, Copy, Debug)]
struct Planned {
    color: usize, // n-th message of the colour topic
    depth: usize, // n-th message of the depth topic
    stamp: i64,
    pose: Isometry3<f64>,
}

#[derive(Clone, Debug)]
struct ImageMeta {
    stamp: i64,
    frame_id: String,
    /// 0 for compressed images (known once decoded).
    width: u32,
    height: u32,
    is_depth: bool,
    source: Source,
}

/// How a topic's images are stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Source {
    compressed: bool,
    protobuf: bool,
}

impl Source {
    fn raw<'a>(&self, data: &'a [u8]) -> cdr::CdrResult<ros::Image<'a>> {
        if self.protobuf {
            foxglove::raw_image(data)
        } else {
            ros::image(data)
        }
    }

    fn packed<'a>(&self, data: &'a [u8]) -> cdr::CdrResult<ros::CompressedImage<'a>> {
        if self.protobuf {
            foxglove::compressed_image(data)
        } else {
            ros::compressed_image(data)
        }
    }

    fn color(&self, data: &[u8]) -> std::result::Result<(Vec<u8>, usize, usize), String> {
        if self.compressed {
            let (w, h, rgb) = compressed::decode_color(&self.packed(data).map_err(|e| e.0)?)?;
            Ok((rgb, w, h))
        } else {
            let im = self.raw(data).map_err(|e| e.0)?;
            Ok((decode_color(&im)?, im.width as usize, im.height as usize))
        }
    }

    fn depth(&self, data: &[u8]) -> std::result::Result<(Vec<f32>, usize, usize), String> {
        if self.compressed {
            let (w, h, depth) = compressed::decode_depth(&self.packed(data).map_err(|e| e.0)?)?;
            Ok((depth, w, h))
        } else {
            let im = self.raw(data).map_err(|e| e.0)?;
            Ok((decode_depth(&im)?, im.width as usize, im.height as usize))
        }
    }
}

const DEPTH_ENCODINGS: [&str; 3] = ["16UC1", "32FC1", "mono16"];

/// A corrupted length must not become a giant allocation: no record (or decompressed
/// chunk) may exceed 16x the file, within 64 MiB .. 4 GiB.
fn limit(file_size: u64) -> usize {
    (file_size as usize).saturating_mul(16).clamp(64 << 20, 4 << 30)
}

fn bad(path: &Path, topic: &str, log_time: u64, e: impl std::fmt::Display) -> Error {
    Error::invalid(format!("{}: {topic} at log time {log_time} ns: {e}", path.display()))
}

/// An MCAP log read as an RGB-D sequence.
pub struct RgbdLog {
    pub path: PathBuf,
    pub color_topic: String,
    pub depth_topic: String,
    color_source: Source,
    depth_source: Source,
    pub info: ros::CameraInfo,
    /// Every topic of the log: (topic, schema name, message count), sorted by topic.
    pub topics: Vec<(String, String, u64)>,
    /// Problems that did not stop reading (a truncated file, frames without a pose).
    pub warnings: Vec<String>,
    plan: Vec<Planned>,
    cursor: Option<Cursor>,
}

struct Cursor {
    reader: stream::Messages,
    seen: FxHashMap<String, usize>,
    pending_color: FxHashMap<usize, (Vec<u8>, usize, usize)>,
    pending_depth: FxHashMap<usize, (Vec<f32>, usize, usize)>,
    next: usize,
}

impl RgbdLog {
    /// Reads the log once for its topics, camera info and poses, and plans the frames.
    pub fn open(path: &Path, options: &RgbdOptions) -> Result<Self> {
        let index::Index { images, infos, poses, tree, schemas, counts, mut warnings } = index::index(path)?;
        if schemas.is_empty() {
            let why = warnings.first().cloned().unwrap_or_else(|| "the log holds no messages".into());
            return Err(Error::invalid(why));
        }
        let mut topics: Vec<(String, String, u64)> =
            schemas.iter().map(|(t, s)| (t.clone(), s.clone(), counts.get(t).copied().unwrap_or(0))).collect();
        topics.sort();
        let listing = || {
            let mut all: Vec<String> = topics.iter().map(|(t, s, n)| format!("  {t} ({s}, {n} messages)")).collect();
            all.sort();
            all.join("\n")
        };
        let choose = |given: &Option<String>, what: &str, option: &str, ok: &dyn Fn(&str) -> bool| {
            if let Some(t) = given {
                return if schemas.contains_key(t) {
                    Ok(t.clone())
                } else {
                    Err(Error::invalid(format!("{}: no topic {t}; topics:\n{}", path.display(), listing())))
                };
            }
            let mut found: Vec<&String> = schemas.keys().filter(|t| ok(t)).collect();
            found.sort();
            match found.as_slice() {
                [one] => Ok((*one).clone()),
                [] => Err(Error::invalid(format!("{}: no {what} topic; topics:\n{}", path.display(), listing()))),
                many => Err(Error::invalid(format!(
                    "{}: several {what} topics ({}): choose one with {option}",
                    path.display(),
                    many.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", ")
                ))),
            }
        };
        let kind = |t: &str, depth: bool| images.get(t).is_some_and(|v| v[0].is_depth == depth);
        let color_topic = choose(&options.color_topic, "colour image", "--color-topic", &|t| kind(t, false))?;
        let depth_topic = choose(&options.depth_topic, "depth image", "--depth-topic", &|t| kind(t, true))?;
        let (colors, depths) = match (images.get(&color_topic), images.get(&depth_topic)) {
            (Some(c), Some(d)) => (c, d),
            _ => return Err(Error::invalid(format!("{}: the colour and depth topics must be images", path.display()))),
        };
        let info_topic = choose(&options.info_topic, "camera info", "--info-topic", &|t| infos.contains_key(t))
            .or_else(|e| {
                // Several cameras: the info beside the depth topic (same namespace).
                let ns = depth_topic.rsplit_once('/').map_or("", |p| p.0);
                let near: Vec<&String> = infos.keys().filter(|t| t.starts_with(ns) && !ns.is_empty()).collect();
                if options.info_topic.is_none() && near.len() == 1 {
                    Ok(near[0].clone())
                } else {
                    Err(e)
                }
            })?;
        let info = infos[&info_topic].clone();
        let (w, h) = (depths[0].width, depths[0].height);
        let sized = !colors[0].source.compressed && !depths[0].source.compressed; // else checked per frame
        if sized && (colors[0].width, colors[0].height) != (w, h) {
            return Err(Error::invalid(format!(
                "{}: colour is {}x{} but depth is {w}x{h}: semlaps needs depth registered to colour",
                path.display(),
                colors[0].width,
                colors[0].height
            )));
        }
        if !depths[0].source.compressed && (info.width, info.height) != (w, h) && info.width != 0 {
            return Err(Error::invalid(format!(
                "{}: {info_topic} describes {}x{} images, the depth images are {w}x{h}",
                path.display(),
                info.width,
                info.height
            )));
        }
        if info.d.iter().any(|&c| c != 0.0) {
            return Err(Error::invalid(format!(
                "{}: {info_topic} has lens distortion ({} {:?}); semlaps needs rectified images",
                path.display(),
                info.distortion_model,
                info.d
            )));
        }

        // Poses: a pose topic when asked for (or when there is no transform tree), else the tree.
        let pose_topic = match (&options.pose_topic, tree.is_empty()) {
            (Some(t), _) => Some(choose(&Some(t.clone()), "pose", "--pose-topic", &|_| true)?),
            (None, true) => Some(choose(&None, "pose (no /tf either)", "--pose-topic", &|t| poses.contains_key(t))?),
            (None, false) => None,
        };
        let camera_frame = options.camera_frame.clone().unwrap_or_else(|| depths[0].frame_id.clone());
        let pose_at = |stamp: i64| -> std::result::Result<Isometry3<f64>, String> {
            match &pose_topic {
                Some(t) => interpolate(poses.get(t).map_or(&[][..], |v| v.as_slice()), stamp, 50_000_000),
                None => {
                    let world = match &options.world_frame {
                        Some(w) => w.clone(),
                        None => tree.root(&camera_frame, stamp)?,
                    };
                    tree.lookup(&world, &camera_frame, stamp)
                }
            }
        };
        let tolerance = options.tolerance_ns.unwrap_or(20_000_000);
        let mut plan = Vec::new();
        let mut no_pose = 0;
        let mut unpaired = 0;
        for (di, d) in depths.iter().enumerate() {
            let ci = colors.partition_point(|c| c.stamp < d.stamp);
            let best = [ci.checked_sub(1), (ci < colors.len()).then_some(ci)]
                .into_iter()
                .flatten()
                .min_by_key(|&j| (colors[j].stamp - d.stamp).abs());
            let Some(ci) = best.filter(|&j| (colors[j].stamp - d.stamp).abs() <= tolerance) else {
                unpaired += 1;
                continue;
            };
            match pose_at(d.stamp) {
                Ok(pose) => plan.push(Planned { color: ci, depth: di, stamp: d.stamp, pose }),
                Err(_) => no_pose += 1,
            }
        }
        if unpaired > 0 {
            warnings.push(format!("{unpaired} depth image(s) without a colour image within {tolerance} ns: skipped"));
        }
        if no_pose > 0 {
            warnings.push(format!("{no_pose} frame(s) without a camera pose at their time: skipped"));
        }
        if plan.is_empty() {
            let why =
                pose_at(depths[0].stamp).err().unwrap_or_else(|| "no colour image pairs with a depth image".into());
            return Err(Error::invalid(format!("{}: no usable frame ({why})", path.display())));
        }
        let (color_source, depth_source) = (colors[0].source, depths[0].source);
        Ok(RgbdLog {
            path: path.to_path_buf(),
            color_topic,
            depth_topic,
            color_source,
            depth_source,
            info,
            topics,
            warnings,
            plan,
            cursor: None,
        })
    }

    pub fn len(&self) -> usize {
        self.plan.len()
    }

    pub fn is_empty(&self) -> bool {
        self.plan.is_empty()
    }

    pub fn stamps(&self) -> Vec<i64> {
        self.plan.iter().map(|p| p.stamp).collect()
    }

    /// Frame `i`. Reading forward is a stream; going back restarts it from the file start.
    pub fn frame(&mut self, i: usize) -> Result<RgbdFrame> {
        if i >= self.plan.len() {
            return Err(Error::invalid(format!("frame {i} out of range (the log has {})", self.plan.len())));
        }
        if self.cursor.as_ref().is_none_or(|c| c.next > i) {
            self.cursor = Some(Cursor {
                reader: stream::Messages::open(&self.path)?,
                seen: FxHashMap::default(),
                pending_color: FxHashMap::default(),
                pending_depth: FxHashMap::default(),
                next: 0,
            });
        }
        loop {
            let cursor = self.cursor.as_mut().expect("cursor set");
            let want = self.plan[cursor.next];
            if cursor.pending_color.contains_key(&want.color) && cursor.pending_depth.contains_key(&want.depth) {
                let (color, w, h) = cursor.pending_color[&want.color].clone();
                let (depth, dw, dh) = cursor.pending_depth.remove(&want.depth).expect("present");
                // Later frames may reuse a colour image only if they pair with the same one.
                if self.plan.get(cursor.next + 1).is_none_or(|p| p.color != want.color) {
                    cursor.pending_color.remove(&want.color);
                }
                cursor.next += 1;
                if (w, h) != (dw, dh) {
                    return Err(Error::invalid(format!("frame {i}: colour {w}x{h} and depth {dw}x{dh} differ")));
                }
                if cursor.next - 1 == i {
                    return Ok(RgbdFrame { stamp: want.stamp, width: w, height: h, color, depth, pose: want.pose });
                }
                continue;
            }
            let Some(message) = cursor.reader.next() else {
                return Err(Error::invalid(format!("{}: frame {i} is missing from the log", self.path.display())));
            };
            let m = message?;
            let topic = &m.topic;
            if topic != &self.color_topic && topic != &self.depth_topic {
                continue;
            }
            let n = cursor.seen.entry(topic.clone()).or_insert(0);
            let seq = *n;
            *n += 1;
            // Only the images the plan still needs are decoded.
            let needed = |f: &dyn Fn(&Planned) -> usize| self.plan[cursor.next..].iter().any(|p| f(p) == seq);
            let err = |e: String| bad(&self.path, topic, m.log_time, e);
            if topic == &self.color_topic && needed(&|p| p.color) {
                cursor.pending_color.insert(seq, self.color_source.color(&m.data).map_err(err)?);
            } else if topic == &self.depth_topic && needed(&|p| p.depth) {
                cursor.pending_depth.insert(seq, self.depth_source.depth(&m.data).map_err(err)?);
            }
        }
    }
}

/// A pose stream sampled at `stamp` (interpolated; held within `slack` of its ends).
fn interpolate(samples: &[ros::Transform], stamp: i64, slack: i64) -> std::result::Result<Isometry3<f64>, String> {
    let mut tree = tf::TransformTree::new(slack);
    for s in samples {
        let mut t = s.clone();
        t.header.frame_id = "world".into();
        t.child_frame_id = "camera".into();
        tree.add(&t, false);
    }
    tree.finish();
    tree.lookup("world", "camera", stamp)
}

fn rows<'a>(im: &ros::Image<'a>, bytes_per_pixel: usize) -> std::result::Result<Vec<&'a [u8]>, String> {
    let (w, h, step) = (im.width as usize, im.height as usize, im.step as usize);
    let needed = step.saturating_mul(h.saturating_sub(1)).saturating_add(w.saturating_mul(bytes_per_pixel));
    if step < w.saturating_mul(bytes_per_pixel) || im.data.len() < needed || (h > 0 && w == 0) {
        return Err(format!(
            "{}x{} {} image with step {step} needs more than its {} bytes",
            w,
            h,
            im.encoding,
            im.data.len()
        ));
    }
    Ok((0..h).map(|r| &im.data[r * step..r * step + w * bytes_per_pixel]).collect())
}

/// RGB bytes from a colour image (rgb8, bgr8, rgba8, bgra8, mono8), row padding removed.
pub fn decode_color(im: &ros::Image) -> std::result::Result<Vec<u8>, String> {
    let (bpp, order): (usize, [usize; 3]) = match im.encoding.as_str() {
        "rgb8" => (3, [0, 1, 2]),
        "bgr8" => (3, [2, 1, 0]),
        "rgba8" => (4, [0, 1, 2]),
        "bgra8" => (4, [2, 1, 0]),
        "mono8" => (1, [0, 0, 0]),
        e => return Err(format!("unsupported colour encoding {e}")),
    };
    let rows = rows(im, bpp)?; // checks the size first: the header may lie
    let mut out = Vec::with_capacity(im.width as usize * im.height as usize * 3);
    for row in rows {
        if bpp == 3 && order == [0, 1, 2] {
            out.extend_from_slice(row); // rgb8: rows as they are
        } else {
            for px in row.chunks_exact(bpp) {
                out.extend(order.map(|c| px[c]));
            }
        }
    }
    Ok(out)
}

/// Depth in metres (0 = invalid) from a 16UC1 (millimetres) or 32FC1 (metres) image.
pub fn decode_depth(im: &ros::Image) -> std::result::Result<Vec<f32>, String> {
    let big = im.is_bigendian;
    let mut out = Vec::new();
    match im.encoding.as_str() {
        "16UC1" | "mono16" => {
            for row in rows(im, 2)? {
                out.extend(row.chunks_exact(2).map(|b| {
                    let v = if big { u16::from_be_bytes([b[0], b[1]]) } else { u16::from_le_bytes([b[0], b[1]]) };
                    v as f32 / 1000.0
                }));
            }
        }
        "32FC1" => {
            for row in rows(im, 4)? {
                out.extend(row.chunks_exact(4).map(|b| {
                    let b = [b[0], b[1], b[2], b[3]];
                    let v = if big { f32::from_be_bytes(b) } else { f32::from_le_bytes(b) };
                    if v.is_finite() && v > 0.0 {
                        v
                    } else {
                        0.0
                    }
                }));
            }
        }
        e => return Err(format!("unsupported depth encoding {e}")),
    }
    Ok(out)
}
