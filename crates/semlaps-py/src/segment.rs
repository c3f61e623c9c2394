//! Over-segmentation functions (QPOS, Felzenszwalb) and their metrics.

use numpy::ndarray::{Array1, Array2};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use semlaps_core::segment::{
    felzenszwalb, incremental, metrics, pair_features, qpos, rerun, supervoxel, table, Graph, MergeRule, QposConfig,
    TableCache,
};

use crate::run;

fn rows3<T: Copy + Into<U> + numpy::Element, U>(a: &PyReadonlyArray2<'_, T>, what: &str) -> PyResult<Vec<[U; 3]>> {
    let v = a.as_array();
    if v.shape()[1] != 3 {
        return Err(PyValueError::new_err(format!("{what} must have shape (N, 3), got {:?}", v.shape())));
    }
    Ok(v.rows().into_iter().map(|r| [r[0].into(), r[1].into(), r[2].into()]).collect())
}

type MeshInputs = (Vec<[f64; 3]>, Vec<[u32; 3]>);

fn mesh_graph(vertices: &PyReadonlyArray2<'_, f32>, faces: &PyReadonlyArray2<'_, i32>) -> PyResult<MeshInputs> {
    let v = rows3(vertices, "vertices")?;
    let f = faces.as_array();
    if f.shape()[1] != 3 {
        return Err(PyValueError::new_err(format!("faces must have shape (M, 3), got {:?}", f.shape())));
    }
    if f.iter().any(|&i| i < 0) {
        return Err(PyValueError::new_err("face indices must be non-negative"));
    }
    Ok((v, f.rows().into_iter().map(|r| [r[0] as u32, r[1] as u32, r[2] as u32]).collect()))
}

#[allow(clippy::too_many_arguments)]
fn config(
    expected_size: f64,
    merge_rule: &str,
    cleanup: bool,
    cleanup_passes: i64,
    nu: f64,
    eps: f64,
    color_weight: f64,
    min_size: Option<i64>,
) -> PyResult<QposConfig> {
    let merge_rule = match merge_rule {
        "global" => MergeRule::Global,
        "local" => MergeRule::Local,
        other => return Err(PyValueError::new_err(format!("merge_rule must be 'global' or 'local', got '{other}'"))),
    };
    // Counts arrive as Python ints: out-of-range ones get a message that names them.
    let count = |name: &str, v: i64| {
        u32::try_from(v).map_err(|_| PyValueError::new_err(format!("{name} must be a count (0 or more), got {v}")))
    };
    let cleanup_passes = count("cleanup_passes", cleanup_passes)?;
    let min_size = min_size.map(|m| count("min_size", m)).transpose()?;
    Ok(QposConfig { expected_size, merge_rule, cleanup, cleanup_passes, nu, eps, color_weight, min_size })
}

/// The graph with the element colours, when there are any.
fn with_colors(graph: Graph, colors: &Option<Vec<[u8; 3]>>) -> semlaps_core::Result<Graph> {
    match colors {
        Some(c) => graph.with_colors(c),
        None => Ok(graph),
    }
}

/// QPOS of a triangle mesh: a segment id (0..S-1) per vertex. With `colors` (N, 3)
/// uint8, the clean-up also weighs how well a vertex's colour fits a segment's mean
/// colour (`color_weight`; 0 ignores the colours).
#[pyfunction]
#[pyo3(signature = (vertices, faces, expected_size=60.0, merge_rule="global", cleanup=true, cleanup_passes=10, nu=10.0, eps=1e-4, min_size=None, colors=None, color_weight=0.5))]
#[allow(clippy::too_many_arguments)]
pub fn qpos_mesh<'py>(
    py: Python<'py>,
    vertices: PyReadonlyArray2<'py, f32>,
    faces: PyReadonlyArray2<'py, i32>,
    expected_size: f64,
    merge_rule: &str,
    cleanup: bool,
    cleanup_passes: i64,
    nu: f64,
    eps: f64,
    min_size: Option<i64>,
    colors: Option<PyReadonlyArray2<'py, u8>>,
    color_weight: f64,
) -> PyResult<Bound<'py, PyArray1<u32>>> {
    let cfg = config(expected_size, merge_rule, cleanup, cleanup_passes, nu, eps, color_weight, min_size)?;
    let (v, f) = mesh_graph(&vertices, &faces)?;
    let colors = colors.map(|c| rows3::<u8, u8>(&c, "colors")).transpose()?;
    let labels = run(py, || {
        let graph = Graph::from_mesh(&v, &f)?;
        qpos::segment(&with_colors(graph, &colors)?, &cfg)
    })?;
    Ok(Array1::from_vec(labels).into_pyarray(py))
}

