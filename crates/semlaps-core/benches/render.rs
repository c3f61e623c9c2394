//! Rendering speed of the synthetic scene generator (frames per second = 1 / time).

use criterion::{criterion_group, criterion_main, Criterion};
use semlaps_core::camera::Intrinsics;
use semlaps_core::synthetic::{render, sensor, trajectory, Scene, SceneConfig};

fn bench_render(c: &mut Criterion) {
    let scene = Scene::generate(3, &SceneConfig::default());
    let poses = trajectory::walk(&scene, 60, &Default::default());
    for (w, h) in [(640, 480), (320, 240)] {
        let k = Intrinsics::scannet_like(w, h);
        let mut i = 0;
        c.bench_function(&format!("render {w}x{h}"), |b| {
            b.iter(|| {
                i = (i + 1) % poses.len();
                render::render(&scene, &k, &poses[i])
            })
        });
        let out = render::render(&scene, &k, &poses[0]);
        c.bench_function(&format!("kinect noise {w}x{h}"), |b| {
            b.iter(|| sensor::apply(sensor::DepthSensor::Kinect, &out.depth, &out.incidence, w, 1, 0).unwrap())
        });
    }
}

criterion_group!(benches, bench_render);
criterion_main!(benches);
