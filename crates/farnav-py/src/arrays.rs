//! numpy in and out: images as borrowed read-only views (no copy), small numeric arrays converted
//! to fixed-size vectors, results copied into fresh numpy arrays.

use farnav_core::detect::{ImageView, Pixel};
use numpy::ndarray::Array2;
use numpy::prelude::*;
use numpy::{dtype, Element, PyArray1, PyArray2, PyArrayDescr, PyArrayDyn, PyReadonlyArrayDyn, PyUntypedArray};
use pyo3::prelude::*;

use crate::errors::{err, Kind};

/// Longest chain of `.base` views followed to find the buffer a strided image view lives in.
const MAX_BASE_DEPTH: usize = 8;

/// A read-only borrow of the memory an image lives in, with the image's place in it.
pub struct BorrowedImage<'py, T: Element> {
    array: PyReadonlyArrayDyn<'py, T>,
    offset: usize,
    width: usize,
    height: usize,
    stride: usize,
}

impl<T: Element + Pixel> BorrowedImage<'_, T> {
    /// The core's view of the image (rows `stride` pixels apart in the borrowed buffer).
    pub fn view(&self) -> PyResult<ImageView<'_, T>> {
        let data = self.array.as_slice().map_err(|_| misaligned())?;
        let data = data.get(self.offset..).ok_or_else(misaligned)?;
        ImageView::new(data, self.width, self.height, self.stride)
            .map_err(|e| err(Kind::Frame, format!("image: {e}"), Some("image")))
    }
}

fn misaligned() -> PyErr {
    err(
        Kind::Frame,
        "image memory is misaligned for its dtype: use image.copy()",
        Some("image"),
    )
}

/// An image of one of the pixel types the core reads.
pub enum ImageArg<'py> {
    /// 8-bit.
    U8(BorrowedImage<'py, u8>),
    /// 16-bit.
    U16(BorrowedImage<'py, u16>),
    /// 32-bit float.
    F32(BorrowedImage<'py, f32>),
}

/// Borrow a 2-D `uint8`/`uint16`/`float32` image with unit stride along rows, without copying.
///
/// A C-contiguous array is used directly. A view into a larger array (rows further apart than the
/// width, e.g. `big[10:500, 20:700]`) is read through the C-contiguous buffer it views, with the
/// row pitch of that buffer. Anything else is refused with a message saying how to fix it.
pub fn borrow_image<'py>(obj: &Bound<'py, PyAny>) -> PyResult<ImageArg<'py>> {
    let py = obj.py();
    let arr = obj.cast::<PyUntypedArray>().map_err(|_| {
        let tname = obj.get_type().name().map(|n| n.to_string()).unwrap_or_else(|_| "?".into());
        err(
            Kind::Frame,
            format!("image must be a 2-D numpy array, got {tname}: use np.asarray(image)"),
            Some("image"),
        )
    })?;
    if arr.ndim() != 2 {
        let hint = if arr.ndim() == 3 {
            ": convert a colour image to one channel first, e.g. np.ascontiguousarray(image[..., 0])"
        } else {
            ""
        };
        return Err(err(
            Kind::Frame,
            format!("image must be 2-D (rows, columns), got shape {:?}{hint}", arr.shape()),
            Some("image"),
        ));
    }
    let dt = arr.dtype();
    if dt.is_equiv_to(&dtype::<u8>(py)) {
        Ok(ImageArg::U8(borrow_typed::<u8>(arr)?))
    } else if dt.is_equiv_to(&dtype::<u16>(py)) {
        Ok(ImageArg::U16(borrow_typed::<u16>(arr)?))
    } else if dt.is_equiv_to(&dtype::<f32>(py)) {
        Ok(ImageArg::F32(borrow_typed::<f32>(arr)?))
    } else {
        Err(err(Kind::Frame, dtype_message(&dt), Some("image")))
    }
}