/// QPOS of surface voxels (integer coordinates, centres, normals): a segment id per voxel.
/// `colors` and `color_weight` as for `qpos_mesh`.
#[pyfunction]
#[pyo3(signature = (voxels, centers, normals, expected_size=60.0, merge_rule="global", cleanup=true, cleanup_passes=10, nu=10.0, eps=1e-4, min_size=None, connectivity=26, colors=None, color_weight=0.5))]
#[allow(clippy::too_many_arguments)]
pub fn qpos_voxels<'py>(
    py: Python<'py>,
    voxels: PyReadonlyArray2<'py, i64>,
    centers: PyReadonlyArray2<'py, f32>,
    normals: PyReadonlyArray2<'py, f32>,
    expected_size: f64,
    merge_rule: &str,
    cleanup: bool,
    cleanup_passes: i64,
    nu: f64,
    eps: f64,
    min_size: Option<i64>,
    connectivity: u8,
    colors: Option<PyReadonlyArray2<'py, u8>>,
    color_weight: f64,
) -> PyResult<Bound<'py, PyArray1<u32>>> {
    let cfg = config(expected_size, merge_rule, cleanup, cleanup_passes, nu, eps, color_weight, min_size)?;
    let (vox, c, n) = voxel_inputs(&voxels, &centers, &normals)?;
    let colors = colors.map(|c| rows3::<u8, u8>(&c, "colors")).transpose()?;
    let labels = run(py, || {
        let graph = Graph::from_voxels(&vox, &c, &n, connectivity)?;
        qpos::segment(&with_colors(graph, &colors)?, &cfg)
    })?;
    Ok(Array1::from_vec(labels).into_pyarray(py))
}

/// Felzenszwalb-Huttenlocher segmentation of a mesh on the QPOS graph and weights.
#[pyfunction]
#[pyo3(signature = (vertices, faces, k=0.01, min_size=20))]
pub fn felzenszwalb_mesh<'py>(
    py: Python<'py>,
    vertices: PyReadonlyArray2<'py, f32>,
    faces: PyReadonlyArray2<'py, i32>,
    k: f64,
    min_size: u32,
) -> PyResult<Bound<'py, PyArray1<u32>>> {
    let (v, f) = mesh_graph(&vertices, &faces)?;
    let labels = run(py, || felzenszwalb::segment(&Graph::from_mesh(&v, &f)?, k, min_size))?;
    Ok(Array1::from_vec(labels).into_pyarray(py))
}

/// Felzenszwalb-Huttenlocher segmentation of surface voxels on the QPOS graph and weights.
#[pyfunction]
#[pyo3(signature = (voxels, centers, normals, k=0.01, min_size=20, connectivity=26))]
pub fn felzenszwalb_voxels<'py>(
    py: Python<'py>,
    voxels: PyReadonlyArray2<'py, i64>,
    centers: PyReadonlyArray2<'py, f32>,
    normals: PyReadonlyArray2<'py, f32>,
    k: f64,
    min_size: u32,
    connectivity: u8,
) -> PyResult<Bound<'py, PyArray1<u32>>> {
    let (vox, c, n) = voxel_inputs(&voxels, &centers, &normals)?;
    let labels = run(py, || felzenszwalb::segment(&Graph::from_voxels(&vox, &c, &n, connectivity)?, k, min_size))?;
    Ok(Array1::from_vec(labels).into_pyarray(py))
}

