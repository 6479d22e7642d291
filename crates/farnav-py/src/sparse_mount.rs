//! `SparseMountFilter`: a thin newtype over the core's sparse-star mount filter of the cold
//! start, stepped with the core's `FrameResult` (read in place, no per-cluster copy into Python)
//! or with cluster arrays (the cross-check tests).

use farnav_core::pipeline::ClusterClass;
use farnav_core::sparse_mount::{CoreFrame, MountReport, Sighting, SparseMountConfig, SparseMountFilter};
use farnav_core::{quat_to_xyzw, Vec2, Vec3};
use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::arrays::{rows, vec1};
use crate::camera::PyCameraModel;
use crate::config::{as_table, join, key_of, num, uint, unknown};
use crate::convert::{quat_arg, quat_py};
use crate::errors::{err, IntoPyResult, Kind};
use crate::pipeline::PyFrameResult;

/// Dict of the filter's config (the `[cold_start]` keys it uses).
fn config_to_dict<'py>(py: Python<'py>, c: &SparseMountConfig) -> PyResult<Bound<'py, PyDict>> {
    let SparseMountConfig {
        centroid_sigma_px,
        mount_sigma0_deg,
        mount_drift_arcsec,
        gate_px,
        core_trust_stars,
        check_frames,
        vote_frames,
        vote_radius_px,
        vote_stars,
        vote_min,
        vote_min_frames,
    } = c;
    let d = PyDict::new(py);
    d.set_item("centroid_sigma_px", *centroid_sigma_px)?;
    d.set_item("mount_sigma0_deg", *mount_sigma0_deg)?;
    d.set_item("mount_drift_arcsec", *mount_drift_arcsec)?;
    d.set_item("gate_px", *gate_px)?;
    d.set_item("core_trust_stars", *core_trust_stars)?;
    d.set_item("check_frames", *check_frames)?;
    d.set_item("vote_frames", *vote_frames)?;
    d.set_item("vote_radius_px", *vote_radius_px)?;
    d.set_item("vote_stars", *vote_stars)?;
    d.set_item("vote_min", *vote_min)?;
    d.set_item("vote_min_frames", *vote_min_frames)?;
    Ok(d)
}

/// The filter's config from a dict of its keys (missing keys keep the defaults).
fn config_from_dict(obj: Option<&Bound<'_, PyAny>>) -> PyResult<SparseMountConfig> {
    let mut c = SparseMountConfig::default();
    let Some(obj) = obj.filter(|o| !o.is_none()) else {
        return Ok(c);
    };
    let prefix = "cold_start";
    let d = as_table(obj, prefix)?;
    for (k, v) in d.iter() {
        let key = key_of(&k, prefix)?;
        let p = join(prefix, &key);
        match key.as_str() {
            "centroid_sigma_px" => c.centroid_sigma_px = num(&v, &p)?,
            "mount_sigma0_deg" => c.mount_sigma0_deg = num(&v, &p)?,
            "mount_drift_arcsec" => c.mount_drift_arcsec = num(&v, &p)?,
            "gate_px" => c.gate_px = num(&v, &p)?,
            "core_trust_stars" => c.core_trust_stars = uint(&v, &p)?,
            "check_frames" => c.check_frames = uint(&v, &p)?,
            "vote_frames" => c.vote_frames = uint(&v, &p)?,
            "vote_radius_px" => c.vote_radius_px = num(&v, &p)?,
            "vote_stars" => c.vote_stars = uint(&v, &p)?,
            "vote_min" => c.vote_min = uint(&v, &p)?,
            "vote_min_frames" => c.vote_min_frames = uint(&v, &p)?,
            _ => return Err(unknown(&p, prefix, &config_to_dict(d.py(), &c)?)),
        }
    }
    Ok(c)
}

/// The report as the dict `ColdStart.after` returns.
fn report_dict<'py>(py: Python<'py>, r: &MountReport) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("q_cam_from_j2000", quat_py(py, &r.q_cam_from_j2000))?;
    match r.los_j2000 {
        Some(l) => d.set_item("los_j2000", PyArray1::from_slice(py, &[l.x, l.y, l.z]))?,
        None => d.set_item("los_j2000", py.None())?,
    }
    d.set_item("q_cam_from_body", quat_py(py, &r.q_cam_from_body))?;
    d.set_item("mount_sigma_arcsec", r.mount_sigma_arcsec)?;
    d.set_item("cluster_overflow", r.cluster_overflow)?;
    Ok(d)
}

