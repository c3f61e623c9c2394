//! `SensFile`: ScanNet's `.sens` sensor stream.

use std::path::PathBuf;

use numpy::ndarray::{Array2, Array3};
use numpy::IntoPyArray;
use pyo3::exceptions::{PyIndexError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};

use semlaps_core::io::sens;

use crate::run;

#[pyclass(module = "semlaps._core")]
pub struct SensFile {
    inner: sens::SensFile,
}

fn mat4<'py>(py: Python<'py>, m: &[f32; 16]) -> Bound<'py, numpy::PyArray2<f64>> {
    Array2::from_shape_fn((4, 4), |(r, c)| m[r * 4 + c] as f64).into_pyarray(py)
}

fn frame_dict<'py>(
    py: Python<'py>,
    (cw, ch): (usize, usize),
    h: &sens::SensHeader,
    f: sens::SensFrame,
) -> PyResult<Bound<'py, PyDict>> {
    let shape = |e: numpy::ndarray::ShapeError| PyValueError::new_err(e.to_string());
    let d = PyDict::new(py);
    let (dw, dh) = (h.depth_width as usize, h.depth_height as usize);
    d.set_item("color", Array3::from_shape_vec((ch, cw, 3), f.color).map_err(shape)?.into_pyarray(py))?;
    d.set_item("depth", Array2::from_shape_vec((dh, dw), f.depth).map_err(shape)?.into_pyarray(py))?;
    d.set_item("pose", mat4(py, &f.pose))?;
    d.set_item("timestamp_color", f.timestamp_color)?;
    d.set_item("timestamp_depth", f.timestamp_depth)?;
    Ok(d)
}

impl SensFile {
    fn check(&self, i: usize) -> PyResult<()> {
        if i >= self.inner.len() {
            return Err(PyIndexError::new_err(format!("frame {i} out of range (the file has {})", self.inner.len())));
        }
        Ok(())
    }
}

#[pymethods]
impl SensFile {
    /// Opens `path` and indexes its frames (no payload is read).
    #[new]
    fn new(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        Ok(SensFile { inner: run(py, || sens::SensFile::open(&path))? })
    }

    fn __len__(&self) -> usize {
        self.inner.len()
    }

    #[getter]
    fn warnings(&self) -> Vec<String> {
        self.inner.warnings.clone()
    }

    /// The header: sensor_name, the four 4x4 matrices, compressions, sizes, depth_shift, frames.
    #[getter]
    fn header<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let h = &self.inner.header;
        let d = PyDict::new(py);
        d.set_item("version", h.version)?;
        d.set_item("sensor_name", &h.sensor_name)?;
        d.set_item("intrinsic_color", mat4(py, &h.intrinsic_color))?;
        d.set_item("extrinsic_color", mat4(py, &h.extrinsic_color))?;
        d.set_item("intrinsic_depth", mat4(py, &h.intrinsic_depth))?;
        d.set_item("extrinsic_depth", mat4(py, &h.extrinsic_depth))?;
        d.set_item("color_compression", h.color_compression)?;
        d.set_item("depth_compression", h.depth_compression)?;
        d.set_item("color_size", (h.color_width, h.color_height))?;
        d.set_item("depth_size", (h.depth_width, h.depth_height))?;
        d.set_item("depth_shift", h.depth_shift)?;
        d.set_item("frames", h.frames)?;
        Ok(d)
    }

    /// (4, 4) camera-to-world pose of frame `i` (may hold -inf where tracking failed).
    fn pose<'py>(&self, py: Python<'py>, i: usize) -> PyResult<Bound<'py, numpy::PyArray2<f64>>> {
        let p = self.inner.pose(i).ok_or_else(|| PyIndexError::new_err(format!("frame {i} out of range")))?;
        Ok(mat4(py, &p))
    }

    /// Frame `i`: {"color" (H, W, 3) uint8 at the colour size, "depth" (h, w) float32
    /// metres at the depth size, "pose" (4, 4), "timestamp_color", "timestamp_depth"}.
    fn frame<'py>(&mut self, py: Python<'py>, i: usize) -> PyResult<Bound<'py, PyDict>> {
        self.check(i)?;
        let inner = &mut self.inner;
        let f = run(py, || inner.frame(i))?;
        let h = &self.inner.header;
        frame_dict(py, (h.color_width as usize, h.color_height as usize), h, f)
    }

    /// Frames `indices` as `frame` gives them, decoded in parallel (the GIL released), with
    /// colour resized (bilinear) to `color_size` = (width, height) when given.
    #[pyo3(signature = (indices, color_size=None))]
    fn frames<'py>(
        &mut self,
        py: Python<'py>,
        indices: Vec<usize>,
        color_size: Option<(usize, usize)>,
    ) -> PyResult<Vec<Bound<'py, PyDict>>> {
        for &i in &indices {
            self.check(i)?;
        }
        let inner = &mut self.inner;
        let decoded = run(py, || Ok(inner.frames(&indices, color_size)))?;
        let h = &self.inner.header;
        let size = color_size.unwrap_or((h.color_width as usize, h.color_height as usize));
        decoded.into_iter().map(|f| frame_dict(py, size, h, f.map_err(crate::to_py_err)?)).collect()
    }

    /// The stored colour and depth payloads of frame `i`, undecoded.
    fn raw<'py>(&mut self, py: Python<'py>, i: usize) -> PyResult<(Bound<'py, PyBytes>, Bound<'py, PyBytes>)> {
        let inner = &mut self.inner;
        let (c, d) = run(py, || inner.raw(i))?;
        Ok((PyBytes::new(py, &c), PyBytes::new(py, &d)))
    }
}
