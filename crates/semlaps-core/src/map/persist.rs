//! Saving and loading a whole map.
//!
//! Format (little endian), version 1:
//! `b"SEMLAPS-MAP\0"`, u32 version, the config (voxel_size, truncation_voxels, max_weight,
//! min_depth, max_depth as f32; max_blocks u64; num_classes u32), u64 frames, u64 revision,
//! u64 block count, then per block: key (3 x i32), u64 revision, tsdf, weight (512 f32
//! each), colour (512 x 3 f32), u8 has-labels and, if set, u32 labelled count n, 512 u16
//! slots, n x classes f32 probabilities, n u32 observation counts; last, a CRC-32 of all
//! preceding bytes. Files are written to a temporary name and renamed into place, and a
//! file that is truncated or altered fails the checksum and is refused whole.

use std::path::Path;

use super::{argmax, Block, BlockKey, LabelStore, MapConfig, VoxelMap, BLOCK_VOXELS};
use crate::{Error, Result};

const MAGIC: &[u8; 12] = b"SEMLAPS-MAP\0";
pub const VERSION: u32 = 1;

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> Error + '_ {
    move |source| Error::Io { path: path.to_path_buf(), source }
}

struct Writer(Vec<u8>);

impl Writer {
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn u16(&mut self, v: u16) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn i32(&mut self, v: i32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f32s(&mut self, v: &[f32]) {
        self.0.reserve(4 * v.len());
        for x in v {
            self.0.extend_from_slice(&x.to_le_bytes());
        }
    }
}

struct Reader<'a> {
    data: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.data.len());
        let end = end.ok_or_else(|| Error::invalid("map file ends early (truncated)"))?;
        let s = &self.data[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16> {
        Ok(u16::from_le_bytes(self.take(2)?.try_into().expect("2 bytes")))
    }
    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().expect("8 bytes")))
    }
    fn i32(&mut self) -> Result<i32> {
        Ok(i32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }
    fn f32(&mut self) -> Result<f32> {
        Ok(f32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }
    fn f32s(&mut self, out: &mut [f32]) -> Result<()> {
        let bytes = self.take(4 * out.len())?;
        for (o, b) in out.iter_mut().zip(bytes.chunks_exact(4)) {
            *o = f32::from_le_bytes(b.try_into().expect("4 bytes"));
        }
        Ok(())
    }
}

/// The map as bytes (with checksum).
pub fn encode(map: &VoxelMap) -> Vec<u8> {
    let c = &map.config;
    let mut w = Writer(Vec::with_capacity(64 + map.blocks.len() * 20 * BLOCK_VOXELS));
    w.0.extend_from_slice(MAGIC);
    w.u32(VERSION);
    w.f32s(&[c.voxel_size, c.truncation_voxels, c.max_weight, c.min_depth, c.max_depth]);
    w.u64(c.max_blocks as u64);
    w.u32(c.num_classes as u32);
    w.u64(map.frames);
    w.u64(map.revision);
    w.u64(map.blocks.len() as u64);
    for ((key, b), &revision) in map.keys.iter().zip(&map.blocks).zip(&map.revisions) {
        key.iter().for_each(|&k| w.i32(k));
        w.u64(revision);
        w.f32s(&b.tsdf);
        w.f32s(&b.weight);
        w.f32s(b.color.as_flattened());
        match &b.labels {
            None => w.u8(0),
            Some(l) => {
                w.u8(1);
                w.u32(l.observations.len() as u32);
                l.slot.iter().for_each(|&s| w.u16(s));
                w.f32s(&l.probs);
                l.observations.iter().for_each(|&o| w.u32(o));
            }
        }
    }
    let crc = crc32fast::hash(&w.0);
    w.u32(crc);
    w.0
}

/// A map from bytes written by [`encode`]; refuses anything truncated, altered or of another version.
pub fn decode(data: &[u8]) -> Result<VoxelMap> {
    if data.len() < MAGIC.len() + 8 || &data[..MAGIC.len()] != MAGIC {
        return Err(Error::invalid("not a semlaps map file (bad magic)"));
    }
    let (body, tail) = data.split_at(data.len() - 4);
    let stored = u32::from_le_bytes(tail.try_into().expect("4 bytes"));
    if crc32fast::hash(body) != stored {
        return Err(Error::invalid("map file is corrupted or truncated (checksum mismatch)"));
    }
    let mut r = Reader { data: body, at: MAGIC.len() };
    let version = r.u32()?;
    if version != VERSION {
        return Err(Error::invalid(format!("map file has format version {version}, this build reads {VERSION}")));
    }
    let config = MapConfig {
        voxel_size: r.f32()?,
        truncation_voxels: r.f32()?,
        max_weight: r.f32()?,
        min_depth: r.f32()?,
        max_depth: r.f32()?,
        max_blocks: r.u64()? as usize,
        num_classes: r.u32()? as usize,
    };
    let mut map = VoxelMap::new(config)?;
    map.frames = r.u64()?;
    map.revision = r.u64()?;
    let n = r.u64()? as usize;
    if n > map.config.max_blocks {
        return Err(Error::invalid(format!("map file holds {n} blocks, over its max_blocks")));
    }
    let c = map.config.num_classes;
    for _ in 0..n {
        let key: BlockKey = [r.i32()?, r.i32()?, r.i32()?];
        let mut b = Block::new();
        let revision = r.u64()?;
        r.f32s(&mut b.tsdf)?;
        r.f32s(&mut b.weight)?;
        b.refresh_masks(map.config.label_band());
        r.f32s(b.color.as_flattened_mut())?;
        if r.u8()? == 1 {
            let count = r.u32()? as usize;
            let mut store = LabelStore::new();
            for s in store.slot.iter_mut() {
                *s = r.u16()?;
                if *s != LabelStore::NONE && *s as usize >= count {
                    return Err(Error::invalid("map file has a label slot out of range"));
                }
            }
            store.probs = vec![0.0; count * c];
            r.f32s(&mut store.probs)?;
            store.observations = (0..count).map(|_| r.u32()).collect::<Result<_>>()?;
            store.class = store.probs.chunks_exact(c).map(|p| argmax(p) as u8).collect();
            b.labels = Some(store);
        }
        if map.index.contains_key(&key) {
            return Err(Error::invalid(format!("map file repeats block {key:?}")));
        }
        map.push_block(key, b, revision);
    }
    if r.at != body.len() {
        return Err(Error::invalid("map file has trailing bytes"));
    }
    Ok(map)
}

/// Writes the map to `path` atomically (temporary file, then rename).
pub fn save(map: &VoxelMap, path: &Path) -> Result<()> {
    let bytes = encode(map);
    let tmp = path.with_extension("tmp-semlaps");
    std::fs::write(&tmp, &bytes).map_err(io_err(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io_err(path))
}

pub fn load(path: &Path) -> Result<VoxelMap> {
    let data = std::fs::read(path).map_err(io_err(path))?;
    decode(&data).map_err(|e| match e {
        Error::InvalidInput(msg) => Error::invalid(format!("{}: {msg}", path.display())),
        other => other,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Intrinsics;
    use crate::map::fusion::ProbabilityImage;
    use nalgebra::Isometry3;

    fn sample_map() -> VoxelMap {
        let k = Intrinsics::scannet_like(40, 30);
        let mut map = VoxelMap::new(MapConfig::default()).unwrap();
        let depth = vec![1.2; 1200];
        map.integrate(&depth, Some(&vec![200u8; 3600]), &k, &Isometry3::identity()).unwrap();
        let probs: Vec<f32> = (0..1200 * 21).map(|i| (i % 21) as f32 / 210.0).collect();
        let img = ProbabilityImage { data: &probs, width: 40, height: 30, classes: 21 };
        map.fuse(&img, &depth, &k, &Isometry3::identity(), 0.05).unwrap();
        map
    }

    #[test]
    fn round_trip_is_exact() {
        let map = sample_map();
        let bytes = encode(&map);
        let back = decode(&bytes).unwrap();
        assert_eq!(encode(&back), bytes);
        assert_eq!((back.block_count(), back.frame_count(), back.revision()), (map.block_count(), 1, 2));
        // Per-block revisions too: the fused blocks changed after the integration.
        assert!(!map.changed_blocks(1).is_empty());
        assert_eq!(back.changed_blocks(1), map.changed_blocks(1));
        assert_eq!(back.changed_blocks(0), map.changed_blocks(0));
        // The classes, which are not written, come back from the probabilities.
        let (a, b) = (map.mesh(0.0), back.mesh(0.0));
        assert!(a.labels.iter().any(|&l| l != 0));
        assert_eq!(a.labels, b.labels);
    }

    #[test]
    fn face_slots_name_the_blocks_across_each_face_as_blocks_appear_and_after_a_load() {
        let k = Intrinsics::scannet_like(40, 30);
        let mut map = sample_map();
        let depth: Vec<f32> = (0..1200).map(|i| 0.8 + 0.01 * (i % 40) as f32).collect();
        map.integrate(&depth, None, &k, &Isometry3::translation(0.2, 0.1, 0.0)).unwrap();
        let back = decode(&encode(&map)).unwrap();
        for m in [&map, &back] {
            let mut linked = 0;
            for (i, key) in m.keys.iter().enumerate() {
                for face in 0..6 {
                    let want = m.index.get(&crate::map::face_neighbour(*key, face)).copied();
                    assert_eq!(m.faces[i][face], want.unwrap_or(u32::MAX), "block {key:?}, face {face}");
                    linked += want.is_some() as usize;
                }
            }
            assert!(linked > m.block_count(), "{linked} links among {} blocks", m.block_count());
        }
    }

    #[test]
    fn truncated_or_altered_files_are_refused() {
        let bytes = encode(&sample_map());
        for cut in [0, 10, bytes.len() / 2, bytes.len() - 1] {
            assert!(decode(&bytes[..cut]).is_err(), "cut at {cut}");
        }
        let mut bad = bytes.clone();
        bad[bytes.len() / 3] ^= 0x10;
        assert!(decode(&bad).unwrap_err().to_string().contains("checksum"));
        let mut other = bytes.clone();
        other[0] = b'X';
        assert!(decode(&other).unwrap_err().to_string().contains("magic"));
    }
}