/// The sparse-star mount filter of the cold start (`farnav_core::sparse_mount`).
#[pyclass(name = "SparseMountFilter", module = "farnav._core")]
pub struct PySparseMountFilter(pub SparseMountFilter);

#[pymethods]
impl PySparseMountFilter {
    #[new]
    #[pyo3(signature = (config, camera, hip, los_j2000, mag, q_cam_from_body_prior, max_clusters=1024))]
    fn new(
        config: Option<&Bound<'_, PyAny>>,
        camera: &PyCameraModel,
        hip: &Bound<'_, PyAny>,
        los_j2000: &Bound<'_, PyAny>,
        mag: &Bound<'_, PyAny>,
        q_cam_from_body_prior: &Bound<'_, PyAny>,
        max_clusters: usize,
    ) -> PyResult<Self> {
        let config = config_from_dict(config)?;
        let ids_f = vec1(hip, "hip")?;
        let mut ids = Vec::with_capacity(ids_f.len());
        for (i, v) in ids_f.iter().enumerate() {
            if !(v.fract() == 0.0 && *v >= 0.0 && *v <= u32::MAX as f64) {
                return Err(err(Kind::Config, format!("catalog: star {i}: hip must be an integer in [0, 2**32), got {v}"), Some("hip")));
            }
            ids.push(*v as u32);
        }
        let (los, _) = rows::<3>(los_j2000, "los_j2000")?;
        let los: Vec<Vec3> = los.iter().map(|r| Vec3::new(r[0], r[1], r[2])).collect();
        let mag = vec1(mag, "mag")?;
        let q = quat_arg(q_cam_from_body_prior, "q_cam_from_body_prior")?;
        SparseMountFilter::new(config, camera.0.clone(), &ids, &los, &mag, q, max_clusters).py().map(PySparseMountFilter)
    }