/// Supervoxels of Lin et al. 2018 on a mesh (the paper's baseline), `segments` of them.
#[pyfunction]
#[pyo3(signature = (vertices, faces, segments))]
pub fn supervoxel_mesh<'py>(
    py: Python<'py>,
    vertices: PyReadonlyArray2<'py, f32>,
    faces: PyReadonlyArray2<'py, i32>,
    segments: usize,
) -> PyResult<Bound<'py, PyArray1<u32>>> {
    let (v, f) = mesh_graph(&vertices, &faces)?;
    let labels = run(py, || supervoxel::segment(&Graph::from_mesh(&v, &f)?, segments))?;
    Ok(Array1::from_vec(labels).into_pyarray(py))
}

/// Supervoxels of Lin et al. 2018 on surface voxels, `segments` of them.
#[pyfunction]
#[pyo3(signature = (voxels, centers, normals, segments, connectivity=26))]
pub fn supervoxel_voxels<'py>(
    py: Python<'py>,
    voxels: PyReadonlyArray2<'py, i64>,
    centers: PyReadonlyArray2<'py, f32>,
    normals: PyReadonlyArray2<'py, f32>,
    segments: usize,
    connectivity: u8,
) -> PyResult<Bound<'py, PyArray1<u32>>> {
    let (vox, c, n) = voxel_inputs(&voxels, &centers, &normals)?;
    let labels = run(py, || supervoxel::segment(&Graph::from_voxels(&vox, &c, &n, connectivity)?, segments))?;
    Ok(Array1::from_vec(labels).into_pyarray(py))
}

/// Voxels, and their centres and normals as `U` (f64 for the graph, f32 for incremental QPOS).
type VoxelInputs<U> = (Vec<[i64; 3]>, Vec<[U; 3]>, Vec<[U; 3]>);

fn voxel_inputs<U: From<f32>>(
    voxels: &PyReadonlyArray2<'_, i64>,
    centers: &PyReadonlyArray2<'_, f32>,
    normals: &PyReadonlyArray2<'_, f32>,
) -> PyResult<VoxelInputs<U>> {
    let vx = voxels.as_array();
    if vx.shape()[1] != 3 {
        return Err(PyValueError::new_err(format!("voxels must have shape (N, 3), got {:?}", vx.shape())));
    }
    let vox = vx.rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect();
    Ok((vox, rows3(centers, "centers")?, rows3(normals, "normals")?))
}

/// Segment count, mean/std size, USE, OSE and mismatch share of `segments` against
/// ground-truth segments `truth` (e.g. instance ids) and classes `classes` (0 = unlabelled).
#[pyfunction]
pub fn segmentation_metrics<'py>(
    py: Python<'py>,
    segments: PyReadonlyArray1<'py, u32>,
    truth: PyReadonlyArray1<'py, u32>,
    classes: PyReadonlyArray1<'py, u32>,
) -> PyResult<Bound<'py, PyDict>> {
    let (s, t, c) = (segments.as_array().to_vec(), truth.as_array().to_vec(), classes.as_array().to_vec());
    let m = run(py, || metrics::evaluate(&s, &t, &c))?;
    let d = PyDict::new(py);
    d.set_item("segments", m.segments)?;
    d.set_item("mean_size", m.mean_size)?;
    d.set_item("std_size", m.std_size)?;
    d.set_item("use", m.under_segmentation_error)?;
    d.set_item("ose", m.over_segmentation_error)?;
    d.set_item("mismatch", m.mismatch)?;
    Ok(d)
}

/// Connected components of equal class over a mesh's face edges: ground-truth segments
/// for meshes without instance ids.
#[pyfunction]
pub fn label_components<'py>(
    py: Python<'py>,
    faces: PyReadonlyArray2<'py, i32>,
    classes: PyReadonlyArray1<'py, u32>,
) -> PyResult<Bound<'py, PyArray1<u32>>> {
    let f = faces.as_array();
    if f.shape()[1] != 3 || f.iter().any(|&i| i < 0) {
        return Err(PyValueError::new_err("faces must have shape (M, 3) with non-negative indices"));
    }
    let c = classes.as_array().to_vec();
    let edges: Vec<(u32, u32)> = f
        .rows()
        .into_iter()
        .flat_map(|r| [(r[0] as u32, r[1] as u32), (r[1] as u32, r[2] as u32), (r[2] as u32, r[0] as u32)])
        .collect();
    let ids = run(py, || metrics::label_components(c.len(), edges.into_iter(), &c))?;
    Ok(Array1::from_vec(ids).into_pyarray(py))
}

