//! The map's labels seen from a camera: a 2D label image for any frame, key-frame or
//! not, read from the map where the frame's depth lands. Each pixel with valid depth
//! is lifted to the voxel its depth point falls in and takes
//!
//! 1. the class of the segment there, where the caller gives segments classes (e.g.
//!    SegConvNet's): the segment of that voxel, or, as the point's voxel may lie just
//!    off the surface, of the nearest of its six face neighbours that is a surface
//!    element;
//! 2. else the fused class (the arg-max of the probabilities) of that voxel, or of the
//!    nearest labelled face neighbour (depth noise can put the point a voxel off the
//!    fused band);
//! 3. else 0: the map holds no label there (not yet seen by a key-frame).

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

use crate::camera::{Intrinsics, Pose};
use crate::map::{Block, BlockKey, VoxelMap, BLOCK_VOXELS};
use crate::segment::incremental::IncrementalQpos;
use crate::{Error, Result};

/// A class for each segment of `qpos`: `classes[id]` for segment `id`, where 0 (or an
/// id past the end) means none.
#[derive(Clone, Copy)]
pub struct SegmentClasses<'a> {
    pub qpos: &'a IncrementalQpos,
    pub classes: &'a [u8],
}

/// The label of every pixel of a `k.width` x `k.height` depth image (row-major, metres)
/// taken from camera-to-world `pose`: see the module doc. Pixels with depth outside
/// the map's range get 0.
pub fn labels_in_view(
    map: &VoxelMap,
    segments: Option<SegmentClasses<'_>>,
    depth: &[f32],
    k: &Intrinsics,
    pose: &Pose,
) -> Result<Vec<u8>> {
    k.validate()?;
    let (w, h) = (k.width, k.height);
    if depth.len() != w * h {
        return Err(Error::invalid(format!("depth has {} values, expected {w}x{h}", depth.len())));
    }
    let rot: Matrix3<f64> = pose.rotation.to_rotation_matrix().into_inner();
    let inv_size = 1.0 / map.config().voxel_size as f64;
    // World point -> voxel units (voxel v spans [v, v + 1) on each axis).
    let (rot, origin) = (rot * inv_size, pose.translation.vector * inv_size);
    let columns: Vec<f64> = (0..w).map(|u| (u as f64 - k.cx) / k.fx).collect();
    let mut out = vec![0u8; w * h];
    let band = BAND_ROWS * w.max(1);
    out.par_chunks_mut(band).zip(depth.par_chunks(band)).enumerate().for_each(|(b, (rows, d_rows))| {
        let mut look = Lookup::new(map, segments);
        for (r, (row, d_row)) in rows.chunks_mut(w).zip(d_rows.chunks(w)).enumerate() {
            let y = ((b * BAND_ROWS + r) as f64 - k.cy) / k.fy;
            for ((px, &d), &x) in row.iter_mut().zip(d_row).zip(&columns) {
                if map.config().valid_depth(d) {
                    let d = d as f64;
                    let q = rot * Vector3::new(x * d, y * d, d) + origin;
                    *px = look.label_at([q.x, q.y, q.z]);
                }
            }
        }
    });
    Ok(out)
}

/// Image rows looked up by one task, which share its cache of voxel labels: a voxel
/// spans a few pixels across and a few rows down. 16 rows and 1024 entries took less
/// time than 8 and 512 on 640x480 frames (the `map` bench): fewer voxels are met anew
/// in the next band.
const BAND_ROWS: usize = 16;

/// Entries of a task's direct-mapped cache of voxel labels.
const CACHED_VOXELS: usize = 1024;

/// Lookups of one band of rows. They keep the last blocks they read, and what each voxel
/// they met gives (`Answer`): neighbouring pixels mostly land in the same block, often
/// in the same voxel.
struct Lookup<'a> {
    map: &'a VoxelMap,
    segments: Option<SegmentClasses<'a>>,
    blocks: RecentBlocks<&'a Block>,
    elements: RecentBlocks<&'a [u32; BLOCK_VOXELS]>,
    cache: Vec<([i64; 3], Answer)>,
}

/// The last few blocks looked up (a voxel's face neighbours reach into up to three
/// blocks beside its own), with what the lookup found.
struct RecentBlocks<T> {
    entries: [(BlockKey, Option<T>); RECENT_BLOCKS],
    next: usize,
}

