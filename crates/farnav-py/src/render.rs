//! Bindings of farnav-sim, the simulator's fast renderer: `sim_draw_stamps` and `sim_read_out`.
//!
//! Used by `farnav.simulate.fast`; argument errors are `ValueError`s (the simulator builds the
//! arguments itself, so they mean a bug, not bad user input).

use farnav_sim::{CosmicRays, Readout, Source};
use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyReadwriteArray2};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

fn value_err(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

fn slice1<'a>(a: &'a PyReadonlyArray1<'_, f64>, what: &str) -> PyResult<&'a [f64]> {
    a.as_slice().map_err(|_| value_err(format!("{what} must be a contiguous float64 array")))
}

/// Add pixel-integrated PSF stamps of moving point sources into `image` (float64, rows x cols,
/// C-contiguous) in place; returns each stamp's peak, DN. `offsets` (m, 2): defocus samples, px.
#[pyfunction]
#[pyo3(signature = (image, x_start, y_start, x_end, y_end, total_dn, sigma_px, offsets,
                    defocus_radius_px=0.0, max_blur_steps=64))]
#[allow(clippy::too_many_arguments)]
pub fn sim_draw_stamps<'py>(
    py: Python<'py>,
    mut image: PyReadwriteArray2<'py, f64>,
    x_start: PyReadonlyArray1<'py, f64>,
    y_start: PyReadonlyArray1<'py, f64>,
    x_end: PyReadonlyArray1<'py, f64>,
    y_end: PyReadonlyArray1<'py, f64>,
    total_dn: PyReadonlyArray1<'py, f64>,
    sigma_px: f64,
    offsets: PyReadonlyArray2<'py, f64>,
    defocus_radius_px: f64,
    max_blur_steps: usize,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let (xs, ys) = (slice1(&x_start, "x_start")?, slice1(&y_start, "y_start")?);
    let (xe, ye) = (slice1(&x_end, "x_end")?, slice1(&y_end, "y_end")?);
    let flux = slice1(&total_dn, "total_dn")?;
    let n = xs.len();
    if [ys.len(), xe.len(), ye.len(), flux.len()].iter().any(|&m| m != n) {
        return Err(value_err("source arrays differ in length"));
    }
    let sources: Vec<Source> = (0..n)
        .map(|i| Source { x_start: xs[i], y_start: ys[i], x_end: xe[i], y_end: ye[i], total_dn: flux[i] })
        .collect();
    let off = offsets.as_array();
    if off.ncols() != 2 {
        return Err(value_err("offsets must have shape (m, 2)"));
    }
    let off: Vec<(f64, f64)> = off.rows().into_iter().map(|r| (r[0], r[1])).collect();
    let shape = image.as_array().shape().to_vec();
    let (h, w) = (shape[0], shape[1]);
    let img = image
        .as_slice_mut()
        .map_err(|_| value_err("image must be a C-contiguous float64 array"))?;
    let peaks = py
        .detach(|| farnav_sim::draw_stamps(img, w, h, &sources, sigma_px, &off, defocus_radius_px, max_blur_steps))
        .map_err(value_err)?;
    Ok(PyArray1::from_vec(py, peaks))
}

/// Read out an expected signal image (float64, rows x cols, DN) into a uint16 frame.
#[pyfunction]
#[pyo3(signature = (signal_dn, gain_dn_per_e, read_noise_dn, bias_dn, sky_dn, dark_dn,
                    saturation, cosmic_rays_per_frame, cosmic_ray_dn, cosmic_ray_max_len_px,
                    hot_x, hot_y, hot_dn, seed, vignetting=None, static_bg=None))]
#[allow(clippy::too_many_arguments)]
pub fn sim_read_out<'py>(
    py: Python<'py>,
    signal_dn: PyReadonlyArray2<'py, f64>,
    gain_dn_per_e: f64,
    read_noise_dn: f64,
    bias_dn: f64,
    sky_dn: f64,
    dark_dn: f64,
    saturation: f64,
    cosmic_rays_per_frame: f64,
    cosmic_ray_dn: f64,
    cosmic_ray_max_len_px: f64,
    hot_x: PyReadonlyArray1<'py, i64>,
    hot_y: PyReadonlyArray1<'py, i64>,
    hot_dn: PyReadonlyArray1<'py, f64>,
    seed: u64,
    vignetting: Option<PyReadonlyArray2<'py, f64>>,
    static_bg: Option<PyReadonlyArray2<'py, f64>>,
) -> PyResult<Bound<'py, PyArray2<u16>>> {
    let shape = signal_dn.as_array().shape().to_vec();
    let (h, w) = (shape[0], shape[1]);
    let sig = signal_dn
        .as_slice()
        .map_err(|_| value_err("signal_dn must be a C-contiguous float64 array"))?;
    let contiguous = |a: &Option<PyReadonlyArray2<'py, f64>>, what: &str| -> PyResult<Option<Vec<f64>>> {
        a.as_ref()
            .map(|m| m.as_slice().map(|s| s.to_vec()).map_err(|_| value_err(format!("{what} must be C-contiguous"))))
            .transpose()
    };
    let vig = contiguous(&vignetting, "vignetting")?;
    let stat = contiguous(&static_bg, "static_bg")?;
    let (hx, hy) = (hot_x.as_array(), hot_y.as_array());
    let hv = hot_dn.as_array();
    if hx.len() != hy.len() || hx.len() != hv.len() {
        return Err(value_err("hot pixel arrays differ in length"));
    }
    let hot: Vec<(usize, usize, f64)> = (0..hx.len())
        .filter(|&i| hx[i] >= 0 && hy[i] >= 0)
        .map(|i| (hx[i] as usize, hy[i] as usize, hv[i]))
        .collect();
    let p = Readout {
        gain_dn_per_e,
        read_noise_dn,
        bias_dn,
        sky_dn,
        dark_dn,
        saturation,
        cosmic: CosmicRays { per_frame: cosmic_rays_per_frame, dn: cosmic_ray_dn, max_len_px: cosmic_ray_max_len_px },
    };
    let frame = py
        .detach(|| farnav_sim::read_out(sig, w, h, &p, vig.as_deref(), stat.as_deref(), &hot, seed))
        .map_err(value_err)?;
    let arr = Array2::from_shape_vec((h, w), frame).map_err(value_err)?;
    Ok(arr.into_pyarray(py))
}

/// Add this module's functions to `farnav._core`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(sim_draw_stamps, m)?)?;
    m.add_function(wrap_pyfunction!(sim_read_out, m)?)?;
    Ok(())
}
