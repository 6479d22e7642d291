//! Bindings of farnav-sim, the simulator's fast renderer: `sim_draw_stamps`, `sim_read_out` and
//! `SimCanvas`.
//!
//! Used by the simulator's fast path; argument errors are `farnav.errors.InputError`s through
//! `errors.rs`, like every other binding's.

use farnav_sim::{CosmicRays, Readout, Source};
use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyReadwriteArray2};
use pyo3::prelude::*;

use crate::errors::{err, Kind};

fn value_err(e: impl std::fmt::Display) -> PyErr {
    err(Kind::Input, e.to_string(), None)
}

fn slice1<'a>(a: &'a PyReadonlyArray1<'_, f64>, what: &str) -> PyResult<&'a [f64]> {
    a.as_slice().map_err(|_| value_err(format!("{what} must be a contiguous float64 array")))
}

fn sources_from(
    x_start: &PyReadonlyArray1<'_, f64>,
    y_start: &PyReadonlyArray1<'_, f64>,
    x_end: &PyReadonlyArray1<'_, f64>,
    y_end: &PyReadonlyArray1<'_, f64>,
    total_dn: &PyReadonlyArray1<'_, f64>,
) -> PyResult<Vec<Source>> {
    let (xs, ys) = (slice1(x_start, "x_start")?, slice1(y_start, "y_start")?);
    let (xe, ye) = (slice1(x_end, "x_end")?, slice1(y_end, "y_end")?);
    let flux = slice1(total_dn, "total_dn")?;
    let n = xs.len();
    if [ys.len(), xe.len(), ye.len(), flux.len()].iter().any(|&m| m != n) {
        return Err(value_err("source arrays differ in length"));
    }
    Ok((0..n)
        .map(|i| Source { x_start: xs[i], y_start: ys[i], x_end: xe[i], y_end: ye[i], total_dn: flux[i] })
        .collect())
}

fn offsets_from(offsets: &PyReadonlyArray2<'_, f64>) -> PyResult<Vec<(f64, f64)>> {
    let off = offsets.as_array();
    if off.ncols() != 2 {
        return Err(value_err("offsets must have shape (m, 2)"));
    }
    Ok(off.rows().into_iter().map(|r| (r[0], r[1])).collect())
}

/// The per-frame arguments of a readout, as both `sim_read_out` and `SimCanvas.read_out` take
/// them.
struct ReadoutArgs {
    p: Readout,
    vignetting: Option<Vec<f64>>,
    static_bg: Option<Vec<f64>>,
    hot: Vec<(usize, usize, f64)>,
}

#[allow(clippy::too_many_arguments)]
fn readout_args(
    gain_dn_per_e: f64,
    read_noise_dn: f64,
    bias_dn: f64,
    sky_dn: f64,
    dark_dn: f64,
    saturation: f64,
    cosmic_rays_per_frame: f64,
    cosmic_ray_dn: f64,
    cosmic_ray_max_len_px: f64,
    hot_x: &PyReadonlyArray1<'_, i64>,
    hot_y: &PyReadonlyArray1<'_, i64>,
    hot_dn: &PyReadonlyArray1<'_, f64>,
    vignetting: &Option<PyReadonlyArray2<'_, f64>>,
    static_bg: &Option<PyReadonlyArray2<'_, f64>>,
) -> PyResult<ReadoutArgs> {
    let contiguous = |a: &Option<PyReadonlyArray2<'_, f64>>, what: &str| -> PyResult<Option<Vec<f64>>> {
        a.as_ref()
            .map(|m| m.as_slice().map(|s| s.to_vec()).map_err(|_| value_err(format!("{what} must be C-contiguous"))))
            .transpose()
    };
    let (hx, hy) = (hot_x.as_array(), hot_y.as_array());
    let hv = hot_dn.as_array();
    if hx.len() != hy.len() || hx.len() != hv.len() {
        return Err(value_err("hot pixel arrays differ in length"));
    }
    let hot = (0..hx.len())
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
    Ok(ReadoutArgs { p, vignetting: contiguous(vignetting, "vignetting")?, static_bg: contiguous(static_bg, "static_bg")?, hot })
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
    let sources = sources_from(&x_start, &y_start, &x_end, &y_end, &total_dn)?;
    let off = offsets_from(&offsets)?;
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
    let a = readout_args(
        gain_dn_per_e, read_noise_dn, bias_dn, sky_dn, dark_dn, saturation, cosmic_rays_per_frame, cosmic_ray_dn,
        cosmic_ray_max_len_px, &hot_x, &hot_y, &hot_dn, &vignetting, &static_bg,
    )?;
    let frame = py
        .detach(|| farnav_sim::read_out(sig, w, h, &a.p, a.vignetting.as_deref(), a.static_bg.as_deref(), &a.hot, seed))
        .map_err(value_err)?;
    let arr = Array2::from_shape_vec((h, w), frame).map_err(value_err)?;
    Ok(arr.into_pyarray(py))
}