fn table_dict<'py>(py: Python<'py>, t: table::SegmentTable) -> PyResult<Bound<'py, PyDict>> {
    let s = t.counts.len();
    let f32s = |v: Vec<f64>, cols: usize| Array2::from_shape_vec((s, cols), v.into_iter().map(|x| x as f32).collect());
    let err = |e: numpy::ndarray::ShapeError| PyValueError::new_err(e.to_string());
    let d = PyDict::new(py);
    d.set_item("counts", Array1::from_vec(t.counts).into_pyarray(py))?;
    d.set_item("centroids", f32s(t.centroids.concat(), 3).map_err(err)?.into_pyarray(py))?;
    d.set_item(
        "covariances",
        f32s(t.covariances.concat(), 9).map_err(err)?.into_shape_with_order((s, 3, 3)).map_err(err)?.into_pyarray(py),
    )?;
    d.set_item("normals", f32s(t.normals.concat(), 3).map_err(err)?.into_pyarray(py))?;
    d.set_item("colors", f32s(t.colors.concat(), 3).map_err(err)?.into_pyarray(py))?;
    if t.classes > 0 {
        d.set_item("probs", f32s(t.probs, t.classes).map_err(err)?.into_pyarray(py))?;
    }
    let knn: Vec<i32> = t.knn.into_iter().map(|i| i as i32).collect();
    d.set_item("knn", Array2::from_shape_vec((s, t.k), knn).map_err(err)?.into_pyarray(py))?;
    let adj: Vec<i32> = t.adjacency.iter().flat_map(|&(a, b)| [a as i32, b as i32]).collect();
    d.set_item("adjacency", Array2::from_shape_vec((t.adjacency.len(), 2), adj).map_err(err)?.into_pyarray(py))?;
    Ok(d)
}

fn colours_and_probs(
    colors: &PyReadonlyArray2<'_, u8>,
    probs: &Option<PyReadonlyArray2<'_, f32>>,
) -> PyResult<(Vec<[f64; 3]>, Vec<f32>, usize)> {
    let c = colors.as_array();
    if c.shape()[1] != 3 {
        return Err(PyValueError::new_err(format!("colors must have shape (N, 3), got {:?}", c.shape())));
    }
    let colours = c.rows().into_iter().map(|r| [r[0] as f64, r[1] as f64, r[2] as f64]).collect();
    let (p, classes) = match probs {
        None => (Vec::new(), 0),
        Some(p) => {
            let a = p.as_array();
            (a.iter().copied().collect(), a.shape()[1])
        }
    };
    Ok((colours, p, classes))
}

/// Per-segment table of surface-voxel segments: `counts` (S,), `centroids` (S, 3),
/// `covariances` (S, 3, 3), `normals` (S, 3), `colors` (S, 3) mean 0..255, `probs`
/// (S, C) mean class probabilities when given, `knn` (S, k) int32 nearest segments by
/// centroid (self first), `adjacency` (A, 2) int32 segment pairs that touch.
#[pyfunction]
#[pyo3(signature = (voxels, centers, normals, colors, segments, probs=None, k=64, connectivity=26))]
#[allow(clippy::too_many_arguments)]
pub fn segment_table_voxels<'py>(
    py: Python<'py>,
    voxels: PyReadonlyArray2<'py, i64>,
    centers: PyReadonlyArray2<'py, f32>,
    normals: PyReadonlyArray2<'py, f32>,
    colors: PyReadonlyArray2<'py, u8>,
    segments: PyReadonlyArray1<'py, u32>,
    probs: Option<PyReadonlyArray2<'py, f32>>,
    k: usize,
    connectivity: u8,
) -> PyResult<Bound<'py, PyDict>> {
    let (vox, c, n) = voxel_inputs(&voxels, &centers, &normals)?;
    let (colours, p, classes) = colours_and_probs(&colors, &probs)?;
    let labels = segments.as_array().to_vec();
    let t =
        run(py, || table::build(&Graph::from_voxels(&vox, &c, &n, connectivity)?, &labels, &colours, &p, classes, k))?;
    table_dict(py, t)
}

