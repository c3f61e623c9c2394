//! The voxel map's Python class.

use std::borrow::Cow;
use std::path::PathBuf;

use numpy::ndarray::{Array1, Array2};
use numpy::{IntoPyArray, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use semlaps_core::camera::pose_from_matrix;
use semlaps_core::map::{persist, Fusion, MapConfig, ProbabilityImage, VoxelMap as CoreVoxelMap};
use semlaps_core::mesh::TriMesh;
use semlaps_core::view_labels::{labels_in_view, SegmentClasses};

use crate::{matrix4, run, to_py_err};

/// The array's data without a copy when it is C-contiguous.
pub(crate) fn contiguous<'a, T: Clone, D: numpy::ndarray::Dimension>(
    a: &numpy::ndarray::ArrayView<'a, T, D>,
) -> Cow<'a, [T]> {
    match a.to_slice() {
        Some(s) => Cow::Borrowed(s),
        None => Cow::Owned(a.iter().cloned().collect()),
    }
}

fn shape_err(e: numpy::ndarray::ShapeError) -> PyErr {
    PyRuntimeError::new_err(e.to_string())
}

fn rows<'py, T: numpy::Element, const N: usize>(py: Python<'py>, v: Vec<[T; N]>) -> PyResult<Bound<'py, PyArray2<T>>> {
    let n = v.len();
    Ok(Array2::from_shape_vec((n, N), v.into_iter().flatten().collect()).map_err(shape_err)?.into_pyarray(py))
}

/// `VoxelMap.fuse`'s arguments, read from numpy.
pub(crate) struct FusionArgs<'a> {
    probs: Cow<'a, [f32]>,
    /// (height, width, classes) of `probs`.
    shape: (usize, usize, usize),
    depth: Cow<'a, [f32]>,
    k: semlaps_core::camera::Intrinsics,
    pose: semlaps_core::camera::Pose,
    tolerance: f32,
    blocks: Option<Vec<semlaps_core::map::BlockKey>>,
}

impl<'a> FusionArgs<'a> {
    pub(crate) fn new(
        probs: &'a PyReadonlyArray3<'_, f32>,
        depth: &'a PyReadonlyArray2<'_, f32>,
        intrinsics: &PyReadonlyArray2<'_, f64>,
        pose: &PyReadonlyArray2<'_, f64>,
        tolerance: f32,
        blocks: Option<&PyReadonlyArray2<'_, i32>>,
    ) -> PyResult<Self> {
        let (p, d) = (probs.as_array(), depth.as_array());
        let (h, w) = (d.shape()[0], d.shape()[1]);
        Ok(FusionArgs {
            shape: (p.shape()[0], p.shape()[1], p.shape()[2]),
            probs: contiguous(&p),
            depth: contiguous(&d),
            k: crate::intrinsics(intrinsics, w, h)?,
            pose: pose_from_matrix(&matrix4(pose, "pose")?).map_err(to_py_err)?,
            tolerance,
            blocks: blocks.map(crate::block_keys).transpose()?,
        })
    }

    /// Calls `f` with these arguments as the core takes them.
    pub(crate) fn with<R>(&self, f: impl FnOnce(&Fusion) -> R) -> R {
        let (height, width, classes) = self.shape;
        let probs = ProbabilityImage { data: &self.probs, width, height, classes };
        f(&Fusion {
            probs: &probs,
            depth: &self.depth,
            intrinsics: &self.k,
            pose: &self.pose,
            tolerance: self.tolerance,
            blocks: self.blocks.as_deref(),
        })
    }
}

/// What `VoxelMap.fuse` returns.
pub(crate) fn fuse_dict<'py>(py: Python<'py>, up: semlaps_core::map::FuseUpdate) -> PyResult<Bound<'py, PyDict>> {
    let out = PyDict::new(py);
    out.set_item("revision", up.revision)?;
    out.set_item("voxels", up.voxels)?;
    out.set_item("blocks", rows(py, up.blocks)?)?;
    Ok(out)
}

fn mesh_dict<'py>(py: Python<'py>, mesh: TriMesh) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("vertices", rows(py, mesh.vertices)?)?;
    d.set_item("faces", rows(py, mesh.faces.into_iter().map(|f| f.map(|i| i as i32)).collect())?)?;
    d.set_item("colors", rows(py, mesh.colors)?)?;
    d.set_item("labels", Array1::from_vec(mesh.labels).into_pyarray(py))?;
    Ok(d)
}

