//! Core values to and from Python objects, shared by the pipeline and the stage functions:
//! quaternion arguments and (4,) arrays (scalar last), and the stage statistics as dicts.

use farnav_core::detect::DetectStats;
use farnav_core::starid::StarIdStats;
use farnav_core::track::TrackStats;
use farnav_core::{quat_from_xyzw, quat_to_xyzw, Quat};
use numpy::PyArray1;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::arrays::vector_fast;
use crate::errors::{err, Kind};

/// A unit quaternion from an (x, y, z, w) array argument named `name`.
pub fn quat_arg(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Quat> {
    let q = vector_fast::<4>(obj, name)?;
    quat_from_xyzw(q).ok_or_else(|| {
        let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
        let (lo, hi) = (farnav_core::QUAT_NORM_MIN, farnav_core::QUAT_NORM_MAX);
        let msg = format!("{name} must be a finite quaternion (x, y, z, w) of norm in ({lo}, {hi}), got {q:?} (norm {n})");
        err(Kind::Input, msg, Some(name))
    })
}

/// (4,) numpy array of a quaternion, scalar last.
pub fn quat_py<'py>(py: Python<'py>, q: &Quat) -> Bound<'py, PyArray1<f64>> {
    PyArray1::from_slice(py, &quat_to_xyzw(q))
}

/// Dict of the detector statistics.
pub fn detect_stats_dict<'py>(py: Python<'py>, s: &DetectStats) -> PyResult<Bound<'py, PyDict>> {
    let DetectStats { background, noise, i1, i2, zero_fraction, cluster_overflow, run_overflow, n_found } = s;
    let d = PyDict::new(py);
    d.set_item("background", *background)?;
    d.set_item("noise", *noise)?;
    d.set_item("i1", *i1)?;
    d.set_item("i2", *i2)?;
    d.set_item("zero_fraction", *zero_fraction)?;
    d.set_item("cluster_overflow", *cluster_overflow)?;
    d.set_item("run_overflow", *run_overflow)?;
    d.set_item("n_found", *n_found)?;
    Ok(d)
}

/// Dict of the star identification statistics.
pub fn starid_stats_dict<'py>(py: Python<'py>, s: &StarIdStats) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("n_predicted", s.n_predicted)?;
    d.set_item("n_matched", s.n_matched)?;
    d.set_item("consensus_used", s.consensus_used)?;
    d.set_item("offset_px", (s.offset_px[0], s.offset_px[1]))?;
    d.set_item("overflow", s.overflow)?;
    Ok(d)
}

/// Dict of the tracking statistics.
pub fn track_stats_dict<'py>(py: Python<'py>, t: &TrackStats) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("n_linked", t.n_linked)?;
    d.set_item("n_hot", t.n_hot)?;
    d.set_item("overflow", t.overflow)?;
    d.set_item("hot_overflow", t.hot_overflow)?;
    Ok(d)
}
