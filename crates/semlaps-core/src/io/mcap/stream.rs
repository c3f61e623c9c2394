//! The messages of a log in file order, streamed chunk by chunk (memory bounded by the
//! largest chunk). Built on the `mcap` crate's sans-io reader, parsing only the records a
//! message stream needs (schemas, channels, messages): other records, such as
//! attachments, are skipped unparsed, so that malformed ones cannot stop (or, through a
//! parser bug, crash) the reading of images.

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use mcap::records::{op, Record};
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use rustc_hash::FxHashMap;

use crate::{Error, Result};

/// A record a message stream needs (schema, channel, message), parsed; `None` for any
/// other record, which is left unparsed (the crate's parsers of some panic on bad input).
pub(super) fn parse_record(opcode: u8, data: &[u8]) -> mcap::McapResult<Option<Record<'_>>> {
    if matches!(opcode, op::SCHEMA | op::CHANNEL | op::MESSAGE) {
        mcap::parse_record(opcode, data).map(Some)
    } else {
        Ok(None)
    }
}

/// One message: its channel's topic and schema name, log time and payload.
pub(super) struct Message {
    pub topic: String,
    pub schema: String,
    pub log_time: u64,
    pub data: Vec<u8>,
}

pub(super) struct Messages {
    path: PathBuf,
    file: BufReader<File>,
    reader: LinearReader,
    schemas: FxHashMap<u16, String>,
    channels: FxHashMap<u16, (String, u16)>,
    done: bool,
}

impl Messages {
    pub fn open(path: &Path) -> Result<Self> {
        let io = |source| Error::Io { path: path.to_path_buf(), source };
        let file = File::open(path).map_err(io)?;
        let limit = super::limit(file.metadata().map_err(io)?.len());
        let options = LinearReaderOptions::default().with_record_length_limit(limit).with_prevalidate_chunk_crcs(true);
        Ok(Messages {
            path: path.to_path_buf(),
            file: BufReader::with_capacity(1 << 20, file),
            reader: LinearReader::new_with_options(options),
            schemas: FxHashMap::default(),
            channels: FxHashMap::default(),
            done: false,
        })
    }

    fn step(&mut self) -> Result<Option<Message>> {
        let invalid = |path: &Path, e: &dyn std::fmt::Display| Error::invalid(format!("{}: {e}", path.display()));
        while let Some(event) = self.reader.next_event() {
            match event.map_err(|e| invalid(&self.path, &e))? {
                LinearReadEvent::ReadRequest(n) => {
                    let got = self
                        .file
                        .read(self.reader.insert(n))
                        .map_err(|source| Error::Io { path: self.path.clone(), source })?;
                    self.reader.notify_read(got);
                }
                LinearReadEvent::Record { opcode, data } => {
                    let Some(record) = parse_record(opcode, data).map_err(|e| invalid(&self.path, &e))? else {
                        continue;
                    };
                    match record {
                        Record::Schema { header, .. } => {
                            self.schemas.insert(header.id, header.name);
                        }
                        Record::Channel(c) => {
                            self.channels.insert(c.id, (c.topic, c.schema_id));
                        }
                        Record::Message { header, data } => {
                            let Some((topic, schema_id)) = self.channels.get(&header.channel_id) else {
                                let why =
                                    format!("a message on channel {} before its channel record", header.channel_id);
                                return Err(invalid(&self.path, &why));
                            };
                            let schema = self.schemas.get(schema_id).cloned().unwrap_or_default();
                            let (topic, log_time, data) = (topic.clone(), header.log_time, data.into_owned());
                            return Ok(Some(Message { topic, schema, log_time, data }));
                        }
                        _ => {}
                    }
                }
            }
        }
        Ok(None)
    }
}

impl Iterator for Messages {
    type Item = Result<Message>;

    /// The next message; after an error (a truncated or corrupted log) the stream ends.
    fn next(&mut self) -> Option<Result<Message>> {
        if self.done {
            return None;
        }
        let out = self.step().transpose();
        self.done = !matches!(out, Some(Ok(_)));
        out
    }
}