/// A hashed voxel-block TSDF map with colour and fused class probabilities
/// (8x8x8-voxel blocks allocated on demand). Every change bumps `revision`.
#[pyclass(module = "semlaps._core")]
pub struct VoxelMap {
    pub(crate) map: CoreVoxelMap,
}

#[pymethods]
impl VoxelMap {
    #[new]
    #[pyo3(signature = (voxel_size=0.02, truncation_voxels=4.0, max_weight=100.0, min_depth=0.1, max_depth=8.0, max_blocks=400_000, num_classes=21))]
    fn new(
        voxel_size: f32,
        truncation_voxels: f32,
        max_weight: f32,
        min_depth: f32,
        max_depth: f32,
        max_blocks: usize,
        num_classes: usize,
    ) -> PyResult<Self> {
        let config =
            MapConfig { voxel_size, truncation_voxels, max_weight, min_depth, max_depth, max_blocks, num_classes };
        Ok(VoxelMap { map: CoreVoxelMap::new(config).map_err(to_py_err)? })
    }

    #[getter]
    fn voxel_size(&self) -> f32 {
        self.map.config().voxel_size
    }

    /// Truncation distance in metres.
    #[getter]
    fn truncation(&self) -> f32 {
        self.map.config().truncation()
    }

    #[getter]
    fn num_classes(&self) -> usize {
        self.map.config().num_classes
    }

    #[getter]
    fn block_count(&self) -> usize {
        self.map.block_count()
    }

    /// Frames integrated so far.
    #[getter]
    fn frame_count(&self) -> u64 {
        self.map.frame_count()
    }

    /// Changes so far (integrations and fusions).
    #[getter]
    fn revision(&self) -> u64 {
        self.map.revision()
    }