fn dtype_message(dt: &Bound<'_, PyArrayDescr>) -> String {
    let name = dt.str().map(|s| s.to_string()).unwrap_or_else(|_| "?".into());
    let fix = match (dt.kind(), dt.itemsize()) {
        (b'u', 1) => "np.uint8",
        (b'u', 2) | (b'i', 1) | (b'i', 2) | (b'b', _) => "np.uint16",
        _ => "np.float32",
    };
    format!("image must be uint8, uint16 or float32 in native byte order, got {name}: use image.astype({fix})")
}

fn not_contiguous(shape: &[usize], strides: &[isize]) -> PyErr {
    err(
        Kind::Frame,
        format!(
            "image is not C-contiguous (shape {shape:?}, strides {strides:?} bytes): use np.ascontiguousarray(image)"
        ),
        Some("image"),
    )
}

fn borrow_typed<'py, T: Element>(arr: &Bound<'py, PyUntypedArray>) -> PyResult<BorrowedImage<'py, T>> {
    let shape = arr.shape().to_vec();
    let strides = arr.strides().to_vec();
    let (height, width) = (shape[0], shape[1]);
    if width == 0 || height == 0 {
        return Err(err(Kind::Frame, format!("image is empty, shape {shape:?}"), Some("image")));
    }
    let typed = arr.cast::<PyArrayDyn<T>>().map_err(|_| not_contiguous(&shape, &strides))?;
    let item = std::mem::size_of::<T>();
    if arr.is_c_contiguous() {
        let array = typed.try_readonly().map_err(|e| borrow_error(&e.to_string()))?;
        return Ok(BorrowedImage { array, offset: 0, width, height, stride: width });
    }
    // Unit stride along a row and a whole number of pixels between rows: a window of a buffer.
    let row_bytes = strides[0];
    let unit_cols = width == 1 || strides[1] == item as isize;
    if !unit_cols || row_bytes <= 0 || row_bytes as usize % item != 0 || (row_bytes as usize) < width * item {
        return Err(not_contiguous(&shape, &strides));
    }
    let stride = row_bytes as usize / item;
    let start = typed.data() as usize;
    let span_bytes = ((height - 1) * stride + width) * item;
    let mut base = typed.getattr("base")?;
    for _ in 0..MAX_BASE_DEPTH {
        let Ok(b) = base.cast::<PyArrayDyn<T>>() else { break };
        if b.is_c_contiguous() {
            let b_start = b.data() as usize;
            let b_bytes = b.len() * item;
            let inside = start >= b_start && start + span_bytes <= b_start + b_bytes;
            if inside && (start - b_start) % item == 0 {
                let array = b.try_readonly().map_err(|e| borrow_error(&e.to_string()))?;
                return Ok(BorrowedImage { array, offset: (start - b_start) / item, width, height, stride });
            }
            break;
        }
        let next = b.getattr("base")?;
        base = next;
    }
    Err(not_contiguous(&shape, &strides))
}

fn borrow_error(reason: &str) -> PyErr {
    err(Kind::Frame, format!("image cannot be borrowed read-only ({reason})"), Some("image"))
}

/// `numpy.asarray(obj, dtype=float64)`, refused with an `InputError` naming `name`.
pub fn f64_array<'py>(obj: &Bound<'py, PyAny>, name: &str) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
    f64_array_as(obj, name, Kind::Input)
}

fn f64_array_as<'py>(obj: &Bound<'py, PyAny>, name: &str, kind: Kind) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
    let py = obj.py();
    let np = py.import("numpy")?;
    let kwargs = pyo3::types::PyDict::new(py);
    kwargs.set_item("dtype", np.getattr("float64")?)?;
    let a = np
        .getattr("asarray")?
        .call((obj,), Some(&kwargs))
        .map_err(|e| err(kind, format!("{name} must be an array of numbers ({e})"), Some(name)))?;
    a.cast_into::<PyArrayDyn<f64>>().map_err(|_| err(kind, format!("{name} must be an array of numbers"), Some(name)))
}