/// The same table for segments of mesh vertices.
#[pyfunction]
#[pyo3(signature = (vertices, faces, colors, segments, probs=None, k=64))]
pub fn segment_table_mesh<'py>(
    py: Python<'py>,
    vertices: PyReadonlyArray2<'py, f32>,
    faces: PyReadonlyArray2<'py, i32>,
    colors: PyReadonlyArray2<'py, u8>,
    segments: PyReadonlyArray1<'py, u32>,
    probs: Option<PyReadonlyArray2<'py, f32>>,
    k: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let (v, f) = mesh_graph(&vertices, &faces)?;
    let (colours, p, classes) = colours_and_probs(&colors, &probs)?;
    let labels = segments.as_array().to_vec();
    let t = run(py, || table::build(&Graph::from_mesh(&v, &f)?, &labels, &colours, &p, classes, k))?;
    table_dict(py, t)
}

fn changes_dict(py: Python<'_>, ch: incremental::SegmentChanges) -> PyResult<Bound<'_, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("created", Array1::from_vec(ch.created).into_pyarray(py))?;
    d.set_item("changed", Array1::from_vec(ch.changed).into_pyarray(py))?;
    d.set_item("removed", Array1::from_vec(ch.removed).into_pyarray(py))?;
    Ok(d)
}

type Assignments<'py> = (Bound<'py, PyArray2<i64>>, Bound<'py, PyArray1<u32>>);

/// QPOS kept up to date with a live map: feed it, after each map update, the changed
/// blocks and all surface voxels they now hold (`VoxelMap.changed_blocks(since)` and
/// `VoxelMap.surface(since=...)`). Segment ids are stable.
#[pyclass(module = "semlaps._core")]
pub struct IncrementalQpos {
    pub(crate) inner: incremental::IncrementalQpos,
    /// Rows of earlier tables, reused while their segments and map blocks are unchanged.
    table_cache: TableCache,
}

#[pymethods]
impl IncrementalQpos {
    #[new]
    #[pyo3(signature = (expected_size=60.0, merge_rule="global", gate=9.0, nu=10.0, eps=1e-4, min_size=None))]
    fn new(
        expected_size: f64,
        merge_rule: &str,
        gate: f64,
        nu: f64,
        eps: f64,
        min_size: Option<i64>,
    ) -> PyResult<Self> {
        // The incremental form runs one clean-up pass per update whatever `cleanup_passes` says.
        let cfg = config(expected_size, merge_rule, true, 1, nu, eps, 0.0, min_size)?;
        let inner = incremental::IncrementalQpos::new(cfg, gate).map_err(crate::to_py_err)?;
        Ok(IncrementalQpos { inner, table_cache: TableCache::default() })
    }

    #[getter]
    fn segment_count(&self) -> usize {
        self.inner.segment_count()
    }

    #[getter]
    fn element_count(&self) -> usize {
        self.inner.element_count()
    }

    /// Updates applied so far (the segments stay as they are while this does).
    #[getter]
    fn updates(&self) -> u64 {
        self.inner.updates()
    }

