//! `NavFilter`: a thin newtype over farnav-nav's filter, with its configuration as a dict of the
//! Rust field names and a `run` over whole arrays (the GIL released while it works).
//!
//! Errors map onto `farnav.errors` through `errors.rs`, by the same rule as the core's:
//! configuration values to `ConfigError`, per-call input to `InputError`, capacities to
//! `CapacityError`.

use crate::errors::{err, Kind};
use farnav_nav::{roe, ChaserGeometry, Error, Estimate, NavConfig, NavFilter, Vec3};
use numpy::ndarray::{Array1, Array2};
use numpy::{IntoPyArray, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

/// The single mapping of a navigation error to Python.
fn to_py(e: Error) -> PyErr {
    let msg = e.to_string();
    match e {
        Error::Config { field, .. } => err(Kind::Config, msg, Some(field)),
        Error::Input { field, .. } => err(Kind::Input, msg, Some(field)),
        Error::Capacity { .. } => err(Kind::Capacity, msg, None),
    }
}

fn config_field_error(key: &str, reason: &str) -> PyErr {
    err(Kind::Config, format!("config field '{key}': {reason}"), Some(key))
}

fn config_to_dict<'py>(py: Python<'py>, c: &NavConfig) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("semi_major_axis_m", c.semi_major_axis_m)?;
    d.set_item("sigma_los_arcsec", c.sigma_los_arcsec)?;
    d.set_item("gate_chi2", c.gate_chi2)?;
    d.set_item("process_noise_m2_s", c.process_noise_m2_s.to_vec())?;
    d.set_item("scale_noise_per_s", c.scale_noise_per_s)?;
    d.set_item("batch_until_accepted", c.batch_until_accepted)?;
    d.set_item("maneuver_error_frac", c.maneuver_error_frac)?;
    d.set_item("maneuver_error_floor_mps", c.maneuver_error_floor_mps)?;
    d.set_item("update_iterations", c.update_iterations)?;
    d.set_item("max_consecutive_rejections", c.max_consecutive_rejections)?;
    d.set_item("rejection_inflation", c.rejection_inflation)?;
    d.set_item("lockout_rejections", c.lockout_rejections)?;
    d.set_item("iod_capacity", c.iod_capacity)?;
    d.set_item("iod_max_maneuvers", c.iod_max_maneuvers)?;
    d.set_item("iod_min_span_s", c.iod_min_span_s)?;
    d.set_item("iod_min_measurements", c.iod_min_measurements)?;
    d.set_item("iod_interval_s", c.iod_interval_s)?;
    d.set_item("iod_prior_interval_s", c.iod_prior_interval_s)?;
    d.set_item("iod_max_rel_sigma_range", c.iod_max_rel_sigma_range)?;
    d.set_item("iod_max_chi2_dof", c.iod_max_chi2_dof)?;
    d.set_item("iod_covariance_inflation", c.iod_covariance_inflation)?;
    d.set_item("iod_max_iterations", c.iod_max_iterations)?;
    d.set_item("iod_outlier_sigma", c.iod_outlier_sigma)?;
    Ok(d)
}

