//! `semlaps._core`: the PyO3 face of semlaps-core. Thin on purpose: it checks and
//! converts numpy arrays, releases the GIL around heavy work, and turns every Rust
//! error (and, defensively, any panic) into a Python exception.

use std::panic::{catch_unwind, AssertUnwindSafe};

use numpy::ndarray::{Array1, Array2, Array3};
use numpy::{IntoPyArray, PyArray2, PyArray3, PyReadonlyArray2, PyReadonlyArray3};
use pyo3::exceptions::{PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use semlaps_core::camera::{pose_from_matrix, Intrinsics};
use semlaps_core::synthetic::sensor::DepthSensor;
use semlaps_core::synthetic::{gt_mesh, render, sensor, trajectory, RoomKind, Scene, SceneConfig};
use semlaps_core::Error;

mod map;
mod mcap;
mod segment;
mod sens;

pub(crate) fn to_py_err(e: Error) -> PyErr {
    match e {
        Error::InvalidInput(msg) => PyValueError::new_err(msg),
        Error::Io { .. } => PyOSError::new_err(e.to_string()),
    }
}

/// Runs `f` without the GIL, mapping errors and panics to Python exceptions.
pub(crate) fn run<T: Send>(py: Python<'_>, f: impl FnOnce() -> Result<T, Error> + Send) -> PyResult<T> {
    py.detach(|| catch_unwind(AssertUnwindSafe(f)))
        .map_err(|_| PyRuntimeError::new_err("internal error in semlaps-core (a bug: please report it)"))?
        .map_err(to_py_err)
}

/// Block keys from a (B, 3) int32 array.
pub(crate) fn block_keys(a: &numpy::PyReadonlyArray2<'_, i32>) -> PyResult<Vec<[i32; 3]>> {
    let b = a.as_array();
    if b.shape()[1] != 3 {
        return Err(PyValueError::new_err(format!("blocks must have shape (B, 3), got {:?}", b.shape())));
    }
    Ok(b.rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect())
}

pub(crate) fn matrix4(a: &PyReadonlyArray2<'_, f64>, what: &str) -> PyResult<nalgebra::Matrix4<f64>> {
    let v = a.as_array();
    if v.shape() != [4, 4] {
        return Err(PyValueError::new_err(format!("{what} must have shape (4, 4), got {:?}", v.shape())));
    }
    Ok(nalgebra::Matrix4::from_fn(|r, c| v[[r, c]]))
}

pub(crate) fn intrinsics(k: &PyReadonlyArray2<'_, f64>, width: usize, height: usize) -> PyResult<Intrinsics> {
    let v = k.as_array();
    if v.shape() != [3, 3] {
        return Err(PyValueError::new_err(format!("intrinsics must have shape (3, 3), got {:?}", v.shape())));
    }
    Intrinsics::new(v[[0, 0]], v[[1, 1]], v[[0, 2]], v[[1, 2]], width, height).map_err(to_py_err)
}

/// (N, 3) float32 points, checked for shape.
pub(crate) fn points3(a: &PyReadonlyArray2<'_, f32>, what: &str) -> PyResult<Vec<[f32; 3]>> {
    let p = a.as_array();
    if p.shape()[1] != 3 {
        return Err(PyValueError::new_err(format!("{what} must have shape (N, 3), got {:?}", p.shape())));
    }
    Ok(p.rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect())
}

type Nearest<'py> = (Bound<'py, numpy::PyArray1<i64>>, Bound<'py, numpy::PyArray1<f32>>);

/// For each query point (M, 3), the nearest reference point (N, 3) within `radius`
/// metres: `(index, distance)`, int64 (-1 where none is in range) and float32 (inf).
#[pyfunction]
#[pyo3(signature = (reference, queries, radius))]
fn nearest_points<'py>(
    py: Python<'py>,
    reference: PyReadonlyArray2<'py, f32>,
    queries: PyReadonlyArray2<'py, f32>,
    radius: f32,
) -> PyResult<Nearest<'py>> {
    let r = points3(&reference, "reference")?;
    let q = points3(&queries, "queries")?;
    let nn = run(py, || semlaps_core::spatial::nearest_within(&r, &q, radius))?;
    let index = nn.iter().map(|&(i, _)| i.map_or(-1, i64::from)).collect();
    let distance = nn.iter().map(|&(_, d)| d).collect();
    Ok((Array1::from_vec(index).into_pyarray(py), Array1::from_vec(distance).into_pyarray(py)))
}

