//! The first pass over a log: every image's stamp and frame, the camera infos, the
//! transforms and poses. Image stamps live in the messages (the header stamp, which poses
//! are looked up at, is not the log time), so every chunk must be decompressed. When the
//! log has a summary with a chunk index (what a completed recording has), the chunks are
//! read and parsed in parallel; otherwise (a log cut off by a crash) the log is streamed
//! and whatever precedes the cut is kept.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mcap::sans_io::summary_reader::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};
use rayon::prelude::*;
use rustc_hash::FxHashMap;

use super::{bad, cdr, compressed, foxglove, ros, tf, ImageMeta, Source, DEPTH_ENCODINGS};
use crate::{Error, Result};

/// What one message contributes to the index.
enum Item {
    Image(ImageMeta),
    Info(ros::CameraInfo),
    Transforms(Vec<ros::Transform>),
    Pose(ros::Transform),
    Other,
}

/// Everything the first pass learns, per topic.
#[derive(Default)]
pub(super) struct Index {
    pub images: FxHashMap<String, Vec<ImageMeta>>,
    pub infos: FxHashMap<String, ros::CameraInfo>,
    pub poses: FxHashMap<String, Vec<ros::Transform>>,
    pub tree: tf::TransformTree,
    pub schemas: FxHashMap<String, String>,
    pub counts: FxHashMap<String, u64>,
    pub warnings: Vec<String>,
}

impl Index {
    fn add(&mut self, topic: &str, schema: &str, item: Item) {
        match self.counts.get_mut(topic) {
            Some(n) => *n += 1,
            None => {
                self.counts.insert(topic.to_string(), 1);
                self.schemas.insert(topic.to_string(), schema.to_string());
            }
        }
        match item {
            Item::Image(meta) => self.images.entry(topic.to_string()).or_default().push(meta),
            Item::Info(info) => {
                self.infos.entry(topic.to_string()).or_insert(info);
            }
            Item::Transforms(ts) => {
                for t in ts {
                    self.tree.add(&t, topic.ends_with("tf_static"));
                }
            }
            Item::Pose(t) => self.poses.entry(topic.to_string()).or_default().push(t),
            Item::Other => {}
        }
    }
}

fn image_source(schema: &str) -> Option<Source> {
    if ros::type_is(schema, "sensor_msgs", "Image") {
        Some(Source { compressed: false, protobuf: false })
    } else if ros::type_is(schema, "sensor_msgs", "CompressedImage") {
        Some(Source { compressed: true, protobuf: false })
    } else if schema == "foxglove.RawImage" {
        Some(Source { compressed: false, protobuf: true })
    } else if schema == "foxglove.CompressedImage" {
        Some(Source { compressed: true, protobuf: true })
    } else {
        None
    }
}

fn extract(path: &Path, topic: &str, schema: &str, log_time: u64, data: &[u8]) -> Result<Item> {
    let err = |e: cdr::CdrError| bad(path, topic, log_time, e);
    if let Some(source) = image_source(schema) {
        let meta = if source.compressed {
            let im = source.packed(data).map_err(err)?;
            let is_depth = compressed::is_depth(&im.format);
            ImageMeta { stamp: im.header.stamp, frame_id: im.header.frame_id, width: 0, height: 0, is_depth, source }
        } else {
            let im = source.raw(data).map_err(err)?;
            let is_depth = DEPTH_ENCODINGS.contains(&im.encoding.as_str());
            let (width, height) = (im.width, im.height);
            ImageMeta { stamp: im.header.stamp, frame_id: im.header.frame_id, width, height, is_depth, source }
        };
        return Ok(Item::Image(meta));
    }
    Ok(match schema {
        "foxglove.CameraCalibration" => Item::Info(foxglove::camera_calibration(data).map_err(err)?),
        "foxglove.FrameTransform" => Item::Transforms(vec![foxglove::frame_transform(data).map_err(err)?]),
        "foxglove.FrameTransforms" => Item::Transforms(foxglove::frame_transforms(data).map_err(err)?),
        s if ros::type_is(s, "sensor_msgs", "CameraInfo") => Item::Info(ros::camera_info(data).map_err(err)?),
        s if ros::type_is(s, "tf2_msgs", "TFMessage") => Item::Transforms(ros::tf_message(data).map_err(err)?),
        s if ros::type_is(s, "geometry_msgs", "PoseStamped") => {
            let (header, pose) = ros::pose_stamped(data).map_err(err)?;
            Item::Pose(ros::Transform { header, child_frame_id: String::new(), transform: pose })
        }
        s if ros::type_is(s, "nav_msgs", "Odometry") => Item::Pose(ros::odometry(data).map_err(err)?),
        _ => Item::Other,
    })
}

/// The first pass over the log at `path`.
pub(super) fn index(path: &Path) -> Result<Index> {
    let mut index = Index::default();
    match summary(path)? {
        Some(summary) if indexes_every_chunk(&summary) => by_chunks(path, &summary, &mut index)?,
        _ => streamed(path, &mut index)?,
    }
    index.tree.finish();
    Ok(index)
}