    /// Applies one map update; returns {"created", "changed", "removed"} segment ids (uint32).
    fn update<'py>(
        &mut self,
        py: Python<'py>,
        blocks: PyReadonlyArray2<'py, i32>,
        voxels: PyReadonlyArray2<'py, i64>,
        centers: PyReadonlyArray2<'py, f32>,
        normals: PyReadonlyArray2<'py, f32>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let keys = crate::block_keys(&blocks)?;
        let (vox, c, n) = voxel_inputs::<f32>(&voxels, &centers, &normals)?;
        let inner = &mut self.inner;
        let ch = run(py, || inner.update(&keys, &vox, &c, &n))?;
        changes_dict(py, ch)
    }

    /// Follows `map` (the live map this QPOS segments) after it changed: the same as
    /// `update` with `map.changed_blocks(since, neighbours=True)` and the surface of those
    /// blocks with at least `min_weight`, in one call and without the colours and
    /// probabilities `VoxelMap.surface` also gathers.
    #[pyo3(signature = (map, since, min_weight=2.0))]
    fn update_map<'py>(
        &mut self,
        py: Python<'py>,
        map: PyRef<'py, crate::map::VoxelMap>,
        since: u64,
        min_weight: f32,
    ) -> PyResult<Bound<'py, PyDict>> {
        let inner = &mut self.inner;
        let vmap = &map.map;
        let ch = run(py, || inner.update_from_map(vmap, since, min_weight))?;
        changes_dict(py, ch)
    }

    /// A key-frame's native work in one call: `map.fuse(probs, depth, intrinsics, pose,
    /// tolerance, blocks)` and `update_map(map, since, min_weight)`, the segments updating
    /// while the labels fuse (segments read only geometry): the same result as the two
    /// calls, sooner. Inputs `fuse` would refuse are refused before anything changes.
    /// Returns (the changes as `update_map` gives them, the dict `fuse` returns), each
    /// with "ms": how long it took (they overlap).
    #[pyo3(signature = (map, since, probs, depth, intrinsics, pose, tolerance=0.05, blocks=None, min_weight=2.0))]
    #[allow(clippy::too_many_arguments)]
    fn update_map_and_fuse<'py>(
        &mut self,
        py: Python<'py>,
        mut map: PyRefMut<'py, crate::map::VoxelMap>,
        since: u64,
        probs: PyReadonlyArray3<'py, f32>,
        depth: PyReadonlyArray2<'py, f32>,
        intrinsics: PyReadonlyArray2<'py, f64>,
        pose: PyReadonlyArray2<'py, f64>,
        tolerance: f32,
        blocks: Option<PyReadonlyArray2<'py, i32>>,
        min_weight: f32,
    ) -> PyResult<(Bound<'py, PyDict>, Bound<'py, PyDict>)> {
        let args = crate::map::FusionArgs::new(&probs, &depth, &intrinsics, &pose, tolerance, blocks.as_ref())?;
        let (inner, vmap) = (&mut self.inner, &mut map.map);
        let (changes, fused, times) =
            run(py, || args.with(|fusion| inner.update_from_map_and_fuse(vmap, since, min_weight, fusion)))?;
        let (changes, fused) = (changes_dict(py, changes)?, crate::map::fuse_dict(py, fused)?);
        changes.set_item("ms", times.segments.as_secs_f64() * 1e3)?;
        fused.set_item("ms", times.fusion.as_secs_f64() * 1e3)?;
        Ok((changes, fused))
    }

    /// The segment table of the live map `map` (the one this QPOS follows): `ids` (S,)
    /// uint32 ascending, then the rows of `segment_table_voxels` in that order (`knn`
    /// holds row indices; `adjacency` is empty). Fewer than `k` segments: ValueError.
    /// Segments that did not change, in map blocks that did not change, since the last
    /// table of the same map are not read again.
    #[pyo3(signature = (map, k=64))]
    fn table<'py>(
        &mut self,
        py: Python<'py>,
        map: PyRef<'py, crate::map::VoxelMap>,
        k: usize,
    ) -> PyResult<Bound<'py, PyDict>> {
        let (inner, cache) = (&self.inner, &mut self.table_cache);
        let vmap = &map.map;
        let (ids, t) = run(py, || inner.table_cached(vmap, k, cache))?;
        let d = table_dict(py, t)?;
        d.set_item("ids", Array1::from_vec(ids).into_pyarray(py))?;
        Ok(d)
    }

    /// (voxels (N, 3) int64, segments (N,) uint32): the current assignment, sorted by
    /// voxel (or, with `sort=False`, in the order they are stored: faster).
    #[pyo3(signature = (sort=true))]
    fn assignments<'py>(&self, py: Python<'py>, sort: bool) -> PyResult<Assignments<'py>> {
        let a = self.inner.assignments(sort);
        let n = a.len();
        let vox: Vec<i64> = a.iter().flat_map(|(v, _)| *v).collect();
        let seg: Vec<u32> = a.iter().map(|(_, s)| *s).collect();
        let vox = Array2::from_shape_vec((n, 3), vox).map_err(|e| PyValueError::new_err(e.to_string()))?;
        Ok((vox.into_pyarray(py), Array1::from_vec(seg).into_pyarray(py)))
    }
}