    /// Keys (B, 3) int32 of the blocks changed after revision `since`, sorted; with
    /// `neighbours`, also the allocated blocks across their faces, whose surface voxels a
    /// change can affect too (what incremental over-segmentation needs).
    #[pyo3(signature = (since=0, neighbours=false))]
    fn changed_blocks<'py>(
        &self,
        py: Python<'py>,
        since: u64,
        neighbours: bool,
    ) -> PyResult<Bound<'py, PyArray2<i32>>> {
        rows(
            py,
            if neighbours { self.map.changed_blocks_and_neighbours(since) } else { self.map.changed_blocks(since) },
        )
    }

    /// Fuses a depth frame (H, W) float32 metres (0 = invalid) and optional colour
    /// (H, W, 3) uint8 seen with `intrinsics` (3x3) from `pose` (4x4 camera-to-world).
    /// Returns {"revision", "blocks": changed block keys (B, 3) int32, "allocated"}.
    /// On error the map is unchanged.
    #[pyo3(signature = (depth, intrinsics, pose, color=None))]
    fn integrate<'py>(
        &mut self,
        py: Python<'py>,
        depth: PyReadonlyArray2<'py, f32>,
        intrinsics: PyReadonlyArray2<'py, f64>,
        pose: PyReadonlyArray2<'py, f64>,
        color: Option<PyReadonlyArray3<'py, u8>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let d = depth.as_array();
        let (h, w) = (d.shape()[0], d.shape()[1]);
        let k = crate::intrinsics(&intrinsics, w, h)?;
        let pose = pose_from_matrix(&matrix4(&pose, "pose")?).map_err(to_py_err)?;
        let depth = contiguous(&d);
        let color_view = color.as_ref().map(|c| c.as_array());
        let color: Option<Cow<[u8]>> = match &color_view {
            None => None,
            Some(c) => {
                if c.shape() != [h, w, 3] {
                    return Err(PyValueError::new_err(format!(
                        "colour must have shape ({h}, {w}, 3) to match depth, got {:?}",
                        c.shape()
                    )));
                }
                Some(contiguous(c))
            }
        };
        let map = &mut self.map;
        let up = run(py, || map.integrate(&depth, color.as_deref(), &k, &pose))?;
        let out = PyDict::new(py);
        out.set_item("revision", up.revision)?;
        out.set_item("blocks", rows(py, up.blocks)?)?;
        out.set_item("allocated", up.allocated)?;
        Ok(out)
    }

    /// Bayesian fusion of class probabilities `probs` (h, w, num_classes) float32, at any
    /// resolution with the same field of view as `depth` (H, W) float32 metres, seen with
    /// `intrinsics` (of the depth image) from `pose`. Voxels near the surface whose depth is
    /// within `tolerance` metres of the measured depth multiply the probabilities in.
    /// `blocks` (B, 3) int32, when given, are where to look: pass the `blocks` that
    /// `integrate` returned for the same frame, which spares finding the blocks in view
    /// (keys of blocks the map does not hold are skipped).
    /// Returns {"revision", "voxels": how many were fused, "blocks": (B, 3) int32}.
    #[pyo3(signature = (probs, depth, intrinsics, pose, tolerance=0.05, blocks=None))]
    #[allow(clippy::too_many_arguments)]
    fn fuse<'py>(
        &mut self,
        py: Python<'py>,
        probs: PyReadonlyArray3<'py, f32>,
        depth: PyReadonlyArray2<'py, f32>,
        intrinsics: PyReadonlyArray2<'py, f64>,
        pose: PyReadonlyArray2<'py, f64>,
        tolerance: f32,
        blocks: Option<PyReadonlyArray2<'py, i32>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let args = FusionArgs::new(&probs, &depth, &intrinsics, &pose, tolerance, blocks.as_ref())?;
        let map = &mut self.map;
        let up = run(py, || args.with(|f| map.fuse_in(f.probs, f.depth, f.intrinsics, f.pose, f.tolerance, f.blocks)))?;
        fuse_dict(py, up)
    }

    /// Surface voxels (one layer at each zero crossing of the TSDF) with at least
    /// `min_weight`, in blocks changed after revision `since` (0 = all), or in the
    /// given `blocks` (B, 3) int32. Returns a dict of
    /// `voxels` (N, 3) int64, `centers` (N, 3) float32, `normals` (N, 3) float32,
    /// `sdf` (N,) float32 metres, `colors` (N, 3) uint8, `weights` (N,) float32,
    /// `labels` (N,) uint16, `probs` (N, num_classes) float32, `observations` (N,) uint32.
    #[pyo3(signature = (min_weight=1.0, since=0, blocks=None))]
    fn surface<'py>(
        &self,
        py: Python<'py>,
        min_weight: f32,
        since: u64,
        blocks: Option<PyReadonlyArray2<'py, i32>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let keys = blocks.as_ref().map(crate::block_keys).transpose()?;
        let map = &self.map;
        let s = run(py, || {
            Ok(match &keys {
                Some(k) => map.surface_in(min_weight, k),
                None => map.surface(min_weight, since),
            })
        })?;
        let n = s.voxels.len();
        let c = map.config().num_classes;
        let out = PyDict::new(py);
        out.set_item("voxels", rows(py, s.voxels)?)?;
        out.set_item("centers", rows(py, s.centers)?)?;
        out.set_item("normals", rows(py, s.normals)?)?;
        out.set_item("sdf", Array1::from_vec(s.sdf).into_pyarray(py))?;
        out.set_item("colors", rows(py, s.colors)?)?;
        out.set_item("weights", Array1::from_vec(s.weights).into_pyarray(py))?;
        out.set_item("labels", Array1::from_vec(s.labels).into_pyarray(py))?;
        out.set_item("probs", Array2::from_shape_vec((n, c), s.probs).map_err(shape_err)?.into_pyarray(py))?;
        out.set_item("observations", Array1::from_vec(s.observations).into_pyarray(py))?;
        Ok(out)
    }

    /// The surface as a triangle mesh (marching tetrahedra over voxels with at least
    /// `min_weight`): `vertices` (V, 3) float32, `faces` (F, 3) int32, `colors` (V, 3)
    /// uint8, `labels` (V,) uint16 fused class (0 = none).
    #[pyo3(signature = (min_weight=1.0))]
    fn mesh<'py>(&self, py: Python<'py>, min_weight: f32) -> PyResult<Bound<'py, PyDict>> {
        let map = &self.map;
        let mesh = run(py, || Ok(map.mesh(min_weight)))?;
        mesh_dict(py, mesh)
    }

    /// Labels of `points` (N, 3) float32 from the nearest labelled voxel within `radius`
    /// metres: `labels` (N,) uint16 (0 = none in range), `probs` (N, num_classes) float32,
    /// `distance` (N,) float32 (inf = none in range).
    #[pyo3(signature = (points, radius=0.05))]
    fn transfer_labels<'py>(
        &self,
        py: Python<'py>,
        points: PyReadonlyArray2<'py, f32>,
        radius: f32,
    ) -> PyResult<Bound<'py, PyDict>> {
        let pts = crate::points3(&points, "points")?;
        let n = pts.len();
        let c = self.map.config().num_classes;
        let map = &self.map;
        let t = run(py, || map.transfer_labels(&pts, radius))?;
        let out = PyDict::new(py);
        out.set_item("labels", Array1::from_vec(t.labels).into_pyarray(py))?;
        out.set_item("probs", Array2::from_shape_vec((n, c), t.probs).map_err(shape_err)?.into_pyarray(py))?;
        out.set_item("distance", Array1::from_vec(t.distance).into_pyarray(py))?;
        Ok(out)
    }

    /// The map's labels seen from a camera: (H, W) uint8 for `depth` (H, W) float32
    /// metres seen with `intrinsics` from `pose` (camera-to-world), e.g. the label image
    /// of a frame between key-frames. Each pixel takes the class of the segment of
    /// `segments` (the IncrementalQpos following this map) at its depth point,
    /// `segment_classes[id]` (uint8 by segment id; 0 or past the end: none); else the
    /// fused class of the voxel there; else 0 (no label, or no valid depth).
    #[pyo3(signature = (depth, intrinsics, pose, segments=None, segment_classes=None))]
    fn labels_in_view<'py>(
        &self,
        py: Python<'py>,
        depth: PyReadonlyArray2<'py, f32>,
        intrinsics: PyReadonlyArray2<'py, f64>,
        pose: PyReadonlyArray2<'py, f64>,
        segments: Option<PyRef<'py, crate::segment::IncrementalQpos>>,
        segment_classes: Option<PyReadonlyArray1<'py, u8>>,
    ) -> PyResult<Bound<'py, PyArray2<u8>>> {
        let d = depth.as_array();
        let (h, w) = (d.shape()[0], d.shape()[1]);
        let (depth, k) = (contiguous(&d), crate::intrinsics(&intrinsics, w, h)?);
        let pose = pose_from_matrix(&matrix4(&pose, "pose")?).map_err(to_py_err)?;
        let classes = segment_classes.as_ref().map(|c| c.as_array());
        let classes = classes.as_ref().map(contiguous);
        let segments = match (&segments, &classes) {
            (Some(q), Some(c)) => Some(SegmentClasses { qpos: &q.inner, classes: c }),
            (None, None) => None,
            _ => return Err(PyValueError::new_err("segments and segment_classes go together: give both or neither")),
        };
        let map = &self.map;
        let labels = run(py, || labels_in_view(map, segments, &depth, &k, &pose))?;
        Ok(Array2::from_shape_vec((h, w), labels).map_err(shape_err)?.into_pyarray(py))
    }

    /// Saves the whole map to `path` (versioned binary with checksum; written atomically).
    fn save(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        let map = &self.map;
        run(py, || persist::save(map, &path))
    }

    /// Loads a map saved by `save`; truncated or corrupted files raise ValueError.
    #[staticmethod]
    fn load(py: Python<'_>, path: PathBuf) -> PyResult<VoxelMap> {
        Ok(VoxelMap { map: run(py, || persist::load(&path))? })
    }

    fn __repr__(&self) -> String {
        format!(
            "VoxelMap(voxel_size={}, blocks={}, frames={}, revision={})",
            self.map.config().voxel_size,
            self.map.block_count(),
            self.map.frame_count(),
            self.map.revision()
        )
    }
}