fn config_from_dict(obj: Option<&Bound<'_, PyDict>>) -> PyResult<NavConfig> {
    let mut c = NavConfig::default();
    let Some(d) = obj else { return Ok(c) };
    for (k, v) in d.iter() {
        let key: String = k.extract().map_err(|_| config_field_error("?", "keys must be strings"))?;
        let f = || -> PyResult<f64> {
            v.extract::<f64>().map_err(|_| config_field_error(&key, "must be a number"))
        };
        let u = || -> PyResult<usize> {
            v.extract::<usize>().map_err(|_| config_field_error(&key, "must be a non-negative integer"))
        };
        match key.as_str() {
            "semi_major_axis_m" => c.semi_major_axis_m = f()?,
            "sigma_los_arcsec" => c.sigma_los_arcsec = f()?,
            "gate_chi2" => c.gate_chi2 = f()?,
            "process_noise_m2_s" => {
                let q: Vec<f64> = v.extract().map_err(|_| config_field_error(&key, "must be 6 numbers"))?;
                c.process_noise_m2_s = q.try_into().map_err(|_| config_field_error(&key, "must be 6 numbers"))?;
            }
            "scale_noise_per_s" => c.scale_noise_per_s = f()?,
            "batch_until_accepted" => {
                c.batch_until_accepted = v.extract::<bool>().map_err(|_| config_field_error(&key, "must be true or false"))?
            }
            "maneuver_error_frac" => c.maneuver_error_frac = f()?,
            "maneuver_error_floor_mps" => c.maneuver_error_floor_mps = f()?,
            "update_iterations" => c.update_iterations = u()?,
            "max_consecutive_rejections" => c.max_consecutive_rejections = u()?,
            "rejection_inflation" => c.rejection_inflation = f()?,
            "lockout_rejections" => c.lockout_rejections = u()?,
            "iod_capacity" => c.iod_capacity = u()?,
            "iod_max_maneuvers" => c.iod_max_maneuvers = u()?,
            "iod_min_span_s" => c.iod_min_span_s = f()?,
            "iod_min_measurements" => c.iod_min_measurements = u()?,
            "iod_interval_s" => c.iod_interval_s = f()?,
            "iod_prior_interval_s" => c.iod_prior_interval_s = f()?,
            "iod_max_rel_sigma_range" => c.iod_max_rel_sigma_range = f()?,
            "iod_max_chi2_dof" => c.iod_max_chi2_dof = f()?,
            "iod_covariance_inflation" => c.iod_covariance_inflation = f()?,
            "iod_max_iterations" => c.iod_max_iterations = u()?,
            "iod_outlier_sigma" => c.iod_outlier_sigma = f()?,
            _ => return Err(config_field_error(&key, "unknown field")),
        }
    }
    c.validate().map_err(to_py)?;
    Ok(c)
}

/// The navigation filter's defaults as a dict (the Rust field names).
#[pyfunction]
pub fn default_nav_config(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    config_to_dict(py, &NavConfig::default())
}

fn v3(a: &[f64], what: &'static str) -> PyResult<Vec3> {
    if a.len() != 3 {
        return Err(err(Kind::Input, format!("{what} must have 3 elements"), Some(what)));
    }
    Ok(Vec3::new(a[0], a[1], a[2]))
}

/// Angles-only relative navigation filter (farnav-nav): ROE state, J2, maneuvers, gated EKF,
/// batch start-up.
#[pyclass(name = "NavFilter", module = "farnav._core")]
pub struct PyNavFilter(NavFilter);

fn geometry(r: &Vec3, v: &Vec3, a: f64) -> PyResult<ChaserGeometry> {
    ChaserGeometry::new(r, v, a).map_err(to_py)
}

#[pymethods]
impl PyNavFilter {
    #[new]
    #[pyo3(signature = (config=None))]
    fn new(config: Option<&Bound<'_, PyDict>>) -> PyResult<Self> {
        NavFilter::new(config_from_dict(config)?).map(PyNavFilter).map_err(to_py)
    }