/// A frame's expected signal kept between frames (`farnav_sim::Canvas`): stamps are drawn into
/// it and `read_out` turns it into the 16-bit frame and clears it; the same frames as
/// `sim_draw_stamps` into a zeroed image and `sim_read_out` of it, for less memory traffic.
#[pyclass(name = "SimCanvas", module = "farnav._core")]
pub struct PySimCanvas {
    inner: farnav_sim::Canvas,
}

#[pymethods]
impl PySimCanvas {
    /// An empty canvas of `width` x `height` pixels.
    #[new]
    fn new(width: usize, height: usize) -> PyResult<Self> {
        if width == 0 || height == 0 || width.checked_mul(height).is_none_or(|n| n > 1 << 28) {
            return Err(value_err(format!("canvas size {width} x {height} is out of range")));
        }
        Ok(PySimCanvas { inner: farnav_sim::Canvas::new(width, height) })
    }

    /// (rows, cols).
    #[getter]
    fn shape(&self) -> (usize, usize) {
        let (w, h) = self.inner.size();
        (h, w)
    }

    /// The expected signal drawn so far (a copy), DN, (rows, cols).
    fn signal<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let (w, h) = self.inner.size();
        let arr = Array2::from_shape_vec((h, w), self.inner.signal().to_vec()).map_err(value_err)?;
        Ok(arr.into_pyarray(py))
    }

    /// Zero what was drawn (`read_out` does it too).
    fn clear(&mut self) {
        self.inner.clear();
    }

    /// `sim_draw_stamps` into the canvas; each stamp's peak, DN.
    #[pyo3(signature = (x_start, y_start, x_end, y_end, total_dn, sigma_px, offsets,
                        defocus_radius_px=0.0, max_blur_steps=64))]
    #[allow(clippy::too_many_arguments)]
    fn draw_stamps<'py>(
        &mut self,
        py: Python<'py>,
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
        let sources = sources_from(&x_start, &y_start, &x_end, &y_end, &total_dn)?;
        let off = offsets_from(&offsets)?;
        let inner = &mut self.inner;
        let peaks = py
            .detach(|| inner.draw_stamps(&sources, sigma_px, &off, defocus_radius_px, max_blur_steps))
            .map_err(value_err)?;
        Ok(PyArray1::from_vec(py, peaks))
    }

    /// Add `patch` (float64, rows x cols, C-contiguous, DN) with its top-left pixel at column
    /// `x0`, row `y0`, clipped at the borders; the blocks it reached are read out.
    fn add_patch<'py>(&mut self, py: Python<'py>, patch: PyReadonlyArray2<'py, f64>, x0: i64, y0: i64) -> PyResult<()> {
        let shape = patch.as_array().shape().to_vec();
        let (ph, pw) = (shape[0], shape[1]);
        let values = patch
            .as_slice()
            .map_err(|_| value_err("patch must be a C-contiguous float64 array (numpy.ascontiguousarray)"))?;
        let inner = &mut self.inner;
        py.detach(|| inner.add_patch(values, pw, ph, x0, y0)).map_err(value_err)
    }

    /// `sim_read_out` of the canvas, which is cleared for the next frame.
    #[pyo3(signature = (gain_dn_per_e, read_noise_dn, bias_dn, sky_dn, dark_dn, saturation,
                        cosmic_rays_per_frame, cosmic_ray_dn, cosmic_ray_max_len_px, hot_x, hot_y,
                        hot_dn, seed, vignetting=None, static_bg=None))]
    #[allow(clippy::too_many_arguments)]
    fn read_out<'py>(
        &mut self,
        py: Python<'py>,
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
        let a = readout_args(
            gain_dn_per_e, read_noise_dn, bias_dn, sky_dn, dark_dn, saturation, cosmic_rays_per_frame, cosmic_ray_dn,
            cosmic_ray_max_len_px, &hot_x, &hot_y, &hot_dn, &vignetting, &static_bg,
        )?;
        let (w, h) = self.inner.size();
        let inner = &mut self.inner;
        let frame = py
            .detach(|| inner.read_out(&a.p, a.vignetting.as_deref(), a.static_bg.as_deref(), &a.hot, seed))
            .map_err(value_err)?;
        let arr = Array2::from_shape_vec((h, w), frame).map_err(value_err)?;
        Ok(arr.into_pyarray(py))
    }
}

/// Add this module's functions to `farnav._core`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PySimCanvas>()?;
    m.add_function(wrap_pyfunction!(sim_draw_stamps, m)?)?;
    m.add_function(wrap_pyfunction!(sim_read_out, m)?)?;
    Ok(())
}