/// Writes a triangle mesh as binary PLY (x y z, red green blue alpha, label, optional
/// instance; faces as `list uchar int`), atomically.
#[pyfunction]
#[pyo3(signature = (path, vertices, faces, colors, labels, instances=None))]
pub fn write_mesh_ply(
    py: Python<'_>,
    path: PathBuf,
    vertices: PyReadonlyArray2<'_, f32>,
    faces: PyReadonlyArray2<'_, i32>,
    colors: PyReadonlyArray2<'_, u8>,
    labels: PyReadonlyArray1<'_, u16>,
    instances: Option<PyReadonlyArray1<'_, u16>>,
) -> PyResult<()> {
    let (v, f, c) = (vertices.as_array(), faces.as_array(), colors.as_array());
    if v.shape()[1] != 3 || f.shape()[1] != 3 || c.shape()[1] != 3 {
        return Err(PyValueError::new_err("vertices, faces and colors must each have 3 columns"));
    }
    if f.iter().any(|&i| i < 0) {
        return Err(PyValueError::new_err("face indices must be non-negative"));
    }
    let mesh = TriMesh {
        vertices: v.rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect(),
        faces: f.rows().into_iter().map(|r| [r[0] as u32, r[1] as u32, r[2] as u32]).collect(),
        colors: c.rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect(),
        labels: labels.as_array().to_vec(),
        instances: instances.map(|i| i.as_array().to_vec()).unwrap_or_default(),
    };
    run(py, || semlaps_core::io::ply::write_labelled_mesh(&path, &mesh))
}