    /// The configuration in use, as a dict.
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        config_to_dict(py, self.0.config())
    }

    /// Start from an a-priori relative state (RTN, m and m/s, 1-sigma per axis) at time
    /// `t_j2000_s`, the chaser then at `r_j2000`, `v_j2000`.
    #[allow(clippy::too_many_arguments)]
    fn set_prior(&mut self, t_j2000_s: f64, r_j2000: Vec<f64>, v_j2000: Vec<f64>, r_rtn: Vec<f64>,
                 v_rtn: Vec<f64>, sigma_r: Vec<f64>, sigma_v: Vec<f64>) -> PyResult<()> {
        let a = self.0.config().semi_major_axis_m;
        let g = geometry(&v3(&r_j2000, "r_j2000")?, &v3(&v_j2000, "v_j2000")?, a)?;
        self.0
            .set_prior(t_j2000_s, &g, &v3(&r_rtn, "r_rtn")?, &v3(&v_rtn, "v_rtn")?,
                       &v3(&sigma_r, "sigma_r")?, &v3(&sigma_v, "sigma_v")?)
            .map_err(to_py)
    }

    /// Run the filter over rows (times `t_j2000_s` (n,), chaser `r_j2000`, `v_j2000` (n, 3),
    /// lines of sight `los_j2000` (n, 3) with NaN rows where there is none) with the maneuvers
    /// (times (m,), chaser states (m, 3) at those times, `dv_rtn` (m, 3)) applied in time order
    /// before any row at or after them. Returns a dict of arrays, one entry per row.
    #[allow(clippy::too_many_arguments)]
    fn run<'py>(&mut self, py: Python<'py>, t_j2000_s: PyReadonlyArray1<'py, f64>,
                r_j2000: PyReadonlyArray2<'py, f64>, v_j2000: PyReadonlyArray2<'py, f64>,
                los_j2000: PyReadonlyArray2<'py, f64>, man_t_j2000_s: PyReadonlyArray1<'py, f64>,
                man_r_j2000: PyReadonlyArray2<'py, f64>, man_v_j2000: PyReadonlyArray2<'py, f64>,
                man_dv_rtn: PyReadonlyArray2<'py, f64>) -> PyResult<Bound<'py, PyDict>> {
        let t = t_j2000_s.as_array();
        let (r, v, los) = (r_j2000.as_array(), v_j2000.as_array(), los_j2000.as_array());
        let (mt, mr, mv, mdv) = (man_t_j2000_s.as_array(), man_r_j2000.as_array(),
                                 man_v_j2000.as_array(), man_dv_rtn.as_array());
        let n = t.len();
        let m = mt.len();
        for (arr, rows, name) in [(&r, n, "r_j2000"), (&v, n, "v_j2000"), (&los, n, "los_j2000"),
                                  (&mr, m, "man_r_j2000"), (&mv, m, "man_v_j2000"), (&mdv, m, "man_dv_rtn")] {
            if arr.shape() != [rows, 3] {
                return Err(err(Kind::Input, format!("{name} must have shape ({rows}, 3), got {:?}",
                                                          arr.shape()), Some(name)));
            }
        }
        let a = self.0.config().semi_major_axis_m;
        let filter = &mut self.0;
        let out = py.detach(|| -> Result<Vec<Estimate>, Error> {
            let mut out = Vec::with_capacity(n);
            let mut k_man = 0;
            let row3 = |arr: &numpy::ndarray::ArrayView2<f64>, k: usize| Vec3::new(arr[[k, 0]], arr[[k, 1]], arr[[k, 2]]);
            for k in 0..n {
                while k_man < m && mt[k_man] <= t[k] {
                    let g = ChaserGeometry::new(&row3(&mr, k_man), &row3(&mv, k_man), a)?;
                    filter.maneuver(mt[k_man], &g, &row3(&mdv, k_man))?;
                    k_man += 1;
                }
                let g = ChaserGeometry::new(&row3(&r, k), &row3(&v, k), a)?;
                let l = row3(&los, k);
                let l = if l.iter().all(|x| x.is_finite()) { Some(l) } else { None };
                out.push(filter.update(t[k], &g, l.as_ref())?);
            }
            Ok(out)
        }).map_err(to_py)?;
        let d = PyDict::new(py);
        let status: Vec<&str> = out.iter().map(|e| e.status.as_str()).collect();
        d.set_item("status", PyList::new(py, status)?)?;
        let used: Array1<bool> = out.iter().map(|e| e.measurement_used).collect();
        d.set_item("measurement_used", used.into_pyarray(py))?;
        let has: Array1<bool> = out.iter().map(|e| e.has_estimate).collect();
        d.set_item("has_estimate", has.into_pyarray(py))?;
        let three = |f: &dyn Fn(&Estimate) -> [f64; 3]| {
            Array2::from_shape_fn((n, 3), |(i, j)| f(&out[i])[j])
        };
        d.set_item("r_rtn", three(&|e| e.r_rtn).into_pyarray(py))?;
        d.set_item("v_rtn", three(&|e| e.v_rtn).into_pyarray(py))?;
        d.set_item("sigma_r_rtn", three(&|e| e.sigma_r_rtn).into_pyarray(py))?;
        d.set_item("roe", Array2::from_shape_fn((n, 6), |(i, j)| out[i].roe[j]).into_pyarray(py))?;
        d.set_item("sigma_roe", Array2::from_shape_fn((n, 6), |(i, j)| out[i].sigma_roe[j]).into_pyarray(py))?;
        let one = |f: &dyn Fn(&Estimate) -> f64| -> Array1<f64> { out.iter().map(f).collect() };
        d.set_item("range_m", one(&|e| e.range_m).into_pyarray(py))?;
        d.set_item("sigma_range_m", one(&|e| e.sigma_range_m).into_pyarray(py))?;
        d.set_item("nis", one(&|e| e.nis).into_pyarray(py))?;
        Ok(d)
    }
}

