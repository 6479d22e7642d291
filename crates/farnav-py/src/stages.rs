//! Stage functions, exposed so that each stage can be cross-checked against an independent
//! implementation (scipy, ERFA, OpenCV, SEP, scikit-image).

use farnav_core::aberration::{annual_velocity_j2000 as core_annual, correction_quaternion};
use farnav_core::attitude::q_method as core_q_method;
use farnav_core::detect::{Cluster, DetectConfig, DetectStats, Detector, ImageView, Pixel};
use farnav_core::lap::LapSolver;
use farnav_core::{Error, Vec3};
use numpy::ndarray::Array2;
use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};

use crate::arrays::{borrow_image, matrix, rows, vec1, vector, ImageArg};
use crate::config::{apply_detect, detect_capacity_from_dict, mode_defaults, pipeline_from_dict, pipeline_to_dict};
use crate::convert::{detect_stats_dict, quat_arg, quat_py};
use crate::errors::{err, IntoPyResult, Kind};

/// Nested dict of the defaults of `mode` ("robust" or "paper").
#[pyfunction]
#[pyo3(signature = (mode="robust"))]
pub fn default_config<'py>(py: Python<'py>, mode: &str) -> PyResult<Bound<'py, PyDict>> {
    pipeline_to_dict(py, &mode_defaults(mode)?)
}

/// The complete, validated config a (partial) nested dict stands for.
#[pyfunction]
#[pyo3(signature = (config=None))]
pub fn resolve_config<'py>(py: Python<'py>, config: Option<&Bound<'py, PyAny>>) -> PyResult<Bound<'py, PyDict>> {
    let c = pipeline_from_dict(config)?;
    c.validate().py()?;
    pipeline_to_dict(py, &c)
}

/// Davenport q-method (eq. 14): q_cam_from_j2000 (4,) minimising sum w |r_cam - A r_j2000|^2.
#[pyfunction]
#[pyo3(signature = (r_cam, r_j2000, weights=None))]
pub fn q_method<'py>(
    py: Python<'py>,
    r_cam: &Bound<'py, PyAny>,
    r_j2000: &Bound<'py, PyAny>,
    weights: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let (a, _) = rows::<3>(r_cam, "r_cam")?;
    let (b, _) = rows::<3>(r_j2000, "r_j2000")?;
    if a.len() != b.len() {
        return Err(err(
            Kind::Input,
            format!("r_cam has {} rows and r_j2000 {}: they must pair up", a.len(), b.len()),
            Some("r_j2000"),
        ));
    }
    let w = match weights.filter(|w| !w.is_none()) {
        Some(w) => {
            let w = vec1(w, "weights")?;
            if w.len() != a.len() {
                return Err(err(
                    Kind::Input,
                    format!("weights has {} entries for {} vector pairs", w.len(), a.len()),
                    Some("weights"),
                ));
            }
            Some(w)
        }
        None => None,
    };
    let va: Vec<Vec3> = a.iter().map(|r| Vec3::new(r[0], r[1], r[2])).collect();
    let vb: Vec<Vec3> = b.iter().map(|r| Vec3::new(r[0], r[1], r[2])).collect();
    let q = core_q_method(&va, &vb, w.as_deref()).map_err(Error::Attitude).py()?;
    Ok(quat_py(py, &q))
}

/// Minimum-cost rectangular assignment like `scipy.optimize.linear_sum_assignment`; `inf` entries
/// are forbidden pairs, never assigned. Returns (row_ind, col_ind), int64, sorted by row.
#[pyfunction]
pub fn solve_assignment<'py>(py: Python<'py>, cost: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyTuple>> {
    let (c, rows_n, cols_n) = matrix(cost, "cost")?;
    let mut row_ind: Vec<i64> = Vec::new();
    let mut col_ind: Vec<i64> = Vec::new();
    if rows_n > 0 && cols_n > 0 {
        let mut solver = LapSolver::new(rows_n, cols_n);
        let mut r2c = vec![None; rows_n];
        py.detach(|| solver.solve(&c, rows_n, cols_n, &mut r2c)).map_err(Error::Assignment).py()?;
        for (r, col) in r2c.iter().enumerate() {
            if let Some(col) = col {
                row_ind.push(r as i64);
                col_ind.push(*col as i64);
            }
        }
    }
    PyTuple::new(py, [PyArray1::from_vec(py, row_ind), PyArray1::from_vec(py, col_ind)])
}

/// Earth's velocity about the Sun in J2000 from eq. 19, m/s (3,); TT seconds since J2000.0.
#[pyfunction]
pub fn annual_velocity_j2000(py: Python<'_>, t_j2000_s: f64) -> Bound<'_, PyArray1<f64>> {
    let v = core_annual(t_j2000_s);
    PyArray1::from_slice(py, &[v.x, v.y, v.z])
}

/// Aberration correction quaternion of eq. 20-24 (4,) for a camera attitude and an observer
/// velocity (J2000, m/s).
#[pyfunction]
pub fn aberration_correction<'py>(
    py: Python<'py>,
    q_cam_from_j2000: &Bound<'py, PyAny>,
    v_j2000_mps: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let q = quat_arg(q_cam_from_j2000, "q_cam_from_j2000")?;
    let v = vector::<3>(v_j2000_mps, "v_j2000_mps")?;
    if !v.iter().all(|x| x.is_finite()) {
        return Err(err(Kind::Input, format!("v_j2000_mps must be finite, got {v:?}"), Some("v_j2000_mps")));
    }
    Ok(quat_py(py, &correction_quaternion(&q, &Vec3::new(v[0], v[1], v[2]))))
}

