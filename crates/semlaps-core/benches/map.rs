//! Voxel-map speed on recorded synthetic frames (a room walked through at 640x480):
//! integration at 2 cm and 1 cm voxels, Bayesian fusion of a 320x240x21 probability
//! image and of an 80x60x21 one (the shipped LPN's stride-4 output), and extraction of
//! the surface a frame changed, and a frame's label image read from the map (fused
//! classes alone, and segment classes first). Set RAYON_NUM_THREADS=1 for single-core
//! figures.

use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use semlaps_core::camera::{Intrinsics, Pose};
use semlaps_core::map::{MapConfig, ProbabilityImage, VoxelMap};
use semlaps_core::segment::incremental::IncrementalQpos;
use semlaps_core::segment::QposConfig;
use semlaps_core::synthetic::{render, sensor, trajectory, Scene, SceneConfig};
use semlaps_core::view_labels::{labels_in_view, SegmentClasses};

struct Recorded {
    k: Intrinsics,
    frames: Vec<(Vec<f32>, Vec<u8>, Pose)>,
}

fn record(frames: usize) -> Recorded {
    let scene = Scene::generate(3, &SceneConfig::default());
    let k = Intrinsics::scannet_like(640, 480);
    let poses = trajectory::walk(&scene, frames * 5, &Default::default());
    let frames = poses
        .iter()
        .step_by(5)
        .enumerate()
        .map(|(i, pose)| {
            let out = render::render(&scene, &k, pose);
            let mm = sensor::apply(sensor::DepthSensor::Kinect, &out.depth, &out.incidence, 640, 1, i as u64).unwrap();
            (mm.iter().map(|&d| d as f32 / 1000.0).collect(), out.color, *pose)
        })
        .collect();
    Recorded { k, frames }
}

fn map_with(rec: &Recorded, voxel_size: f32) -> VoxelMap {
    let mut map = VoxelMap::new(MapConfig { voxel_size, ..MapConfig::default() }).unwrap();
    for (d, c, p) in &rec.frames {
        map.integrate(d, Some(c), &rec.k, p).unwrap();
    }
    map
}

/// Fusion as the pipeline meets it: a key-frame's probabilities fused right after that
/// frame is integrated, with three other frames integrated in between, which push the
/// label stores out of the caches (the criterion loop below fuses frame after frame into
/// the same map and keeps them warm). The recorded walk is mapped three times over and
/// the key-frames of the last two passes are timed: median ms, and voxels fused.
fn fusion_in_sequence(rec: &Recorded, probs: &[f32], (width, height): (usize, usize)) -> (f64, usize) {
    let mut map = VoxelMap::new(MapConfig::default()).unwrap();
    let (mut ms, mut voxels) = (Vec::new(), Vec::new());
    for pass in 0..3 {
        for (i, (d, col, p)) in rec.frames.iter().enumerate() {
            let changed = map.integrate(d, Some(col), &rec.k, p).unwrap().blocks;
            if i % 4 == 0 {
                // Written just before, as the network's output is in the pipeline.
                let fresh = probs.to_vec();
                let img = ProbabilityImage { data: &fresh, width, height, classes: 21 };
                let t = Instant::now();
                let fused = map.fuse_in(&img, d, &rec.k, p, 0.05, Some(&changed)).unwrap();
                if pass > 0 {
                    ms.push(t.elapsed().as_secs_f64() * 1e3);
                    voxels.push(fused.voxels);
                }
            }
        }
    }
    ms.sort_by(f64::total_cmp);
    voxels.sort_unstable();
    (ms[ms.len() / 2], voxels[voxels.len() / 2])
}

/// The time `f(map, revision before)` takes after each of `iters` frames integrated in turn.
fn after_each_frame<T>(map: &mut VoxelMap, rec: &Recorded, iters: u64, f: impl Fn(&VoxelMap, u64) -> T) -> Duration {
    let mut total = Duration::ZERO;
    for n in 0..iters as usize {
        let (d, col, p) = &rec.frames[n % rec.frames.len()];
        let before = map.revision();
        map.integrate(d, Some(col), &rec.k, p).unwrap();
        let t = Instant::now();
        std::hint::black_box(f(map, before));
        total += t.elapsed();
    }
    total
}