/// SegConvNet's kernel inputs (R, K, D) float32 for the segments `rows` (R,) int64:
/// per neighbour, the offset s_y - s_x and then (with `view_invariant`) the pair
/// features phi_xy, the last two of them only with `directional_variances`. centres
/// and normals (S, 3), covariances (S, 3, 3) float32, neighbours (S, K) int64.
#[pyfunction]
#[pyo3(signature = (centres, normals, covariances, neighbours, rows, view_invariant=true, directional_variances=true))]
#[allow(clippy::too_many_arguments)]
pub fn segconv_kernel_inputs<'py>(
    py: Python<'py>,
    centres: PyReadonlyArray2<'py, f32>,
    normals: PyReadonlyArray2<'py, f32>,
    covariances: numpy::PyReadonlyArray3<'py, f32>,
    neighbours: PyReadonlyArray2<'py, i64>,
    rows: PyReadonlyArray1<'py, i64>,
    view_invariant: bool,
    directional_variances: bool,
) -> PyResult<Bound<'py, numpy::PyArray3<f32>>> {
    let (c, n, cov) = (centres.as_array(), normals.as_array(), covariances.as_array());
    for (what, shape) in [("centres", c.shape()), ("normals", n.shape())] {
        if shape[1] != 3 {
            return Err(PyValueError::new_err(format!("{what} must have shape (S, 3), got {shape:?}")));
        }
    }
    if cov.shape()[1..] != [3, 3] {
        return Err(PyValueError::new_err(format!("covariances must have shape (S, 3, 3), got {:?}", cov.shape())));
    }
    let (c, n, cov) = (fixed_rows::<3, _>(&c), fixed_rows::<3, _>(&n), fixed_rows::<9, _>(&cov));
    let nb = neighbours.as_array();
    let k = nb.shape()[1];
    let mut negative = rows.as_array().iter().any(|&r| r < 0);
    let nb: Vec<u32> = nb
        .iter()
        .map(|&j| {
            negative |= j < 0;
            j.clamp(0, u32::MAX as i64) as u32
        })
        .collect();
    if negative {
        return Err(PyValueError::new_err("neighbour indices and rows must be non-negative"));
    }
    let rows: Vec<usize> = rows.as_array().iter().map(|&r| r as usize).collect();
    let layout = pair_features::KernelLayout { view_invariant, directional_variances };
    let s = pair_features::Segments { centres: &c, normals: &n, covariances: &cov, neighbours: &nb, k };
    let out = run(py, || pair_features::kernel_inputs(&s, &rows, layout))?;
    let out = numpy::ndarray::Array3::from_shape_vec((rows.len(), k, layout.width()), out)
        .map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok(out.into_pyarray(py))
}

/// The rows of a float32 array with `N` values per row (its trailing axes, checked by
/// the caller): borrowed where the array is C-contiguous, as the runtime passes them,
/// else copied.
fn fixed_rows<'a, const N: usize, D: numpy::ndarray::Dimension>(
    a: &'a numpy::ndarray::ArrayView<'a, f32, D>,
) -> std::borrow::Cow<'a, [[f32; N]]>
where
    [f32; N]: bytemuck::Pod,
{
    match a.as_slice().and_then(|values| bytemuck::try_cast_slice(values).ok()) {
        Some(rows) => std::borrow::Cow::Borrowed(rows),
        None => {
            let values: Vec<f32> = a.iter().copied().collect();
            std::borrow::Cow::Owned(values.chunks_exact(N).map(|r| std::array::from_fn(|i| r[i])).collect())
        }
    }
}