/// ROE (m) to the Cartesian RTN relative state (m, m/s) for a chaser at `r_j2000`, `v_j2000`
/// with mean semi-major axis `a_m`: the filter's measurement map, for tests and tools.
#[pyfunction]
pub fn roe_to_rtn(roe_m: Vec<f64>, r_j2000: Vec<f64>, v_j2000: Vec<f64>, a_m: f64)
    -> PyResult<(Vec<f64>, Vec<f64>)> {
    if roe_m.len() != 6 {
        return Err(err(Kind::Input, "roe_m must have 6 elements", Some("roe_m")));
    }
    let g = geometry(&v3(&r_j2000, "r_j2000")?, &v3(&v_j2000, "v_j2000")?, a_m)?;
    let (p, q) = roe::roe_to_rtn(&farnav_nav::Vec6::from_column_slice(&roe_m), &g);
    Ok((p.iter().copied().collect(), q.iter().copied().collect()))
}

/// Inverse of [`roe_to_rtn`].
#[pyfunction]
pub fn rtn_to_roe(r_rtn: Vec<f64>, v_rtn: Vec<f64>, r_j2000: Vec<f64>, v_j2000: Vec<f64>, a_m: f64)
    -> PyResult<Vec<f64>> {
    let g = geometry(&v3(&r_j2000, "r_j2000")?, &v3(&v_j2000, "v_j2000")?, a_m)?;
    roe::rtn_to_roe(&v3(&r_rtn, "r_rtn")?, &v3(&v_rtn, "v_rtn")?, &g)
        .map(|x| x.iter().copied().collect())
        .ok_or_else(|| err(Kind::Input, "singular map", Some("r_rtn")))
}

/// The J2 secular state transition matrix of the ROE (6 x 6, row-major lists).
#[pyfunction]
pub fn roe_stm_j2(a_m: f64, inclination_rad: f64, dt_s: f64) -> Vec<Vec<f64>> {
    let m = roe::stm_j2(a_m, inclination_rad, dt_s);
    (0..6).map(|i| (0..6).map(|j| m[(i, j)]).collect()).collect()
}

/// The numerical ROE state transition (6 x 6, row-major lists) from the chaser state `r0`, `v0`
/// to `r1`, `v1` (J2000, m, m/s) `dt_s` later, for the mean semi-major axis `a_m`: the
/// filter's propagation (linearised relative dynamics in the J2 field).
#[pyfunction]
#[allow(clippy::too_many_arguments)]
pub fn roe_stm_numerical(r0_j2000: Vec<f64>, v0_j2000: Vec<f64>, r1_j2000: Vec<f64>, v1_j2000: Vec<f64>,
                         a_m: f64, dt_s: f64) -> PyResult<Vec<Vec<f64>>> {
    let g0 = geometry(&v3(&r0_j2000, "r0_j2000")?, &v3(&v0_j2000, "v0_j2000")?, a_m)?;
    let g1 = geometry(&v3(&r1_j2000, "r1_j2000")?, &v3(&v1_j2000, "v1_j2000")?, a_m)?;
    let m = roe::stm_numerical(&g0, &g1, dt_s)
        .ok_or_else(|| err(Kind::Input, "singular map", Some("r1_j2000")))?;
    Ok((0..6).map(|i| (0..6).map(|j| m[(i, j)]).collect()).collect())
}

/// The Gauss impulse matrix `B` (6 x 3): ROE change (m) per chaser impulse (m/s, RTN).
#[pyfunction]
pub fn roe_impulse_matrix(u_rad: f64, n_rad_s: f64) -> Vec<Vec<f64>> {
    let m = roe::impulse_matrix(u_rad, n_rad_s);
    (0..6).map(|i| (0..3).map(|j| m[(i, j)]).collect()).collect()
}

/// Register the navigation classes and functions on the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyNavFilter>()?;
    m.add_function(wrap_pyfunction!(default_nav_config, m)?)?;
    m.add_function(wrap_pyfunction!(roe_to_rtn, m)?)?;
    m.add_function(wrap_pyfunction!(rtn_to_roe, m)?)?;
    m.add_function(wrap_pyfunction!(roe_stm_j2, m)?)?;
    m.add_function(wrap_pyfunction!(roe_impulse_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(roe_stm_numerical, m)?)?;
    Ok(())
}
