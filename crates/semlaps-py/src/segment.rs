//! Over-segmentation functions (QPOS, Felzenszwalb) and their metrics.

use numpy::ndarray::Array1;
use numpy::{IntoPyArray, PyArray1, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use semlaps_core::segment::{felzenszwalb, metrics, qpos, Graph, MergeRule, QposConfig};

use crate::run;

fn rows3<T: Copy + Into<f64> + numpy::Element>(a: &PyReadonlyArray2<'_, T>, what: &str) -> PyResult<Vec<[f64; 3]>> {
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

fn config(
    expected_size: f64,
    merge_rule: &str,
    cleanup: bool,
    nu: f64,
    eps: f64,
    min_size: Option<u32>,
) -> PyResult<QposConfig> {
    let merge_rule = match merge_rule {
        "global" => MergeRule::Global,
        "local" => MergeRule::Local,
        other => return Err(PyValueError::new_err(format!("merge_rule must be 'global' or 'local', got '{other}'"))),
    };
    Ok(QposConfig { expected_size, merge_rule, cleanup, nu, eps, min_size })
}

/// QPOS of a triangle mesh: a segment id (0..S-1) per vertex.
#[pyfunction]
#[pyo3(signature = (vertices, faces, expected_size=60.0, merge_rule="global", cleanup=true, nu=10.0, eps=1e-4, min_size=None))]
#[allow(clippy::too_many_arguments)]
pub fn qpos_mesh<'py>(
    py: Python<'py>,
    vertices: PyReadonlyArray2<'py, f32>,
    faces: PyReadonlyArray2<'py, i32>,
    expected_size: f64,
    merge_rule: &str,
    cleanup: bool,
    nu: f64,
    eps: f64,
    min_size: Option<u32>,
) -> PyResult<Bound<'py, PyArray1<u32>>> {
    let cfg = config(expected_size, merge_rule, cleanup, nu, eps, min_size)?;
    let (v, f) = mesh_graph(&vertices, &faces)?;
    let labels = run(py, || qpos::segment(&Graph::from_mesh(&v, &f)?, &cfg))?;
    Ok(Array1::from_vec(labels).into_pyarray(py))
}

/// QPOS of surface voxels (integer coordinates, centres, normals): a segment id per voxel.
#[pyfunction]
#[pyo3(signature = (voxels, centers, normals, expected_size=60.0, merge_rule="global", cleanup=true, nu=10.0, eps=1e-4, min_size=None, connectivity=26))]
#[allow(clippy::too_many_arguments)]
pub fn qpos_voxels<'py>(
    py: Python<'py>,
    voxels: PyReadonlyArray2<'py, i64>,
    centers: PyReadonlyArray2<'py, f32>,
    normals: PyReadonlyArray2<'py, f32>,
    expected_size: f64,
    merge_rule: &str,
    cleanup: bool,
    nu: f64,
    eps: f64,
    min_size: Option<u32>,
    connectivity: u8,
) -> PyResult<Bound<'py, PyArray1<u32>>> {
    let cfg = config(expected_size, merge_rule, cleanup, nu, eps, min_size)?;
    let (vox, c, n) = voxel_inputs(&voxels, &centers, &normals)?;
    let labels = run(py, || qpos::segment(&Graph::from_voxels(&vox, &c, &n, connectivity)?, &cfg))?;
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

type VoxelInputs = (Vec<[i64; 3]>, Vec<[f64; 3]>, Vec<[f64; 3]>);

fn voxel_inputs(
    voxels: &PyReadonlyArray2<'_, i64>,
    centers: &PyReadonlyArray2<'_, f32>,
    normals: &PyReadonlyArray2<'_, f32>,
) -> PyResult<VoxelInputs> {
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