fn bench_map(c: &mut Criterion) {
    // This thread works in the pool, as Python's does from 2 threads up: no figure
    // holds a hand-off to a pool thread (about 0.1 ms per wake-up on our 2-core VM).
    semlaps_core::threads::join_the_thread_pool(true);
    let rec = record(40);
    for voxel_size in [0.02f32, 0.01] {
        let mut map = map_with(&rec, voxel_size);
        let mut i = 0;
        c.bench_function(&format!("integrate 640x480 voxel {voxel_size}"), |b| {
            b.iter(|| {
                i = (i + 1) % rec.frames.len();
                let (d, col, p) = &rec.frames[i];
                map.integrate(d, Some(col), &rec.k, p).unwrap()
            })
        });
    }
    let mut map = map_with(&rec, 0.02);
    let probability_image = |w: usize, h: usize| -> Vec<f32> {
        (0..w * h).flat_map(|px| (0..21).map(move |c| ((px + c) % 21) as f32 / 210.0)).collect()
    };
    let probs = probability_image(320, 240);
    let mut i = 0;
    c.bench_function("fuse 320x240x21 into a room map", |b| {
        b.iter(|| {
            i = (i + 1) % rec.frames.len();
            let (d, _, p) = &rec.frames[i];
            let img = ProbabilityImage { data: &probs, width: 320, height: 240, classes: 21 };
            map.fuse(&img, d, &rec.k, p, 0.05).unwrap()
        })
    });
    // On key-frames the pipeline passes the blocks that integrating the frame changed.
    let mut scratch = map_with(&rec, 0.02);
    let hints: Vec<_> =
        rec.frames.iter().map(|(d, col, p)| scratch.integrate(d, Some(col), &rec.k, p).unwrap().blocks).collect();
    drop(scratch);
    for (width, height) in [(320, 240), (80, 60)] {
        let probs = probability_image(width, height);
        let (median, voxels) = fusion_in_sequence(&rec, &probs, (width, height));
        println!(
            "fuse {width}x{height}x21 in sequence (key-frame fused after its integration, 3 frames integrated in \
             between): median {median:.2} ms, {voxels} voxels fused"
        );
        c.bench_function(
            &format!("fuse {width}x{height}x21 into a room map, in the blocks integration changed"),
            |b| {
                b.iter(|| {
                    i = (i + 1) % rec.frames.len();
                    let (d, _, p) = &rec.frames[i];
                    let img = ProbabilityImage { data: &probs, width, height, classes: 21 };
                    map.fuse_in(&img, d, &rec.k, p, 0.05, Some(&hints[i])).unwrap()
                })
            },
        );
    }
    c.bench_function("surface changed by one frame", |b| {
        b.iter_custom(|iters| after_each_frame(&mut map, &rec, iters, |map, before| map.surface(1.0, before)))
    });
    // What incremental QPOS reads on a key-frame: the blocks a frame changed and the
    // voxels across their faces, block by block.
    c.bench_function("block surfaces of one frame's changed blocks and their face ring", |b| {
        b.iter_custom(|iters| {
            after_each_frame(&mut map, &rec, iters, |map, before| {
                map.block_surfaces_in_region(2.0, &map.changed_region(before))
            })
        })
    });
    c.bench_function("mesh of the room", |b| b.iter(|| map.mesh(1.0)));

    // Label images as the pipeline reads them on every frame: the map fused and segmented
    // from every 4th frame, every segment given a class.
    let mut map = VoxelMap::new(MapConfig::default()).unwrap();
    let mut qpos = IncrementalQpos::new(QposConfig::default(), 9.0).unwrap();
    let img = ProbabilityImage { data: &probs, width: 320, height: 240, classes: 21 };
    for (n, (d, col, p)) in rec.frames.iter().enumerate() {
        let since = map.revision();
        map.integrate(d, Some(col), &rec.k, p).unwrap();
        if n % 4 == 0 {
            map.fuse(&img, d, &rec.k, p, 0.05).unwrap();
            qpos.update_from_map(&map, since, 1.0).unwrap();
        }
    }
    let classes: Vec<u8> =
        (0..=qpos.segment_ids().last().copied().unwrap_or(0)).map(|id| 1 + (id % 20) as u8).collect();
    for with_segments in [false, true] {
        let segments = with_segments.then_some(SegmentClasses { qpos: &qpos, classes: &classes });
        let name = if with_segments { "segment classes first" } else { "fused classes" };
        c.bench_function(&format!("label image of a 640x480 frame, {name}"), |b| {
            b.iter(|| {
                i = (i + 1) % rec.frames.len();
                let (d, _, p) = &rec.frames[i];
                labels_in_view(&map, segments, d, &rec.k, p).unwrap()
            })
        });
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = bench_map
}
criterion_main!(benches);