/// A segmentation net's class scores (C, H, W) float32 as fusion takes them: (H, W, C)
/// float32 probabilities (with `softmax`, the scores are logits and these their softmax
/// per pixel), and the most likely class of each pixel (H, W) uint8 (the first of equal
/// scores), in one native pass.
#[pyfunction]
#[pyo3(signature = (planes, softmax = false))]
fn class_planes_to_pixels<'py>(
    py: Python<'py>,
    planes: PyReadonlyArray3<'py, f32>,
    softmax: bool,
) -> PyResult<PlanesToPixels<'py>> {
    use semlaps_core::map::Scores;
    let a = planes.as_array();
    let (c, h, w) = (a.shape()[0], a.shape()[1], a.shape()[2]);
    let data = map::contiguous(&a);
    let scores = if softmax { Scores::Logits } else { Scores::Probabilities };
    let (probs, labels) = run(py, || semlaps_core::map::class_planes_to_pixels(&data, c, scores))?;
    let probs = Array3::from_shape_vec((h, w, c), probs).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    let labels = Array2::from_shape_vec((h, w), labels).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    Ok((probs.into_pyarray(py), labels.into_pyarray(py)))
}

/// The most likely class of each pixel of a segmentation net's class scores (C, h, w)
/// float32, bilinearly upsampled to (height, width) as torch's
/// `interpolate(..., align_corners=False)` would: (height, width) uint8, the first of
/// equal scores. Only the labels are computed, not the upsampled scores.
#[pyfunction]
fn upsampled_labels<'py>(
    py: Python<'py>,
    planes: PyReadonlyArray3<'py, f32>,
    height: usize,
    width: usize,
) -> PyResult<Bound<'py, PyArray2<u8>>> {
    let a = planes.as_array();
    let (c, h, w) = (a.shape()[0], a.shape()[1], a.shape()[2]);
    let data = map::contiguous(&a);
    let labels = run(py, || semlaps_core::map::upsampled_labels(&data, c, (h, w), (height, width)))?;
    let labels = Array2::from_shape_vec((height, width), labels).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    Ok(labels.into_pyarray(py))
}

/// A depth image (H, W) float32 metres as the segmentation network takes it: its
/// one-pixel gaps (invalid pixels between two valid neighbours on opposite sides)
/// filled with the neighbours' mean; wider holes stay 0.
#[pyfunction]
fn fill_thin_depth_holes<'py>(
    py: Python<'py>,
    depth: PyReadonlyArray2<'py, f32>,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let a = depth.as_array();
    let (h, w) = (a.shape()[0], a.shape()[1]);
    let data = map::contiguous(&a);
    let filled = run(py, || semlaps_core::depth::fill_thin_holes(&data, w, h))?;
    let filled = Array2::from_shape_vec((h, w), filled).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    Ok(filled.into_pyarray(py))
}

type PlanesToPixels<'py> = (Bound<'py, PyArray3<f32>>, Bound<'py, PyArray2<u8>>);

/// A procedural furnished room with exact ground truth, fully determined by its seed.
#[pyclass(frozen, module = "semlaps._core")]
struct SyntheticScene {
    scene: Scene,
}

#[pymethods]
impl SyntheticScene {
    #[new]
    #[pyo3(signature = (seed, kind=None, ceiling=true))]
    fn new(py: Python<'_>, seed: u64, kind: Option<&str>, ceiling: bool) -> PyResult<Self> {
        let kind = match kind {
            None => None,
            Some(k) => Some(RoomKind::parse(k).ok_or_else(|| {
                let names: Vec<_> = RoomKind::ALL.iter().map(|k| k.name()).collect();
                PyValueError::new_err(format!("unknown room kind '{k}', expected one of: {}", names.join(", ")))
            })?),
        };
        let scene = run(py, || Ok(Scene::generate(seed, &SceneConfig { kind, ceiling })))?;
        Ok(SyntheticScene { scene })
    }

    #[getter]
    fn seed(&self) -> u64 {
        self.scene.seed
    }

