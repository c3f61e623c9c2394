//! Over-segmentation speed on a synthetic room mesh of about 100k vertices: graph
//! construction, batch QPOS (both merge rules) and Felzenszwalb. Set RAYON_NUM_THREADS=1
//! for single-threaded figures (only the QPOS clean-up runs in parallel).

use criterion::{criterion_group, criterion_main, Criterion};
use semlaps_core::segment::{felzenszwalb, qpos, Graph, MergeRule, QposConfig};
use semlaps_core::synthetic::{gt_mesh, RoomKind, Scene, SceneConfig};

fn bench_qpos(c: &mut Criterion) {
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
    targets = bench_qpos
}
criterion_main!(benches);