    /// The mount M, q_cam_from_body (4,), scalar last.
    #[getter]
    fn q_cam_from_body<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        quat_py(py, &self.0.mount())
    }

    /// The information matrix of the mount rotation (3, 3), 1/rad^2.
    #[getter]
    fn information<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let m = self.0.information();
        let rows: Vec<Vec<f64>> = (0..3).map(|r| (0..3).map(|c| m[(r, c)]).collect()).collect();
        PyArray2::from_vec2(py, &rows).map_err(|e| err(Kind::Core, format!("internal shape error: {e}"), None))
    }

    /// The mount is confirmed since the last check became due.
    #[getter]
    fn verified(&self) -> bool {
        self.0.verified()
    }

    #[setter]
    fn set_verified(&mut self, v: bool) {
        self.0.set_verified(v);
    }

    /// Frames in a row with clusters but no identified star.
    #[getter]
    fn dark_frames(&self) -> u32 {
        self.0.dark_frames()
    }

    /// The filter's parameters as a dict.
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        config_to_dict(py, self.0.config())
    }

    /// Replace the mount (x, y, z, w) with 1-sigma `sigma_rad` on each axis; forgets the votes.
    fn set_mount(&mut self, q_cam_from_body: &Bound<'_, PyAny>, sigma_rad: f64) -> PyResult<()> {
        let q = quat_arg(q_cam_from_body, "q_cam_from_body")?;
        self.0.set_mount(q, sigma_rad).py()
    }

    /// `core_mount^-1 * M * q_body_from_j2000` (4,): the attitude to give the core.
    fn core_attitude<'py>(
        &self,
        py: Python<'py>,
        q_core_mount: &Bound<'py, PyAny>,
        q_body_from_j2000: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let m = quat_arg(q_core_mount, "q_core_mount")?;
        let q = quat_arg(q_body_from_j2000, "q_body_from_j2000")?;
        Ok(PyArray1::from_slice(py, &quat_to_xyzw(&self.0.core_attitude(&m, &q))))
    }

    /// 1-sigma uncertainty of the mount along its worst axis, arcsec.
    fn mount_sigma_arcsec(&self) -> f64 {
        self.0.mount_sigma_arcsec()
    }

    /// Learn from the core's `result` on a frame with telemetry attitude; returns the dict of
    /// `q_cam_from_j2000`, `los_j2000` (None without a target), `q_cam_from_body`,
    /// `mount_sigma_arcsec` and `cluster_overflow`.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        q_body_from_j2000: &Bound<'py, PyAny>,
        result: &Bound<'py, PyFrameResult>,
        q_core_mount_before: &Bound<'py, PyAny>,
        q_core_mount_after: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let r = &result.get().0;
        let frame = CoreFrame {
            q_body_from_j2000: quat_arg(q_body_from_j2000, "q_body_from_j2000")?,
            q_aberration: r.q_aberration,
            core_mount_before: quat_arg(q_core_mount_before, "q_core_mount_before")?,
            core_mount_after: quat_arg(q_core_mount_after, "q_core_mount_after")?,
            attitude_updated: r.attitude_updated,
            n_stars: r.n_stars,
            target_px: r.target.map(|t| Vec2::new(t.x_px, t.y_px)),
        };
        let c = &r.clusters;
        let n = c.x.len().min(c.y.len()).min(c.hip.len()).min(c.class.len());
        let sightings = (0..n).map(|k| Sighting {
            x_px: c.x[k],
            y_px: c.y[k],
            hip: c.hip[k],
            free: c.class[k] == ClusterClass::Unknown,
        });
        let report = self.0.step(&frame, sightings);
        report_dict(py, &report)
    }

    /// [`step`] from cluster arrays: centres `x`, `y` (pixels), `hip` (0: not a star), `cls`
    /// (0: unexplained, 1 star, 2 target, 3 hot spot) and the target centre or None.
    #[pyo3(signature = (q_body_from_j2000, q_aberration, q_core_mount_before, q_core_mount_after,
                        attitude_updated, n_stars, x, y, hip, cls, target_xy=None))]
    #[allow(clippy::too_many_arguments)]
    fn step_clusters<'py>(
        &mut self,
        py: Python<'py>,
        q_body_from_j2000: &Bound<'py, PyAny>,
        q_aberration: &Bound<'py, PyAny>,
        q_core_mount_before: &Bound<'py, PyAny>,
        q_core_mount_after: &Bound<'py, PyAny>,
        attitude_updated: bool,
        n_stars: u32,
        x: &Bound<'py, PyAny>,
        y: &Bound<'py, PyAny>,
        hip: &Bound<'py, PyAny>,
        cls: &Bound<'py, PyAny>,
        target_xy: Option<(f64, f64)>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let frame = CoreFrame {
            q_body_from_j2000: quat_arg(q_body_from_j2000, "q_body_from_j2000")?,
            q_aberration: quat_arg(q_aberration, "q_aberration")?,
            core_mount_before: quat_arg(q_core_mount_before, "q_core_mount_before")?,
            core_mount_after: quat_arg(q_core_mount_after, "q_core_mount_after")?,
            attitude_updated,
            n_stars,
            target_px: target_xy.map(|(tx, ty)| Vec2::new(tx, ty)),
        };
        let (x, y, hip, cls) = (vec1(x, "x")?, vec1(y, "y")?, vec1(hip, "hip")?, vec1(cls, "cls")?);
        if y.len() != x.len() || hip.len() != x.len() || cls.len() != x.len() {
            let msg = format!("x, y, hip and cls must have one length, got {}, {}, {}, {}", x.len(), y.len(), hip.len(), cls.len());
            return Err(err(Kind::Input, msg, Some("x")));
        }
        if let Some(h) = hip.iter().find(|h| !(h.fract() == 0.0 && **h >= 0.0 && **h <= u32::MAX as f64)) {
            return Err(err(Kind::Input, format!("hip must be integers in [0, 2**32), got {h}"), Some("hip")));
        }
        let sightings = (0..x.len()).map(|k| Sighting { x_px: x[k], y_px: y[k], hip: hip[k] as u32, free: cls[k] == 0.0 });
        let report = self.0.step(&frame, sightings);
        report_dict(py, &report)
    }

    fn __repr__(&self) -> String {
        let q = quat_to_xyzw(&self.0.mount());
        format!("SparseMountFilter(q_cam_from_body={q:?}, sigma={:.3} arcsec)", self.0.mount_sigma_arcsec())
    }
}