    /// The room kind: living, bedroom, kitchen, bathroom or office.
    #[getter]
    fn kind(&self) -> &'static str {
        self.scene.kind.name()
    }

    /// Room extent (x, y, z) in metres; the room spans [0, x] x [0, y] x [0, z], z up.
    #[getter]
    fn size(&self) -> (f64, f64, f64) {
        (self.scene.size.x, self.scene.size.y, self.scene.size.z)
    }

    /// (instance id, NYU40 id) of every object in the scene.
    fn objects(&self) -> Vec<(u16, u16)> {
        self.scene.objects.iter().map(|o| (o.instance, o.nyu40)).collect()
    }

    /// Camera-to-world poses (frames, 4, 4) of a walk through the room.
    #[pyo3(signature = (frames, fps=30.0, speed=0.45))]
    fn trajectory<'py>(
        &self,
        py: Python<'py>,
        frames: usize,
        fps: f64,
        speed: f64,
    ) -> PyResult<Bound<'py, PyArray3<f64>>> {
        if !(fps > 0.0 && fps.is_finite() && speed > 0.0 && speed.is_finite()) {
            return Err(PyValueError::new_err(format!("fps and speed must be positive, got fps={fps} speed={speed}")));
        }
        let poses = run(py, || Ok(trajectory::walk(&self.scene, frames, &trajectory::WalkConfig { fps, speed })))?;
        let mut out = Array3::<f64>::zeros((frames, 4, 4));
        for (i, p) in poses.iter().enumerate() {
            let m = p.to_homogeneous();
            for r in 0..4 {
                for c in 0..4 {
                    out[[i, r, c]] = m[(r, c)];
                }
            }
        }
        Ok(out.into_pyarray(py))
    }

    /// Renders the view from `pose` (4x4 camera-to-world, OpenCV axes) with pinhole
    /// `intrinsics` (3x3). Returns a dict of `color` (H, W, 3) uint8, `depth` (H, W)
    /// float32 metres (0 = no hit), `label` (H, W) uint16 NYU40, `instance` (H, W) uint16,
    /// `incidence` (H, W) float32 |cos| between viewing ray and surface normal.
    fn render<'py>(
        &self,
        py: Python<'py>,
        pose: PyReadonlyArray2<'py, f64>,
        intrinsics: PyReadonlyArray2<'py, f64>,
        width: usize,
        height: usize,
    ) -> PyResult<Bound<'py, PyDict>> {
        let pose = pose_from_matrix(&matrix4(&pose, "pose")?).map_err(to_py_err)?;
        let k = self::intrinsics(&intrinsics, width, height)?;
        let out = run(py, || Ok(render::render(&self.scene, &k, &pose)))?;
        let (h, w) = (out.height, out.width);
        let shape_err = |e: numpy::ndarray::ShapeError| PyRuntimeError::new_err(e.to_string());
        let d = PyDict::new(py);
        d.set_item("color", Array3::from_shape_vec((h, w, 3), out.color).map_err(shape_err)?.into_pyarray(py))?;
        d.set_item("depth", Array2::from_shape_vec((h, w), out.depth).map_err(shape_err)?.into_pyarray(py))?;
        d.set_item("label", Array2::from_shape_vec((h, w), out.label).map_err(shape_err)?.into_pyarray(py))?;
        d.set_item("instance", Array2::from_shape_vec((h, w), out.instance).map_err(shape_err)?.into_pyarray(py))?;
        d.set_item("incidence", Array2::from_shape_vec((h, w), out.incidence).map_err(shape_err)?.into_pyarray(py))?;
        Ok(d)
    }

    /// The ground-truth mesh, faces subdivided to edges of at most `max_edge` metres.
    /// Returns a dict of `vertices` (N, 3) float32, `faces` (M, 3) int32, `colors` (N, 3)
    /// uint8, `labels` (N,) uint16 NYU40, `instances` (N,) uint16.
    #[pyo3(signature = (max_edge=0.02))]
    fn gt_mesh<'py>(&self, py: Python<'py>, max_edge: f64) -> PyResult<Bound<'py, PyDict>> {
        let mesh = run(py, || {
            check_edge(max_edge)?;
            Ok(gt_mesh::build(&self.scene, max_edge))
        })?;
        let flat = |rows: usize, cols: usize, v: Vec<f32>| Array2::from_shape_vec((rows, cols), v);
        let n = mesh.vertices.len();
        let m = mesh.faces.len();
        let shape_err = |e: numpy::ndarray::ShapeError| PyRuntimeError::new_err(e.to_string());
        let d = PyDict::new(py);
        d.set_item(
            "vertices",
            flat(n, 3, mesh.vertices.into_iter().flatten().collect()).map_err(shape_err)?.into_pyarray(py),
        )?;
        let faces: Vec<i32> = mesh.faces.into_iter().flatten().map(|i| i as i32).collect();
        d.set_item("faces", Array2::from_shape_vec((m, 3), faces).map_err(shape_err)?.into_pyarray(py))?;
        let colors: Vec<u8> = mesh.colors.into_iter().flatten().collect();
        d.set_item("colors", Array2::from_shape_vec((n, 3), colors).map_err(shape_err)?.into_pyarray(py))?;
        d.set_item("labels", Array1::from_vec(mesh.labels).into_pyarray(py))?;
        d.set_item("instances", Array1::from_vec(mesh.instances).into_pyarray(py))?;
        Ok(d)
    }

    /// Writes the ground-truth mesh as binary PLY (ScanNet `*_vh_clean_2.labels.ply` layout
    /// plus an `instance` property), atomically.
    #[pyo3(signature = (path, max_edge=0.02))]
    fn write_gt_mesh(&self, py: Python<'_>, path: std::path::PathBuf, max_edge: f64) -> PyResult<()> {
        run(py, || {
            check_edge(max_edge)?;
            semlaps_core::io::ply::write_labelled_mesh(&path, &gt_mesh::build(&self.scene, max_edge))
        })
    }

    fn __repr__(&self) -> String {
        let s = self.scene.size;
        format!(
            "SyntheticScene(seed={}, kind='{}', size=({:.2}, {:.2}, {:.2}), objects={})",
            self.scene.seed,
            self.scene.kind.name(),
            s.x,
            s.y,
            s.z,
            self.scene.objects.len()
        )
    }
}

