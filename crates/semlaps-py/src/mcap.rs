//! `McapRgbd`: an MCAP log (ROS 2) read as an RGB-D sequence.

use std::path::PathBuf;

use numpy::ndarray::{Array2, Array3};
use numpy::IntoPyArray;
use pyo3::exceptions::PyIndexError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use semlaps_core::io::mcap::{RgbdLog, RgbdOptions};

use crate::run;

/// The reader's decompressors are neither Send nor Sync, so the object stays on the
/// thread that made it and frames are read while holding the GIL.
#[pyclass(module = "semlaps._core", unsendable)]
pub struct McapRgbd {
    log: RgbdLog,
}

#[pymethods]
impl McapRgbd {
    /// Opens `path` and plans its frames (one pass over the file). Topics and frames
    /// not given are chosen automatically where that is unambiguous.
    #[new]
    #[pyo3(signature = (path, color_topic=None, depth_topic=None, info_topic=None, pose_topic=None,
                        world_frame=None, camera_frame=None, tolerance=0.02))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        color_topic: Option<String>,
        depth_topic: Option<String>,
        info_topic: Option<String>,
        pose_topic: Option<String>,
        world_frame: Option<String>,
        camera_frame: Option<String>,
        tolerance: f64,
    ) -> PyResult<Self> {
        let options = RgbdOptions {
            color_topic,
            depth_topic,
            info_topic,
            pose_topic,
            world_frame,
            camera_frame,
            tolerance_ns: Some((tolerance * 1e9) as i64),
        };
        Ok(McapRgbd { log: run(py, || RgbdLog::open(&path, &options))? })
    }

    fn __len__(&self) -> usize {
        self.log.len()
    }

    #[getter]
    fn color_topic(&self) -> String {
        self.log.color_topic.clone()
    }

    #[getter]
    fn depth_topic(&self) -> String {
        self.log.depth_topic.clone()
    }

    #[getter]
    fn warnings(&self) -> Vec<String> {
        self.log.warnings.clone()
    }

    /// Every topic of the log as (topic, schema name, message count), sorted by topic.
    #[getter]
    fn topics(&self) -> Vec<(String, String, u64)> {
        self.log.topics.clone()
    }

    /// Depth-image times of the frames, nanoseconds.
    #[getter]
    fn stamps(&self) -> Vec<i64> {
        self.log.stamps()
    }

    /// (3, 3) float64 pinhole intrinsics from the camera info.
    #[getter]
    fn intrinsics<'py>(&self, py: Python<'py>) -> Bound<'py, numpy::PyArray2<f64>> {
        let k = self.log.info.k;
        Array2::from_shape_fn((3, 3), |(r, c)| k[r * 3 + c]).into_pyarray(py)
    }

    /// Frame `i`: {"color" (H, W, 3) uint8, "depth" (H, W) float32 metres, "pose" (4, 4)
    /// camera-to-world, "stamp" ns}. Reading forward streams; going back re-reads.
    fn frame<'py>(&mut self, py: Python<'py>, i: usize) -> PyResult<Bound<'py, PyDict>> {
        if i >= self.log.len() {
            return Err(PyIndexError::new_err(format!("frame {i} out of range (the log has {})", self.log.len())));
        }
        let log = &mut self.log;
        let f = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| log.frame(i)))
            .map_err(|_| pyo3::exceptions::PyRuntimeError::new_err("internal error reading the MCAP log (a bug)"))?
            .map_err(crate::to_py_err)?;
        let d = PyDict::new(py);
        let shape_err = |e: numpy::ndarray::ShapeError| pyo3::exceptions::PyValueError::new_err(e.to_string());
        d.set_item(
            "color",
            Array3::from_shape_vec((f.height, f.width, 3), f.color).map_err(shape_err)?.into_pyarray(py),
        )?;
        d.set_item("depth", Array2::from_shape_vec((f.height, f.width), f.depth).map_err(shape_err)?.into_pyarray(py))?;
        let m = f.pose.to_homogeneous();
        d.set_item("pose", Array2::from_shape_fn((4, 4), |(r, c)| m[(r, c)]).into_pyarray(py))?;
        d.set_item("stamp", f.stamp)?;
        Ok(d)
    }
}
