//! `CameraModel` and `StarCatalog`: thin newtypes over the core's.

use farnav_core::{CameraModel, StarCatalog, Vec2, Vec3};
use numpy::PyArray1;
use pyo3::prelude::*;

use crate::arrays::{rows, rows_to_py, vec1, vector_as};
use crate::errors::{err, IntoPyResult, Kind};

/// Camera model of the sequence format (pinhole + pixel-unit radial/tangential distortion).
#[pyclass(name = "CameraModel", module = "farnav._core", frozen)]
#[derive(Clone)]
pub struct PyCameraModel(pub CameraModel);

#[pymethods]
impl PyCameraModel {
    #[new]
    #[pyo3(signature = (width, height, principal_point, focal_length_mm, pixel_size_um,
                        radial=None, tangential=None, saturation=4095.0))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        width: i64,
        height: i64,
        principal_point: &Bound<'_, PyAny>,
        focal_length_mm: f64,
        pixel_size_um: &Bound<'_, PyAny>,
        radial: Option<&Bound<'_, PyAny>>,
        tangential: Option<&Bound<'_, PyAny>>,
        saturation: f64,
    ) -> PyResult<Self> {
        let principal_point = vector_as::<2>(principal_point, "principal_point", Kind::Config)?;
        let pixel_size_um = vector_as::<2>(pixel_size_um, "pixel_size_um", Kind::Config)?;
        let radial = match radial.filter(|r| !r.is_none()) {
            Some(r) => vector_as::<3>(r, "radial", Kind::Config)?,
            None => [0.0; 3],
        };
        let tangential = match tangential.filter(|t| !t.is_none()) {
            Some(t) => vector_as::<2>(t, "tangential", Kind::Config)?,
            None => [0.0; 2],
        };
        let w = u32::try_from(width)
            .ok()
            .filter(|w| *w > 0)
            .ok_or_else(|| err(Kind::Config, format!("camera width must be a positive integer, got {width}"), Some("width")))?;
        let h = u32::try_from(height).ok().filter(|h| *h > 0).ok_or_else(|| {
            err(Kind::Config, format!("camera height must be a positive integer, got {height}"), Some("height"))
        })?;
        CameraModel::new(w, h, principal_point, focal_length_mm, pixel_size_um, radial, tangential, saturation)
        .map_err(farnav_core::Error::Camera)
        .py()
        .map(PyCameraModel)
    }

    /// The VBS far range camera of the paper's Tab. 1, 12-bit.
    #[staticmethod]
    fn vbs() -> Self {
        PyCameraModel(CameraModel::vbs())
    }

    /// Image columns, pixels.
    #[getter]
    fn width(&self) -> u32 {
        self.0.width
    }
    /// Image rows, pixels.
    #[getter]
    fn height(&self) -> u32 {
        self.0.height
    }
    /// Principal point (cx, cy), pixels.
    #[getter]
    fn principal_point(&self) -> (f64, f64) {
        (self.0.cx, self.0.cy)
    }
    /// Focal length along x, pixels.
    #[getter]
    fn fx(&self) -> f64 {
        self.0.fx
    }
    /// Focal length along y, pixels.
    #[getter]
    fn fy(&self) -> f64 {
        self.0.fy
    }
    /// (k1, k2, k3), pixel units.
    #[getter]
    fn radial(&self) -> (f64, f64, f64) {
        let r = self.0.radial;
        (r[0], r[1], r[2])
    }
    /// (p1, p2), pixel units.
    #[getter]
    fn tangential(&self) -> (f64, f64) {
        let t = self.0.tangential;
        (t[0], t[1])
    }
    /// Pixel value of full scale.
    #[getter]
    fn saturation(&self) -> f64 {
        self.0.saturation
    }

    /// Distorted pixels (n, 2) of camera-frame directions (n, 3); NaN rows where z <= 0.
    fn project<'py>(&self, py: Python<'py>, dirs_cam: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        let (dirs, single) = rows::<3>(dirs_cam, "dirs_cam")?;
        let out: Vec<[f64; 2]> = dirs
            .iter()
            .map(|d| match self.0.project(&Vec3::new(d[0], d[1], d[2])) {
                Some(p) => [p.x, p.y],
                None => [f64::NAN, f64::NAN],
            })
            .collect();
        rows_to_py(py, &out, single)
    }

    /// Unit camera-frame directions (n, 3) of distorted pixels (n, 2).
    fn unproject<'py>(&self, py: Python<'py>, pixels: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        let (px, single) = rows::<2>(pixels, "pixels")?;
        let out: Vec<[f64; 3]> = px
            .iter()
            .map(|p| {
                let d = self.0.unproject(&Vec2::new(p[0], p[1]));
                [d.x, d.y, d.z]
            })
            .collect();
        rows_to_py(py, &out, single)
    }

    /// True where a pixel (n, 2) lies on the image at least `margin_px` inside its outer edges.
    #[pyo3(signature = (pixels, margin_px=0.0))]
    fn in_image<'py>(&self, py: Python<'py>, pixels: &Bound<'py, PyAny>, margin_px: f64) -> PyResult<Bound<'py, PyAny>> {
        let (px, single) = rows::<2>(pixels, "pixels")?;
        let out: Vec<bool> = px.iter().map(|p| self.0.in_image(&Vec2::new(p[0], p[1]), margin_px)).collect();
        if single {
            return Ok(pyo3::types::PyBool::new(py, out.first().copied().unwrap_or(false)).to_owned().into_any());
        }
        Ok(PyArray1::from_vec(py, out).into_any())
    }

    /// Half-angle of a cone around the boresight containing the whole image, radians.
    fn half_diagonal_fov_rad(&self) -> f64 {
        self.0.half_diagonal_fov_rad()
    }

    fn __repr__(&self) -> String {
        let c = &self.0;
        format!(
            "CameraModel({}x{}, principal_point=({}, {}), fx={:.3}, fy={:.3}, radial={:?}, tangential={:?}, saturation={})",
            c.width, c.height, c.cx, c.cy, c.fx, c.fy, c.radial, c.tangential, c.saturation
        )
    }
}

/// Star catalog of unit J2000 directions with a sky index.
#[pyclass(name = "StarCatalog", module = "farnav._core", frozen)]
#[derive(Clone)]
pub struct PyStarCatalog(pub StarCatalog);

#[pymethods]
impl PyStarCatalog {
    #[new]
    fn new(ra_rad: &Bound<'_, PyAny>, dec_rad: &Bound<'_, PyAny>, mag: &Bound<'_, PyAny>, hip: &Bound<'_, PyAny>) -> PyResult<Self> {
        let ra = vec1(ra_rad, "ra_rad")?;
        let dec = vec1(dec_rad, "dec_rad")?;
        let m = vec1(mag, "mag")?;
        let ids_f = vec1(hip, "hip")?;
        let mut ids = Vec::with_capacity(ids_f.len());
        for (i, v) in ids_f.iter().enumerate() {
            if !(v.fract() == 0.0 && *v >= 0.0 && *v <= u32::MAX as f64) {
                return Err(err(
                    Kind::Config,
                    format!("catalog: star {i}: hip must be an integer in [0, 2**32), got {v}"),
                    Some("hip"),
                ));
            }
            ids.push(*v as u32);
        }
        StarCatalog::new(&ra, &dec, &m, &ids).map_err(farnav_core::Error::Catalog).py().map(PyStarCatalog)
    }

    fn __len__(&self) -> usize {
        self.0.len()
    }

    fn __repr__(&self) -> String {
        format!("StarCatalog({} stars)", self.0.len())
    }
}