fn check_edge(max_edge: f64) -> Result<(), Error> {
    if !(max_edge.is_finite() && max_edge >= 0.002) {
        return Err(Error::invalid(format!("max_edge must be at least 0.002 m, got {max_edge}")));
    }
    Ok(())
}

/// Applies a depth-sensor model ("exact", "kinect" or "d455") to exact depth in metres
/// (H, W float32, 0 = no hit) given per-pixel incidence cosines (H, W float32).
/// Returns depth in millimetres (H, W uint16, 0 = invalid). Deterministic in (seed, frame).
#[pyfunction]
#[pyo3(signature = (depth, incidence, sensor, seed=0, frame=0))]
fn apply_depth_noise<'py>(
    py: Python<'py>,
    depth: PyReadonlyArray2<'py, f32>,
    incidence: PyReadonlyArray2<'py, f32>,
    sensor: &str,
    seed: u64,
    frame: u64,
) -> PyResult<Bound<'py, PyArray2<u16>>> {
    let model = DepthSensor::parse(sensor).map_err(to_py_err)?;
    let (d, inc) = (depth.as_array(), incidence.as_array());
    if d.shape() != inc.shape() {
        return Err(PyValueError::new_err(format!(
            "depth {:?} and incidence {:?} must have the same shape",
            d.shape(),
            inc.shape()
        )));
    }
    let (h, w) = (d.shape()[0], d.shape()[1]);
    if h == 0 || w == 0 {
        return Err(PyValueError::new_err("depth image is empty"));
    }
    let (dv, iv): (Vec<f32>, Vec<f32>) = (d.iter().copied().collect(), inc.iter().copied().collect());
    let mm = run(py, || sensor::apply(model, &dv, &iv, w, seed, frame))?;
    Array2::from_shape_vec((h, w), mm).map(|a| a.into_pyarray(py)).map_err(|e| PyRuntimeError::new_err(e.to_string()))
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // The importing thread (normally Python's main thread) works in the native pool: the
    // pipeline's key-frames took about 1 ms less. Other Python threads' calls still run.
    semlaps_core::threads::join_the_thread_pool(false);
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<SyntheticScene>()?;
    m.add_class::<map::VoxelMap>()?;
    m.add_class::<segment::IncrementalQpos>()?;
    m.add_function(wrap_pyfunction!(map::write_mesh_ply, m)?)?;
    m.add_function(wrap_pyfunction!(segment::qpos_mesh, m)?)?;
    m.add_function(wrap_pyfunction!(segment::qpos_voxels, m)?)?;
    m.add_function(wrap_pyfunction!(segment::felzenszwalb_mesh, m)?)?;
    m.add_function(wrap_pyfunction!(segment::felzenszwalb_voxels, m)?)?;
    m.add_function(wrap_pyfunction!(segment::supervoxel_mesh, m)?)?;
    m.add_function(wrap_pyfunction!(segment::supervoxel_voxels, m)?)?;
    m.add_function(wrap_pyfunction!(segment::segmentation_metrics, m)?)?;
    m.add_function(wrap_pyfunction!(segment::label_components, m)?)?;
    m.add_function(wrap_pyfunction!(segment::segment_table_voxels, m)?)?;
    m.add_function(wrap_pyfunction!(segment::segment_table_mesh, m)?)?;
    m.add_function(wrap_pyfunction!(segment::segconv_kernel_inputs, m)?)?;
    m.add_function(wrap_pyfunction!(segment::segconv_rerun, m)?)?;
    m.add_function(wrap_pyfunction!(apply_depth_noise, m)?)?;
    m.add_function(wrap_pyfunction!(nearest_points, m)?)?;
    m.add_function(wrap_pyfunction!(class_planes_to_pixels, m)?)?;
    m.add_function(wrap_pyfunction!(upsampled_labels, m)?)?;
    m.add_function(wrap_pyfunction!(fill_thin_depth_holes, m)?)?;
    m.add_class::<mcap::McapRgbd>()?;
    m.add_class::<sens::SensFile>()?;
    Ok(())
}