const RECENT_BLOCKS: usize = 4;

impl<T: Copy> Default for RecentBlocks<T> {
    fn default() -> Self {
        // No block has key i32::MIN on all axes within a map's range.
        RecentBlocks { entries: [([i32::MIN; 3], None); RECENT_BLOCKS], next: 0 }
    }
}

impl<T: Copy> RecentBlocks<T> {
    #[inline]
    fn get(&mut self, key: BlockKey, find: impl FnOnce(&BlockKey) -> Option<T>) -> Option<T> {
        if let Some(e) = self.entries.iter().find(|e| e.0 == key) {
            return e.1;
        }
        let found = find(&key);
        self.entries[self.next] = (key, found);
        self.next = (self.next + 1) % RECENT_BLOCKS;
        found
    }
}

/// The six face neighbours of a voxel, as offsets.
const FACES: [[i64; 3]; 6] = [[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]];

/// `x.floor() as i64` without the libm call that `f64::floor` compiles to on the
/// baseline x86-64 target (no SSE4.1 rounding instruction), once per pixel.
#[inline]
fn floor(x: f64) -> i64 {
    let i = x as i64;
    i - (x < i as f64) as i64
}

/// One rule's class for a voxel (its segment's, or its fused class): the voxel's own,
/// or else that of the face neighbour nearest to the point among those that have one,
/// which is all a point in the voxel needs to know.
#[derive(Clone, Copy, Debug, Default)]
struct Classes {
    /// Bit f: face neighbour f (`FACES`) has a class. Bit 7: every point gets `class[0]`,
    /// the voxel's own class or the one class all its neighbours that have one agree on.
    found: u8,
    class: [u8; 6],
}

impl Classes {
    const OWN: u8 = 1 << 7;

    /// The same class for every point.
    fn own(class: u8) -> Self {
        Classes { found: Self::OWN, class: [class, 0, 0, 0, 0, 0] }
    }

    /// The face neighbours' classes (`of` each); one class for all when they agree.
    fn of_faces(v: [i64; 3], mut of: impl FnMut([i64; 3]) -> Option<u8>) -> Self {
        let mut c = Classes::default();
        for (f, o) in FACES.iter().enumerate() {
            if let Some(class) = of([v[0] + o[0], v[1] + o[1], v[2] + o[2]]) {
                c.found |= 1 << f;
                c.class[f] = class;
            }
        }
        let mut present = (0..6).filter(|f| c.found & (1 << f) != 0).map(|f| c.class[f]);
        match present.next() {
            Some(first) if present.all(|x| x == first) => Classes::own(first),
            _ => c,
        }
    }

    /// The class of every point in the voxel, where it does not depend on the point.
    #[inline]
    fn constant(&self) -> Option<u8> {
        (self.found & Self::OWN != 0).then_some(self.class[0])
    }

    /// The class for point `q` (voxel units) in voxel `v`, if any: with several face
    /// neighbours, the nearest one's (the first in `FACES` order on a tie).
    #[inline]
    fn at(&self, v: [i64; 3], q: [f64; 3]) -> Option<u8> {
        if let Some(c) = self.constant() {
            return Some(c);
        }
        if self.found == 0 {
            return None;
        }
        let mut best: Option<(f64, u8)> = None;
        for (f, o) in FACES.iter().enumerate() {
            if self.found & (1 << f) != 0 {
                let d2: f64 = (0..3).map(|a| ((v[a] + o[a]) as f64 + 0.5 - q[a]).powi(2)).sum();
                if best.is_none_or(|(b, _)| d2 < b) {
                    best = Some((d2, self.class[f]));
                }
            }
        }
        best.map(|b| b.1)
    }
}

/// What a voxel gives the points that fall in it (see the module doc): the segment
/// rule's class where it is not 0, else the fused one's, else 0. It holds all that
/// depends on the map, so it is looked up once per voxel and cached whatever the point.
#[derive(Clone, Copy, Debug, Default)]
struct Answer {
    segment: Classes,
    fused: Classes,
}

