//! Over-segmentation speed on a synthetic room mesh of about 100k vertices: graph
//! construction, batch QPOS (both merge rules) and Felzenszwalb; and incremental QPOS
//! per key-frame on a room walked through at 320x240 with Kinect noise (every frame
//! integrated at 2 cm, key-frames every 10), also printed in sequence for the room moved
//! off the voxel grid. Set RAYON_NUM_THREADS=1 for single-threaded figures (the clean-ups
//! run in parallel).

use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::Vector3;
use semlaps_core::camera::Intrinsics;
use semlaps_core::map::{MapConfig, VoxelMap};
use semlaps_core::segment::incremental::{IncrementalQpos, MapSurface};
use semlaps_core::segment::{felzenszwalb, qpos, Graph, MergeRule, QposConfig};
use semlaps_core::synthetic::{gt_mesh, render, sensor, trajectory, RoomKind, Scene, SceneConfig};

type Update = (Vec<[i32; 3]>, Vec<[i64; 3]>, Vec<[f32; 3]>, Vec<[f32; 3]>);

/// A shift of the room by fractions of a 2 cm voxel (0.355, 0.215, 0.565).
const OFF_GRID: [f64; 3] = [0.0071, 0.0043, 0.0113];

/// The QPOS inputs of every key-frame of a walk (as lists for `update`, and as the
/// pipeline reads them from the map), and the time the pipeline's call (`update_from_map`:
/// the changed region's surface read from the map, then the update; timed apart) took on
/// each, in sequence: between two key-frames the map integrates the frames in between, which
/// leaves QPOS's memory out of the caches.
///
/// The room's floor and two of its walls lie on voxel boundaries, where the two voxels of a
/// crossing are equally close to zero and noise picks one or the other from one key-frame
/// to the next. A second map sees the room moved off the grid by fractions of a voxel (real
/// planes lie anywhere between voxel centres); the two take turns at every step, and its
/// times come last.
fn key_frame_updates(frames: usize, key_every: usize) -> (Vec<Update>, Vec<MapSurface>, [Vec<[f64; 3]>; 2]) {
    let scene = Scene::generate(7, &SceneConfig::default());
    let k = Intrinsics::scannet_like(320, 240);
    let poses = trajectory::walk(&scene, frames, &Default::default());
    let new_map = || VoxelMap::new(MapConfig::default()).unwrap();
    let new_qpos = || IncrementalQpos::new(QposConfig::default(), 9.0).unwrap();
    let (mut maps, mut qpos) = ([new_map(), new_map()], [new_qpos(), new_qpos()]);
    let mut since = [0; 2];
    let (mut out, mut surfaces, mut ms) = (Vec::new(), Vec::new(), [Vec::new(), Vec::new()]);
    for (i, pose) in poses.iter().enumerate() {
        let r = render::render(&scene, &k, pose);
        let mm = sensor::apply(sensor::DepthSensor::Kinect, &r.depth, &r.incidence, 320, 1, i as u64).unwrap();
        let depth: Vec<f32> = mm.iter().map(|&d| d as f32 / 1000.0).collect();
        let mut off_grid = *pose;
        off_grid.translation.vector += Vector3::from(OFF_GRID);
        maps[0].integrate(&depth, Some(&r.color), &k, pose).unwrap();
        maps[1].integrate(&depth, Some(&r.color), &k, &off_grid).unwrap();
        if i % key_every != 0 {
            continue;
        }
        let order = if (i / key_every) % 2 == 0 { [0, 1] } else { [1, 0] };
        for m in order {
            // Timed first, as the pipeline calls it: the surface is read from a map
            // whose caches hold the integration's last frame, not this region.
            let t = Instant::now();
            let surface = MapSurface::read(&maps[m], since[m], 2.0).unwrap();
            let read = t.elapsed().as_secs_f64() * 1e3;
            qpos[m].update_from_surface(&surface).unwrap();
            let total = t.elapsed().as_secs_f64() * 1e3;
            ms[m].push([read, total - read, total]);
            if m == 0 {
                surfaces.push(surface);
                let blocks = maps[0].changed_blocks_and_neighbours(since[0]);
                let s = maps[0].surface_in(2.0, &blocks);
                out.push((blocks, s.voxels, s.centers, s.normals));
            }
            since[m] = maps[m].revision();
        }
    }
    (out, surfaces, ms)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median over the later key-frames (those criterion times) of part `part` of `times`.
fn later_median(times: &[[f64; 3]], part: usize) -> f64 {
    median(times[times.len() / 2..].iter().map(|t| t[part]).collect())
}

fn bench_incremental(c: &mut Criterion) {
    let (updates, surfaces, [in_sequence, off_grid]) = key_frame_updates(300, 10);
    // Replay the first half, then time each later key-frame from the state just before it.
    let half = updates.len() / 2;
    let mut q = IncrementalQpos::new(QposConfig::default(), 9.0).unwrap();
    let mut states = Vec::new();
    for (i, (b, v, p, n)) in updates.iter().enumerate() {
        if i >= half {
            states.push(q.clone());
        }
        q.update(b, v, p, n).unwrap();
    }
    let voxels: usize = updates[half..].iter().map(|u| u.1.len()).sum::<usize>() / (updates.len() - half);
    let on_grid = |part: usize| later_median(&in_sequence, part);
    println!(
        "incremental: {} key-frames timed, {} surface voxels of changed blocks per key-frame, {} segments at the end; \
         update_from_map in sequence (frames integrated in between, as in the pipeline), median: {:.2} ms, \
         of which reading the surface {:.2} ms and the update {:.2} ms",
        updates.len() - half,
        voxels,
        q.segment_count(),
        on_grid(2),
        on_grid(0),
        on_grid(1)
    );
    // Paired key-frame by key-frame: the two walks were timed in turn.
    let ratio =
        |part: usize| median(in_sequence.iter().zip(&off_grid).skip(half).map(|(a, b)| b[part] / a[part]).collect());
    println!(
        "incremental, the room moved off the voxel grid by {OFF_GRID:?} m: {:.2} ms, {:.2} + {:.2} ms; \
         off-grid / on-grid, median of the paired key-frames: read {:.3}, update {:.3}",
        later_median(&off_grid, 2),
        later_median(&off_grid, 0),
        later_median(&off_grid, 1),
        ratio(0),
        ratio(1)
    );
    // Each iteration times one later key-frame's update from a copy of the state before it.
    let replay = |iters: u64, update: &dyn Fn(&mut IncrementalQpos, usize)| {
        let mut total = Duration::ZERO;
        for n in 0..iters as usize {
            let k = n % states.len();
            let mut s = states[k].clone();
            let t = Instant::now();
            update(&mut s, half + k);
            total += t.elapsed();
        }
        total
    };
    // As the pipeline updates: from the surface of the changed region, read beforehand.
    c.bench_function("incremental qpos per key-frame from the map's surface (320x240, key every 10)", |b| {
        b.iter_custom(|iters| {
            replay(iters, &|s, i| {
                std::hint::black_box(s.update_from_surface(&surfaces[i]).unwrap());
            })
        })
    });
    // Through `update` (whole blocks as lists, checked on the way in).
    c.bench_function("incremental qpos per key-frame (320x240, key every 10)", |b| {
        b.iter_custom(|iters| {
            replay(iters, &|s, i| {
                let (bl, v, p, nn) = &updates[i];
                std::hint::black_box(s.update(bl, v, p, nn).unwrap());
            })
        })
    });
}

fn bench_qpos(c: &mut Criterion) {
    // This thread works in the pool, as Python's does from 2 threads up: no figure
    // holds a hand-off to a pool thread (about 0.1 ms per wake-up on our 2-core VM).
    semlaps_core::threads::join_the_thread_pool(true);
    let scene = Scene::generate(3, &SceneConfig { kind: Some(RoomKind::Office), ceiling: false });
    let mesh = gt_mesh::build(&scene, 0.04);
    let vertices: Vec<[f64; 3]> = mesh.vertices.iter().map(|v| v.map(|x| x as f64)).collect();
    println!("mesh: {} vertices, {} faces", vertices.len(), mesh.faces.len());
    c.bench_function("graph from mesh", |b| b.iter(|| Graph::from_mesh(&vertices, &mesh.faces).unwrap()));
    let graph = Graph::from_mesh(&vertices, &mesh.faces).unwrap();
    for rule in [MergeRule::Global, MergeRule::Local] {
        let cfg = QposConfig { merge_rule: rule, ..Default::default() };
        c.bench_function(&format!("qpos {rule:?}"), |b| b.iter(|| qpos::segment(&graph, &cfg).unwrap()));
    }
    c.bench_function("felzenszwalb", |b| b.iter(|| felzenszwalb::segment(&graph, 0.01, 30).unwrap()));
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10);
    targets = bench_qpos, bench_incremental
}
criterion_main!(benches);