fn streamed(path: &Path, index: &mut Index) -> Result<()> {
    for message in super::stream::Messages::open(path)? {
        let m = match message {
            Ok(m) => m,
            Err(e) => {
                let prefix = format!("{}: ", path.display());
                let why = e.to_string();
                let why = why.strip_prefix(&prefix).unwrap_or(&why);
                index.warnings.push(format!("{prefix}stopped reading: {why} (the log is truncated or corrupted)"));
                break;
            }
        };
        let item = extract(path, &m.topic, &m.schema, m.log_time, &m.data)?;
        index.add(&m.topic, &m.schema, item);
    }
    Ok(())
}

/// The summary section, if the log has one (`None` also for a log cut short: no footer).
fn summary(path: &Path) -> Result<Option<mcap::Summary>> {
    let io = |source| Error::Io { path: path.to_path_buf(), source };
    let mut file = File::open(path).map_err(io)?;
    let size = file.metadata().map_err(io)?.len();
    let options = SummaryReaderOptions::default().with_file_size(size).with_record_length_limit(super::limit(size));
    let mut reader = SummaryReader::new_with_options(options);
    while let Some(event) = reader.next_event() {
        match event {
            Ok(SummaryReadEvent::ReadRequest(n)) => {
                let got = file.read(reader.insert(n)).map_err(io)?;
                reader.notify_read(got);
            }
            Ok(SummaryReadEvent::SeekRequest(to)) => {
                let at = file.seek(to).map_err(io)?;
                reader.notify_seeked(at);
            }
            Err(_) => return Ok(None), // no usable footer or summary: stream instead
        }
    }
    Ok(reader.finish())
}

/// Whether the chunks can be read on their own: there are some, and the summary lists
/// every channel their messages use (channels defined only inside chunks need a stream).
fn indexes_every_chunk(summary: &mcap::Summary) -> bool {
    !summary.chunk_indexes.is_empty()
        && summary
            .chunk_indexes
            .iter()
            .all(|c| c.message_index_offsets.keys().all(|id| summary.channels.contains_key(id)))
}

type ChunkItems = Vec<(u16, Item)>;

fn by_chunks(path: &Path, summary: &mcap::Summary, index: &mut Index) -> Result<()> {
    let mut chunks: Vec<&mcap::records::ChunkIndex> = summary.chunk_indexes.iter().collect();
    chunks.sort_by_key(|c| c.chunk_start_offset); // file order, as a stream would see them
    let names = |id: u16| -> Result<(&str, &str)> {
        let channel = summary.channels.get(&id).ok_or_else(|| {
            Error::invalid(format!("{}: a message on channel {id}, which the summary does not list", path.display()))
        })?;
        Ok((channel.topic.as_str(), channel.schema.as_ref().map_or("", |s| s.name.as_str())))
    };
    let per_chunk: Vec<Result<ChunkItems>> = chunks
        .par_iter()
        .map(|c| {
            let mut items = Vec::new();
            for_each_message(path, c, |channel, log_time, data| {
                let (topic, schema) = names(channel)?;
                items.push((channel, extract(path, topic, schema, log_time, data)?));
                Ok(())
            })?;
            Ok(items)
        })
        .collect();
    for items in per_chunk {
        for (channel, item) in items? {
            let (topic, schema) = names(channel)?;
            index.add(topic, schema, item);
        }
    }
    Ok(())
}

/// Calls `f(channel, log_time, data)` for every message of one chunk, read from its own
/// file handle (chunks are read in parallel).
fn for_each_message(
    path: &Path,
    chunk: &mcap::records::ChunkIndex,
    mut f: impl FnMut(u16, u64, &[u8]) -> Result<()>,
) -> Result<()> {
    let io = |source| Error::Io { path: path.to_path_buf(), source };
    let corrupt = |e: &dyn std::fmt::Display| {
        Error::invalid(format!("{}: the chunk at byte {}: {e}", path.display(), chunk.chunk_start_offset))
    };
    let mut file = File::open(path).map_err(io)?;
    let size = file.metadata().map_err(io)?.len();
    if chunk.chunk_start_offset.saturating_add(chunk.chunk_length) > size
        || chunk.chunk_length > super::limit(size) as u64
    {
        return Err(corrupt(&"the summary places it outside the file"));
    }
    let mut bytes = vec![0u8; chunk.chunk_length as usize];
    file.seek(SeekFrom::Start(chunk.chunk_start_offset)).map_err(io)?;
    file.read_exact(&mut bytes).map_err(io)?;
    let options = LinearReaderOptions::default()
        .with_skip_start_magic(true)
        .with_skip_end_magic(true)
        .with_record_length_limit(super::limit(size))
        .with_prevalidate_chunk_crcs(true);
    let mut reader = LinearReader::new_with_options(options);
    let mut fed = false;
    while let Some(event) = reader.next_event() {
        match event.map_err(|e| corrupt(&e))? {
            LinearReadEvent::ReadRequest(n) => {
                if fed {
                    reader.notify_read(0); // all of it is in: the end of the input
                    continue;
                }
                let buf = reader.insert(bytes.len().max(n));
                buf[..bytes.len()].copy_from_slice(&bytes);
                reader.notify_read(bytes.len());
                fed = true;
            }
            LinearReadEvent::Record { opcode, data } => {
                let record = super::stream::parse_record(opcode, data).map_err(|e| corrupt(&e))?;
                if let Some(Record::Message { header, data }) = record {
                    f(header.channel_id, header.log_time, &data)?;
                }
            }
        }
    }
    Ok(())
}