impl Answer {
    #[inline]
    fn at(&self, v: [i64; 3], q: [f64; 3]) -> u8 {
        match self.segment.at(v, q) {
            Some(c) if c != 0 => c,
            _ => self.fused.at(v, q).unwrap_or(0),
        }
    }
}

/// The cache entry of voxel `v`.
#[inline]
fn cache_slot(v: [i64; 3]) -> usize {
    let h = (v[0] as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (v[1] as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (v[2] as u64).wrapping_mul(0x1656_67B1_9E37_79F9);
    (h >> 40) as usize % CACHED_VOXELS
}

impl<'a> Lookup<'a> {
    fn new(map: &'a VoxelMap, segments: Option<SegmentClasses<'a>>) -> Self {
        // No voxel lies at i64::MIN: every entry starts empty.
        let cache = vec![([i64::MIN; 3], Answer::default()); CACHED_VOXELS];
        Lookup { map, segments, blocks: RecentBlocks::default(), elements: RecentBlocks::default(), cache }
    }

    /// The label at point `q` in voxel units.
    #[inline]
    fn label_at(&mut self, q: [f64; 3]) -> u8 {
        let v = q.map(floor);
        let slot = cache_slot(v);
        if self.cache[slot].0 != v {
            self.cache[slot] = (v, self.answer(v));
        }
        self.cache[slot].1.at(v, q)
    }

    /// What voxel `v` gives. The segment rule takes the voxel's segment where it is an
    /// element (its class, even 0, ends that rule), else the nearest element among its
    /// face neighbours; the fused rule likewise with labelled voxels.
    fn answer(&mut self, v: [i64; 3]) -> Answer {
        let mut answer = Answer::default();
        if let Some(seg) = self.segments {
            let class = |s: u32| seg.classes.get(s as usize).copied().unwrap_or(0);
            answer.segment = match self.segment_of(v) {
                Some(s) => Classes::own(class(s)),
                None => Classes::of_faces(v, |n| self.segment_of(n).map(class)),
            };
            if let Some(1..) = answer.segment.constant() {
                return answer; // the fused rule is never reached
            }
        }
        answer.fused = match self.fused(v) {
            Some(c) => Classes::own(c),
            None => Classes::of_faces(v, |n| self.fused(n)),
        };
        answer
    }

    /// The segment voxel `v` is an element of, if any.
    fn segment_of(&mut self, v: [i64; 3]) -> Option<u32> {
        let qpos = self.segments?.qpos;
        let (key, i) = VoxelMap::locate(v);
        let elements = self.elements.get(key, |k| qpos.block_segments(k));
        elements.map(|e| e[i]).filter(|&s| s != u32::MAX)
    }

    /// The fused class of voxel `v`, if it has been labelled.
    fn fused(&mut self, v: [i64; 3]) -> Option<u8> {
        let (key, i) = VoxelMap::locate(v);
        let map = self.map;
        let block = self.blocks.get(key, |k| map.block(k));
        block?.labels.as_ref()?.class_of(i)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::{Fusion, MapConfig, ProbabilityImage};
    use crate::segment::QposConfig;
    use crate::synthetic::{render, trajectory, Scene, SceneConfig};

    /// Classes of the map: the generator's NYU40 ids.
    const CLASSES: usize = 41;

    struct Mapped {
        scene: Scene,
        k: Intrinsics,
        poses: Vec<Pose>,
        map: VoxelMap,
        qpos: IncrementalQpos,
    }

    /// A room mapped from every 4th frame of a walk, its labels fused from the
    /// renderer's own class image (nearly one-hot), and segmented.
    fn mapped() -> Mapped {
        let scene = Scene::generate(4, &SceneConfig::default());
        let k = Intrinsics::scannet_like(80, 60);
        let poses = trajectory::walk(&scene, 40, &Default::default());
        let mut map = VoxelMap::new(MapConfig { num_classes: CLASSES, ..Default::default() }).unwrap();
        let mut qpos = IncrementalQpos::new(QposConfig { expected_size: 20.0, ..Default::default() }, 9.0).unwrap();
        let mut since = 0;
        for pose in poses.iter().step_by(4) {
            let r = render::render(&scene, &k, pose);
            let blocks = map.integrate(&r.depth, Some(&r.color), &k, pose).unwrap().blocks;
            let probs: Vec<f32> = r
                .label
                .iter()
                .flat_map(|&l| (0..CLASSES).map(move |c| if c == l as usize { 0.9 } else { 0.0025 }))
                .collect();
            let img = ProbabilityImage { data: &probs, width: 80, height: 60, classes: CLASSES };
            let fusion =
                Fusion { probs: &img, depth: &r.depth, intrinsics: &k, pose, tolerance: 0.05, blocks: Some(&blocks) };
            qpos.update_from_map_and_fuse(&mut map, since, 1.0, &fusion).unwrap();
            since = map.revision();
        }
        Mapped { scene, k, poses, map, qpos }
    }

    #[test]
    fn fused_labels_seen_from_a_frame_between_key_frames_match_the_truth() {
        let m = mapped();
        // Frame 2 lies between the fused frames 0 and 4.
        let r = render::render(&m.scene, &m.k, &m.poses[2]);
        let labels = labels_in_view(&m.map, None, &r.depth, &m.k, &m.poses[2]).unwrap();
        let seen: Vec<usize> = (0..labels.len()).filter(|&i| r.label[i] != 0).collect();
        let labelled = seen.iter().filter(|&&i| labels[i] != 0).count();
        let right = seen.iter().filter(|&&i| labels[i] as u16 == r.label[i]).count();
        assert!(labelled as f64 > 0.97 * seen.len() as f64, "{labelled} of {}", seen.len());
        assert!(right as f64 > 0.95 * labelled as f64, "{right} of {labelled}");
        // No depth (or depth out of range), no label.
        let far = labels_in_view(&m.map, None, &vec![50.0; 80 * 60], &m.k, &m.poses[2]).unwrap();
        let none = labels_in_view(&m.map, None, &vec![0.0; 80 * 60], &m.k, &m.poses[2]).unwrap();
        assert!(far.iter().chain(&none).all(|&l| l == 0));
    }

    #[test]
    fn segment_classes_come_first_and_fused_labels_fill_in() {
        let m = mapped();
        let (k, pose) = (&m.k, &m.poses[10]);
        let r = render::render(&m.scene, k, pose);
        let fused = labels_in_view(&m.map, None, &r.depth, k, pose).unwrap();
        // Odd segments get class 40, even ones none.
        let ids = m.qpos.segment_ids();
        let mut classes = vec![0u8; *ids.iter().max().unwrap() as usize + 1];
        for &id in ids.iter().filter(|&&id| id % 2 == 1) {
            classes[id as usize] = 40;
        }
        let given = SegmentClasses { qpos: &m.qpos, classes: &classes };
        let labels = labels_in_view(&m.map, Some(given), &r.depth, k, pose).unwrap();
        // Each pixel's segment, found one voxel at a time: the voxel its point falls in,
        // else the nearest face neighbour that is an element.
        let size = m.map.config().voxel_size as f64;
        let (mut odd, mut even) = (0, 0);
        for (i, &d) in r.depth.iter().enumerate() {
            if d <= 0.0 {
                assert_eq!(labels[i], 0);
                continue;
            }
            let (u, v, d) = ((i % 80) as f64, (i / 80) as f64, d as f64);
            let p = pose * nalgebra::Point3::new((u - k.cx) / k.fx * d, (v - k.cy) / k.fy * d, d);
            let q = [p.x / size, p.y / size, p.z / size];
            let at = q.map(|x| x.floor() as i64);
            let segment = m.qpos.segment_of(&at).or_else(|| {
                let mut near: Vec<(f64, u32)> = FACES
                    .iter()
                    .map(|f| [at[0] + f[0], at[1] + f[1], at[2] + f[2]])
                    .filter_map(|n| {
                        let d2 = (0..3).map(|a| (n[a] as f64 + 0.5 - q[a]).powi(2)).sum::<f64>();
                        m.qpos.segment_of(&n).map(|s| (d2, s))
                    })
                    .collect();
                near.sort_by(|a, b| a.0.total_cmp(&b.0));
                near.first().map(|n| n.1)
            });
            match segment {
                Some(s) if s % 2 == 1 => {
                    assert_eq!(labels[i], 40, "pixel {i}");
                    odd += 1;
                }
                _ => {
                    assert_eq!(labels[i], fused[i], "pixel {i}");
                    even += 1;
                }
            }
        }
        assert!(odd > 500 && even > 500, "{odd} odd, {even} even");
        // Without classes the fused labels stand.
        let given = SegmentClasses { qpos: &m.qpos, classes: &[] };
        assert_eq!(labels_in_view(&m.map, Some(given), &r.depth, k, pose).unwrap(), fused);
    }

    /// The rules of the module doc, one pixel at a time with nothing cached.
    fn plain_label(m: &Mapped, classes: Option<&[u8]>, q: [f64; 3]) -> u8 {
        let v = q.map(|x| x.floor() as i64);
        let nearest = |of: &dyn Fn([i64; 3]) -> Option<u8>| -> Option<u8> {
            of(v).or_else(|| {
                let mut near: Vec<(f64, u8)> = FACES
                    .iter()
                    .map(|f| [v[0] + f[0], v[1] + f[1], v[2] + f[2]])
                    .filter_map(|n| of(n).map(|c| ((0..3).map(|a| (n[a] as f64 + 0.5 - q[a]).powi(2)).sum(), c)))
                    .collect();
                near.sort_by(|a, b| a.0.total_cmp(&b.0)); // stable: the first face on a tie
                near.first().map(|n| n.1)
            })
        };
        if let Some(classes) = classes {
            let class = |v| m.qpos.segment_of(&v).map(|s| classes.get(s as usize).copied().unwrap_or(0));
            if let Some(c @ 1..) = nearest(&class) {
                return c;
            }
        }
        let fused = |v| {
            let (key, i) = VoxelMap::locate(v);
            m.map.block(&key)?.labels.as_ref()?.class_of(i)
        };
        nearest(&fused).unwrap_or(0)
    }

    #[test]
    fn labels_equal_the_rules_applied_pixel_by_pixel_on_noisy_depth() {
        let m = mapped();
        let ids = m.qpos.segment_ids();
        // Every third segment has no class, so that its pixels fall back to fused labels.
        let classes: Vec<u8> =
            (0..=*ids.iter().max().unwrap()).map(|id| if id % 3 == 0 { 0 } else { 1 + (id % 40) as u8 }).collect();
        let size = m.map.config().voxel_size as f64;
        let (mut compared, mut between) = (0, 0);
        for (f, pose) in m.poses.iter().enumerate().skip(1).step_by(6) {
            let r = render::render(&m.scene, &m.k, pose);
            let mm = crate::synthetic::sensor::apply(
                crate::synthetic::sensor::DepthSensor::Kinect,
                &r.depth,
                &r.incidence,
                80,
                7,
                f as u64,
            )
            .unwrap();
            let depth: Vec<f32> = mm.iter().map(|&d| d as f32 / 1000.0).collect();
            for given in [None, Some(&classes[..])] {
                let segments = given.map(|classes| SegmentClasses { qpos: &m.qpos, classes });
                let labels = labels_in_view(&m.map, segments, &depth, &m.k, pose).unwrap();
                for (i, &d) in depth.iter().enumerate() {
                    if !m.map.config().valid_depth(d) {
                        assert_eq!(labels[i], 0);
                        continue;
                    }
                    let (u, v, d) = ((i % 80) as f64, (i / 80) as f64, d as f64);
                    let p = pose * nalgebra::Point3::new((u - m.k.cx) / m.k.fx * d, (v - m.k.cy) / m.k.fy * d, d);
                    let q = [p.x / size, p.y / size, p.z / size];
                    assert_eq!(labels[i], plain_label(&m, given, q), "frame {f}, pixel {i}");
                    compared += 1;
                    let at = q.map(|x| x.floor() as i64);
                    between += (given.is_some() && m.qpos.segment_of(&at).is_none()) as usize;
                }
            }
        }
        // Measured: 66,338 pixels, 13,932 of them (with segments) in voxels that are no element.
        assert!(compared > 50_000 && between > 5_000, "{compared} pixels, {between} off the elements");
    }

    #[test]
    fn a_depth_image_of_the_wrong_size_is_refused() {
        let m = mapped();
        let err = labels_in_view(&m.map, None, &[1.0; 10], &m.k, &m.poses[0]).unwrap_err();
        assert!(err.to_string().contains("expected 80x60"), "{err}");
    }
}
