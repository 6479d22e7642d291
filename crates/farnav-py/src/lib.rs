//! Python bindings of farnav-core, module `farnav._core`.
//!
//! Thin newtypes over the core's types, one error mapping into `farnav.errors`, images taken as
//! borrowed read-only numpy views, and the GIL released while the core works on an image. Users
//! import `farnav`; the front wraps these.

#![forbid(unsafe_code)]

use pyo3::prelude::*;

mod arrays;
mod camera;
mod config;
mod convert;
mod errors;
mod nav;
mod pipeline;
mod render;
mod sparse_mount;
mod stages;

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<camera::PyCameraModel>()?;
    m.add_class::<camera::PyStarCatalog>()?;
    m.add_class::<pipeline::PyFrameProcessor>()?;
    m.add_class::<pipeline::PyFrameResult>()?;
    m.add_class::<sparse_mount::PySparseMountFilter>()?;
    m.add_function(wrap_pyfunction!(stages::default_config, m)?)?;
    m.add_function(wrap_pyfunction!(stages::resolve_config, m)?)?;
    m.add_function(wrap_pyfunction!(pipeline::default_capacities, m)?)?;
    m.add_function(wrap_pyfunction!(stages::q_method, m)?)?;
    m.add_function(wrap_pyfunction!(stages::solve_assignment, m)?)?;
    m.add_function(wrap_pyfunction!(stages::annual_velocity_j2000, m)?)?;
    m.add_function(wrap_pyfunction!(stages::aberration_correction, m)?)?;
    m.add_function(wrap_pyfunction!(stages::detect, m)?)?;
    nav::register(m)?;
    render::register(m)?;
    Ok(())
}
