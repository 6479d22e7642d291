//! `FrameProcessor` and `FrameResult`.

use farnav_core::detect::{ImageView, Pixel};
use farnav_core::pipeline::{ClusterClass, FrameStatus};
use farnav_core::{FrameInput, FrameProcessor, FrameResult, Quat, Vec3};
use numpy::PyArray1;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::arrays::{borrow_image, rows, vector_fast, ImageArg};
use crate::camera::{PyCameraModel, PyStarCatalog};
use crate::config::{capacities_from_dict, capacities_to_dict, pipeline_from_dict, pipeline_to_dict};
use crate::convert::{detect_stats_dict, quat_arg, quat_py, starid_stats_dict, track_stats_dict};
use crate::errors::IntoPyResult;

/// The pipeline of the paper's Fig. 1 with its state carried over frames.
#[pyclass(name = "FrameProcessor", module = "farnav._core")]
pub struct PyFrameProcessor(pub FrameProcessor);

fn run<T: Pixel>(
    py: Python<'_>,
    fp: &mut FrameProcessor,
    image: ImageView<'_, T>,
    t_j2000_s: f64,
    q_body_from_j2000: Quat,
    v_j2000_mps: Option<Vec3>,
) -> PyResult<PyFrameResult> {
    let input = FrameInput { image, t_j2000_s, q_body_from_j2000, v_j2000_mps };
    // The result is cloned before the interpreter is re-acquired: the clone is a few small
    // per-cluster vectors, and the processor's buffers stay reusable for the next frame.
    py.detach(|| fp.process_frame(&input).cloned()).py().map(PyFrameResult)
}

#[pymethods]
impl PyFrameProcessor {
    #[new]
    #[pyo3(signature = (config, camera, catalog, q_cam_from_body_prior, capacities=None))]
    fn new(
        config: Option<&Bound<'_, PyAny>>,
        camera: &PyCameraModel,
        catalog: &PyStarCatalog,
        q_cam_from_body_prior: &Bound<'_, PyAny>,
        capacities: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let config = pipeline_from_dict(config)?;
        let caps = capacities_from_dict(capacities)?;
        let q = quat_arg(q_cam_from_body_prior, "q_cam_from_body_prior")?;
        FrameProcessor::new(config, camera.0.clone(), catalog.0.clone(), q, caps).py().map(PyFrameProcessor)
    }

    /// Seed the hot-pixel map with known hot pixels (n, 2), pixels.
    fn set_hotspots(&mut self, xy_px: &Bound<'_, PyAny>) -> PyResult<()> {
        let (xy, _) = rows::<2>(xy_px, "xy_px")?;
        self.0.set_hotspots(&xy);
        Ok(())
    }

    /// Process one frame; the GIL is released while the core runs.
    #[pyo3(signature = (image, t_j2000_s, q_body_from_j2000, v_j2000_mps=None))]
    fn process_frame(
        &mut self,
        py: Python<'_>,
        image: &Bound<'_, PyAny>,
        t_j2000_s: f64,
        q_body_from_j2000: &Bound<'_, PyAny>,
        v_j2000_mps: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<PyFrameResult> {
        let q = quat_arg(q_body_from_j2000, "q_body_from_j2000")?;
        let v = match v_j2000_mps.filter(|v| !v.is_none()) {
            Some(v) => {
                let a = vector_fast::<3>(v, "v_j2000_mps")?;
                Some(Vec3::new(a[0], a[1], a[2]))
            }
            None => None,
        };
        let img = borrow_image(image)?;
        match &img {
            ImageArg::U8(b) => run(py, &mut self.0, b.view()?, t_j2000_s, q, v),
            ImageArg::U16(b) => run(py, &mut self.0, b.view()?, t_j2000_s, q, v),
            ImageArg::F32(b) => run(py, &mut self.0, b.view()?, t_j2000_s, q, v),
        }
    }

    /// Forget the history (tracks, target, mount back to the prior); keeps the hot-pixel map.
    fn reset(&mut self) {
        self.0.reset();
    }

    /// Current mount estimate q_cam_from_body (4,), scalar last.
    #[getter]
    fn q_cam_from_body<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        quat_py(py, &self.0.q_cam_from_body())
    }

    /// The resolved configuration as a nested dict.
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        pipeline_to_dict(py, self.0.config())
    }
}

/// Everything the pipeline reports about one frame.
#[pyclass(name = "FrameResult", module = "farnav._core", frozen)]
pub struct PyFrameResult(pub FrameResult);

fn status_name(s: FrameStatus) -> &'static str {
    match s {
        FrameStatus::Target => "target",
        FrameStatus::NoTarget => "no_target",
        FrameStatus::Empty => "empty",
    }
}

fn class_code(c: ClusterClass) -> u8 {
    match c {
        ClusterClass::Unknown => 0,
        ClusterClass::Star => 1,
        ClusterClass::Target => 2,
        ClusterClass::Hotspot => 3,
    }
}