fn clusters_dict<'py>(py: Python<'py>, cl: &[Cluster]) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let col = |f: fn(&Cluster) -> f64| -> Bound<'py, PyArray1<f64>> { PyArray1::from_vec(py, cl.iter().map(f).collect()) };
    d.set_item("x", col(|c| c.x))?;
    d.set_item("y", col(|c| c.y))?;
    d.set_item("weighted_size", col(|c| c.weighted_size))?;
    d.set_item("n_pixels", PyArray1::from_vec(py, cl.iter().map(|c| c.n_pixels).collect()))?;
    d.set_item("peak", col(|c| c.peak))?;
    d.set_item("mxx", col(|c| c.mxx))?;
    d.set_item("myy", col(|c| c.myy))?;
    d.set_item("mxy", col(|c| c.mxy))?;
    let bbox: Vec<i64> = cl.iter().flat_map(|c| c.bbox.iter().map(|v| *v as i64)).collect();
    let bbox = Array2::from_shape_vec((cl.len(), 4), bbox)
        .map_err(|e| err(Kind::Core, format!("internal shape error: {e}"), None))?;
    d.set_item("bbox", PyArray2::from_owned_array(py, bbox))?;
    d.set_item("background", col(|c| c.background))?;
    d.set_item("flags", PyArray1::from_vec(py, cl.iter().map(|c| c.flags).collect()))?;
    Ok(d)
}

/// What a cached [`Detector`] was built for: `detect` reuses it only for the same key.
#[derive(PartialEq)]
struct DetectorKey {
    config: DetectConfig,
    width: usize,
    height: usize,
    saturation: u64,
    capacity: farnav_core::detect::DetectCapacity,
}

/// Detectors kept between calls of `detect`.
const DETECTOR_CACHE_SIZE: usize = 4;

/// The detectors `detect` built last, most recent first, kept so that repeated calls on frames of
/// one shape and config skip the construction (buffers and a 256 KiB histogram zeroed per call
/// otherwise). A few entries, so that alternating configs (fixed and auto thresholds) do not evict
/// each other. The GIL is released during detection, so concurrent callers are possible: the lock
/// is only tried, and a caller that finds it held builds its own detector.
static DETECTOR_CACHE: std::sync::Mutex<Vec<(DetectorKey, Detector)>> = std::sync::Mutex::new(Vec::new());

fn run_detect<T: Pixel>(
    py: Python<'_>,
    image: ImageView<'_, T>,
    config: DetectConfig,
    saturation: f64,
    capacity: farnav_core::detect::DetectCapacity,
) -> PyResult<(Vec<Cluster>, DetectStats)> {
    let (w, h) = (image.width(), image.height());
    py.detach(|| -> Result<(Vec<Cluster>, DetectStats), Error> {
        let mut out = Vec::with_capacity(capacity.max_clusters);
        let key = DetectorKey { config, width: w, height: h, saturation: saturation.to_bits(), capacity };
        let mut guard = match DETECTOR_CACHE.try_lock() {
            Ok(g) => Some(g),
            // A detector is out of the cache while in use, so a poisoned lock holds no partial state.
            Err(std::sync::TryLockError::Poisoned(p)) => Some(p.into_inner()),
            Err(std::sync::TryLockError::WouldBlock) => None,
        };
        let Some(cache) = guard.as_deref_mut() else {
            let mut det = Detector::new(key.config, w, h, saturation, capacity)?;
            let stats = det.detect(&image, &mut out).map_err(Error::Image)?;
            return Ok((out, stats));
        };
        // Taken out while in use: a panic during detection leaves no half-updated detector behind.
        let mut det = match cache.iter().position(|(k, _)| *k == key) {
            Some(i) => cache.remove(i).1,
            None => Detector::new(key.config.clone(), w, h, saturation, capacity)?,
        };
        let result = det.detect(&image, &mut out);
        cache.truncate(DETECTOR_CACHE_SIZE - 1);
        cache.insert(0, (key, det));
        let stats = result.map_err(Error::Image)?;
        Ok((out, stats))
    })
    .py()
}

/// Hysteresis cluster detection of one image (eq. 1-2): (clusters dict of arrays, stats dict).
#[pyfunction]
#[pyo3(signature = (image, saturation, detect_config=None, capacities=None))]
pub fn detect<'py>(
    py: Python<'py>,
    image: &Bound<'py, PyAny>,
    saturation: f64,
    detect_config: Option<&Bound<'py, PyAny>>,
    capacities: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyTuple>> {
    // Same defaults as default_config("robust")["detect"].
    let mut config = farnav_core::PipelineConfig::robust().detect;
    if let Some(d) = detect_config.filter(|d| !d.is_none()) {
        let d = d.cast::<PyDict>().map_err(|_| {
            err(Kind::Config, "detect_config must be a dict of detection keys", Some("detect"))
        })?;
        apply_detect(d, "detect", &mut config)?;
    }
    let capacity = detect_capacity_from_dict(capacities)?;
    let img = borrow_image(image)?;
    let (cl, stats) = match &img {
        ImageArg::U8(b) => run_detect(py, b.view()?, config, saturation, capacity)?,
        ImageArg::U16(b) => run_detect(py, b.view()?, config, saturation, capacity)?,
        ImageArg::F32(b) => run_detect(py, b.view()?, config, saturation, capacity)?,
    };
    PyTuple::new(py, [clusters_dict(py, &cl)?.into_any(), detect_stats_dict(py, &stats)?.into_any()])
}