/// One segment map as `segconv_rerun` reads it: a dict of C-contiguous arrays.
fn network_inputs<'py>(d: &Bound<'py, PyDict>, what: &str) -> PyResult<NetworkArrays<'py>> {
    let get = |name: &str| -> PyResult<Bound<'py, PyAny>> {
        d.get_item(name)?.ok_or_else(|| PyValueError::new_err(format!("{what} inputs lack {name:?}")))
    };
    let floats = |name: &str| -> PyResult<numpy::PyReadonlyArrayDyn<'py, f32>> {
        get(name)?.extract().map_err(|_| PyValueError::new_err(format!("{what} {name} must be a float32 array")))
    };
    let ints = |name: &str| -> PyResult<numpy::PyReadonlyArrayDyn<'py, i64>> {
        get(name)?.extract().map_err(|_| PyValueError::new_err(format!("{what} {name} must be an int64 array")))
    };
    Ok(NetworkArrays {
        ids: ints("ids")?,
        features: floats("features")?,
        centres: floats("centres")?,
        normals: floats("normals")?,
        covariances: floats("covariances")?,
        neighbours: ints("neighbours")?,
    })
}

struct NetworkArrays<'py> {
    ids: numpy::PyReadonlyArrayDyn<'py, i64>,
    features: numpy::PyReadonlyArrayDyn<'py, f32>,
    centres: numpy::PyReadonlyArrayDyn<'py, f32>,
    normals: numpy::PyReadonlyArrayDyn<'py, f32>,
    covariances: numpy::PyReadonlyArrayDyn<'py, f32>,
    neighbours: numpy::PyReadonlyArrayDyn<'py, i64>,
}

impl NetworkArrays<'_> {
    fn view(&self) -> PyResult<rerun::NetworkInputs<'_>> {
        fn flat<'a, T: numpy::Element>(a: &'a numpy::PyReadonlyArrayDyn<'_, T>, name: &str) -> PyResult<&'a [T]> {
            use numpy::PyUntypedArrayMethods;
            // `as_slice` takes Fortran order too, whose rows are not runs of memory.
            let c_order = a.is_c_contiguous();
            a.as_slice()
                .ok()
                .filter(|_| c_order)
                .ok_or_else(|| PyValueError::new_err(format!("{name} must be C-contiguous")))
        }
        Ok(rerun::NetworkInputs {
            ids: flat(&self.ids, "ids")?,
            features: flat(&self.features, "features")?,
            centres: flat(&self.centres, "centres")?,
            normals: flat(&self.normals, "normals")?,
            covariances: flat(&self.covariances, "covariances")?,
            neighbours: flat(&self.neighbours, "neighbours")?,
        })
    }

    /// (features per segment, neighbours per segment), from the array shapes.
    fn widths(&self) -> (usize, usize) {
        use numpy::PyUntypedArrayMethods;
        let width = |shape: &[usize]| shape.get(1).copied().unwrap_or(0);
        (width(self.features.shape()), width(self.neighbours.shape()))
    }
}

/// (rows in the last run, row lists per layer, segments changed).
type RerunArrays<'py> = (Bound<'py, PyArray1<i64>>, Vec<Bound<'py, PyArray1<i64>>>, usize);

/// Which rows an incremental SegConvNet run recomputes (see `semlaps_core::segment::rerun`):
/// `last` and `now` hold ids (S,) int64, features (S, F), centres and normals (S, 3),
/// covariances (S, 3, 3) float32 and neighbours (S, K) int64; `last` may hold no segments.
/// Returns (each segment's row in the last run or -1 (S,) int64, `layers` + 1 ascending
/// row lists int64, the number of segments whose inputs or neighbour list changed).
#[pyfunction]
pub fn segconv_rerun<'py>(
    py: Python<'py>,
    last: &Bound<'py, PyDict>,
    now: &Bound<'py, PyDict>,
    layers: usize,
) -> PyResult<RerunArrays<'py>> {
    let (last, now) = (network_inputs(last, "last run's")?, network_inputs(now, "current")?);
    let (f, k) = now.widths();
    if !last.ids.as_array().is_empty() && last.widths() != (f, k) {
        return Err(PyValueError::new_err(format!(
            "the last run had {:?} features and neighbours per segment, now {:?}",
            last.widths(),
            (f, k)
        )));
    }
    let (before, current) = (last.view()?, now.view()?);
    let r = run(py, || rerun::rerun_rows(&before, &current, f, k, layers))?;
    let rows = r.rows.into_iter().map(|v| Array1::from_vec(v).into_pyarray(py)).collect();
    Ok((Array1::from_vec(r.previous).into_pyarray(py), rows, r.changed))
}