#[pymethods]
impl PyFrameResult {
    /// "target", "no_target" or "empty".
    #[getter]
    fn status(&self) -> &'static str {
        status_name(self.0.status)
    }
    /// A target was reported.
    #[getter]
    fn target_found(&self) -> bool {
        self.0.target.is_some()
    }
    /// Target centre x, distorted pixels (NaN without a target).
    #[getter]
    fn target_x(&self) -> f64 {
        self.0.target.map_or(f64::NAN, |t| t.x_px)
    }
    /// Target centre y, distorted pixels (NaN without a target).
    #[getter]
    fn target_y(&self) -> f64 {
        self.0.target.map_or(f64::NAN, |t| t.y_px)
    }
    /// Unit line of sight in J2000 (3,), or None.
    #[getter]
    fn los_j2000<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray1<f64>>> {
        self.0.target.map(|t| PyArray1::from_slice(py, &[t.los_j2000.x, t.los_j2000.y, t.los_j2000.z]))
    }
    /// Target confidence in [0, 1] (NaN without a target).
    #[getter]
    fn target_confidence(&self) -> f64 {
        self.0.target.map_or(f64::NAN, |t| t.confidence)
    }
    /// Target flag bits (0 without a target).
    #[getter]
    fn target_flags(&self) -> u32 {
        self.0.target.map_or(0, |t| t.flags)
    }
    /// Index of the target cluster in `clusters`, or None (no target, or coasted).
    #[getter]
    fn target_cluster(&self) -> Option<u32> {
        self.0.target.and_then(|t| t.cluster)
    }
    /// Camera attitude used for this frame (aberration corrected), (4,).
    #[getter]
    fn q_cam_from_j2000<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        quat_py(py, &self.0.q_cam_from_j2000)
    }
    /// Mount estimate used for this frame, (4,).
    #[getter]
    fn q_cam_from_body<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        quat_py(py, &self.0.q_cam_from_body)
    }
    /// Aberration correction quaternion of eq. 24, (4,).
    #[getter]
    fn q_aberration<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        quat_py(py, &self.0.q_aberration)
    }
    /// The q-method ran and the mount filter was updated.
    #[getter]
    fn attitude_updated(&self) -> bool {
        self.0.attitude_updated
    }
    /// Clusters detected.
    #[getter]
    fn n_clusters(&self) -> u32 {
        self.0.n_clusters
    }
    /// Clusters identified as stars.
    #[getter]
    fn n_stars(&self) -> u32 {
        self.0.n_stars
    }
    /// Clusters marked as hot spots.
    #[getter]
    fn n_hotspots(&self) -> u32 {
        self.0.n_hotspots
    }
    /// Background level B, intensity.
    #[getter]
    fn background(&self) -> f64 {
        self.0.detect.background
    }
    /// Background noise sigma, intensity.
    #[getter]
    fn noise(&self) -> f64 {
        self.0.detect.noise
    }
    /// Low threshold used, intensity.
    #[getter]
    fn i1(&self) -> f64 {
        self.0.detect.i1
    }
    /// High threshold used, intensity.
    #[getter]
    fn i2(&self) -> f64 {
        self.0.detect.i2
    }
    /// More clusters than capacity; the faintest were dropped.
    #[getter]
    fn cluster_overflow(&self) -> bool {
        self.0.detect.cluster_overflow
    }
    /// Per-cluster table: dict of 1-D arrays.
    #[getter]
    fn clusters<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let c = &self.0.clusters;
        let d = PyDict::new(py);
        d.set_item("x", PyArray1::from_slice(py, &c.x))?;
        d.set_item("y", PyArray1::from_slice(py, &c.y))?;
        d.set_item("weighted_size", PyArray1::from_slice(py, &c.weighted_size))?;
        d.set_item("n_pixels", PyArray1::from_slice(py, &c.n_pixels))?;
        d.set_item("peak", PyArray1::from_slice(py, &c.peak))?;
        d.set_item("flags", PyArray1::from_slice(py, &c.flags))?;
        let class: Vec<u8> = c.class.iter().map(|k| class_code(*k)).collect();
        d.set_item("class", PyArray1::from_vec(py, class))?;
        d.set_item("hip", PyArray1::from_slice(py, &c.hip))?;
        d.set_item("track_id", PyArray1::from_slice(py, &c.track_id))?;
        Ok(d)
    }
    /// Stage statistics: detect, starid and track, as a nested dict.
    #[getter]
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        d.set_item("detect", detect_stats_dict(py, &self.0.detect)?)?;
        d.set_item("starid", starid_stats_dict(py, &self.0.starid)?)?;
        d.set_item("track", track_stats_dict(py, &self.0.track)?)?;
        Ok(d)
    }

    fn __repr__(&self) -> String {
        let r = &self.0;
        match r.target {
            Some(t) => format!(
                "FrameResult(status='{}', target=({:.3}, {:.3}), n_clusters={}, n_stars={}, n_hotspots={})",
                status_name(r.status),
                t.x_px,
                t.y_px,
                r.n_clusters,
                r.n_stars,
                r.n_hotspots
            ),
            None => format!(
                "FrameResult(status='{}', n_clusters={}, n_stars={}, n_hotspots={})",
                status_name(r.status),
                r.n_clusters,
                r.n_stars,
                r.n_hotspots
            ),
        }
    }
}

/// Capacities as a dict (for the stub and the front's defaults).
#[pyfunction]
pub fn default_capacities(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    capacities_to_dict(py, &farnav_core::Capacities::default())
}