/// Rows of an `(n, N)` array (or a single `(N,)` row); the flag says whether it was 1-D.
pub fn rows<const N: usize>(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<(Vec<[f64; N]>, bool)> {
    let a = f64_array(obj, name)?;
    let ro = a.readonly();
    let v = ro.as_array();
    let shape = v.shape().to_vec();
    match shape.as_slice() {
        [n] if *n == N => {
            let mut row = [0.0; N];
            for (k, x) in v.iter().enumerate() {
                row[k] = *x;
            }
            Ok((vec![row], true))
        }
        [_, n] if *n == N => {
            let mut out = Vec::with_capacity(shape[0]);
            for r in v.rows() {
                let mut row = [0.0; N];
                for (k, x) in r.iter().enumerate() {
                    row[k] = *x;
                }
                out.push(row);
            }
            Ok((out, false))
        }
        _ => Err(err(
            Kind::Input,
            format!("{name} must have shape (n, {N}) or ({N},), got {shape:?}"),
            Some(name),
        )),
    }
}

/// A vector of exactly `N` numbers (any sequence or array), refused with an `InputError`.
pub fn vector<const N: usize>(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<[f64; N]> {
    vector_as::<N>(obj, name, Kind::Input)
}

/// A vector of exactly `N` numbers, refused with an error of class `kind` naming `name`.
pub fn vector_as<const N: usize>(obj: &Bound<'_, PyAny>, name: &str, kind: Kind) -> PyResult<[f64; N]> {
    let a = f64_array_as(obj, name, kind)?;
    let ro = a.readonly();
    let v = ro.as_array();
    if v.len() != N || v.ndim() != 1 {
        return Err(err(
            kind,
            format!("{name} must have shape ({N},), got {:?}", v.shape()),
            Some(name),
        ));
    }
    let mut out = [0.0; N];
    for (k, x) in v.iter().enumerate() {
        out[k] = *x;
    }
    Ok(out)
}

/// [`vector`] without the `numpy.asarray` round trip for the common argument, a 1-D float64
/// array of length `N` (its values as they are); anything else goes through [`vector`], with
/// its conversions and messages.
pub fn vector_fast<const N: usize>(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<[f64; N]> {
    if let Ok(a) = obj.cast::<PyArray1<f64>>() {
        if let Ok(ro) = a.try_readonly() {
            let v = ro.as_array();
            if v.len() == N {
                let mut out = [0.0; N];
                for (o, x) in out.iter_mut().zip(v.iter()) {
                    *o = *x;
                }
                return Ok(out);
            }
        }
    }
    vector::<N>(obj, name)
}

/// A 1-D array of numbers.
pub fn vec1(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Vec<f64>> {
    let a = f64_array(obj, name)?;
    let ro = a.readonly();
    let v = ro.as_array();
    if v.ndim() != 1 {
        return Err(err(Kind::Input, format!("{name} must be 1-D, got shape {:?}", v.shape()), Some(name)));
    }
    Ok(v.iter().copied().collect())
}

/// A 2-D array of numbers, row-major, with its shape.
pub fn matrix(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<(Vec<f64>, usize, usize)> {
    let a = f64_array(obj, name)?;
    let ro = a.readonly();
    let v = ro.as_array();
    if v.ndim() != 2 {
        return Err(err(Kind::Input, format!("{name} must be 2-D, got shape {:?}", v.shape()), Some(name)));
    }
    let (r, c) = (v.shape()[0], v.shape()[1]);
    Ok((v.iter().copied().collect(), r, c))
}

/// `(n, N)` array from rows, or `(N,)` when `single`.
pub fn rows_to_py<'py, const N: usize>(py: Python<'py>, rows: &[[f64; N]], single: bool) -> PyResult<Bound<'py, PyAny>> {
    if single {
        if let Some(r) = rows.first() {
            return Ok(PyArray1::from_slice(py, r).into_any());
        }
    }
    let flat: Vec<f64> = rows.iter().flat_map(|r| r.iter().copied()).collect();
    let a = Array2::from_shape_vec((rows.len(), N), flat)
        .map_err(|e| err(Kind::Core, format!("internal shape error: {e}"), None))?;
    Ok(PyArray2::from_owned_array(py, a).into_any())
}
