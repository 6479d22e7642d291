"""Reading and writing single-channel frames: 8/16-bit PNG, 16-bit TIFF, FITS (first 2-D HDU).

Frames come back as C-contiguous 2-D numpy arrays of ``uint8``, ``uint16`` or ``float32``, the
dtypes the core takes without conversion. Rows are image rows (y), columns are image columns (x).
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from .errors import FrameError
from .spec import atomic_write

PNG_SUFFIXES = (".png",)
TIFF_SUFFIXES = (".tif", ".tiff")
FITS_SUFFIXES = (".fits", ".fit", ".fts")


def _as_core_dtype(arr: np.ndarray, path: Path) -> np.ndarray:
    if arr.ndim != 2:
        raise FrameError(f"expected a single-channel 2-D image, got shape {arr.shape}", path=path)
    if arr.dtype in (np.uint8, np.uint16, np.float32):
        return np.ascontiguousarray(arr)
    if arr.dtype.kind in "iu":
        if arr.size and (arr.min() < 0 or arr.max() > 65535):
            raise FrameError(f"integer pixel values outside 0..65535 ({arr.dtype})", path=path)
        return np.ascontiguousarray(arr, dtype=np.uint16)
    if arr.dtype.kind == "f":
        return np.ascontiguousarray(arr, dtype=np.float32)
    if arr.dtype == bool:
        return np.ascontiguousarray(arr, dtype=np.uint8)
    raise FrameError(f"unsupported pixel type {arr.dtype}", path=path)


def read_frame(path: str | os.PathLike) -> np.ndarray:
    """Read one frame as a 2-D ``uint8``/``uint16``/``float32`` array.

    Raises:
        FrameError: the file is missing, unreadable, not single-channel, or of another format.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if not path.is_file():
        raise FrameError("frame file is missing", path=path)
    try:
        if suffix in PNG_SUFFIXES:
            from PIL import Image

            with Image.open(path) as im:
                if im.mode not in ("L", "I;16", "I;16B", "I", "1"):
                    raise FrameError(f"PNG mode {im.mode} is not single-channel", path=path)
                arr = np.asarray(im)
                if im.mode == "I":
                    arr = arr.astype(np.int64)
        elif suffix in TIFF_SUFFIXES:
            import tifffile

            arr = tifffile.imread(path)
        elif suffix in FITS_SUFFIXES:
            from astropy.io import fits

            arr = None
            with fits.open(path, memmap=False) as hdul:
                for hdu in hdul:
                    if hdu.data is not None and hdu.data.ndim == 2:
                        arr = np.asarray(hdu.data)
                        break
            if arr is None:
                raise FrameError("FITS file has no 2-D image HDU", path=path)
            arr = arr.astype(arr.dtype.newbyteorder("="), copy=False)
        else:
            raise FrameError(f"unknown frame format '{suffix}' (PNG, TIFF or FITS)", path=path)
    except FrameError:
        raise
    except Exception as exc:  # decoders raise many types; the path is what the user needs
        raise FrameError(f"cannot decode image: {exc}", path=path) from None
    return _as_core_dtype(arr, path)


def write_frame(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write a 2-D ``uint8``/``uint16`` (PNG, TIFF, FITS) or ``float32`` (TIFF, FITS) frame atomically."""
    path = Path(path)
    suffix = path.suffix.lower()
    img = np.ascontiguousarray(image)
    if img.ndim != 2:
        raise FrameError(f"expected a 2-D image, got shape {img.shape}", path=path)
    if suffix in PNG_SUFFIXES:
        from PIL import Image

        if img.dtype == np.uint8:
            im = Image.fromarray(img, mode="L")
        elif img.dtype == np.uint16:
            im = Image.fromarray(img)
        else:
            raise FrameError(f"PNG frames must be uint8 or uint16, not {img.dtype}", path=path)
        with atomic_write(path, "wb") as fh:
            im.save(fh, format="PNG", compress_level=1)
    elif suffix in TIFF_SUFFIXES:
        import tifffile

        buf = io.BytesIO()
        tifffile.imwrite(buf, img)
        with atomic_write(path, "wb") as fh:
            fh.write(buf.getvalue())
    elif suffix in FITS_SUFFIXES:
        from astropy.io import fits

        buf = io.BytesIO()
        fits.PrimaryHDU(img).writeto(buf)
        with atomic_write(path, "wb") as fh:
            fh.write(buf.getvalue())
    else:
        raise FrameError(f"unknown frame format '{suffix}' (PNG, TIFF or FITS)", path=path)
