"""EXR and PNG output for shadow images.

EXR files hold named float32 channels (``visibility``, ``shadow``, ...) of one (H, W) image, ZIP
compressed, scanline, with string attributes such as ``"warpshadow:light"`` in the header. NaN is a
valid EXR value and is kept: pixels where a camera ray hit nothing (no receiver) are NaN.

OpenEXR is optional (``pip install warpshadow[exr]``) and imported inside the functions that use it.
PNG previews need nothing beyond the standard library (``zlib``, ``struct``) and numpy.
"""

from __future__ import annotations

import errno
import os
import pathlib
import struct
import zlib
from collections.abc import Mapping

import numpy as np

__all__ = ["NAN_RGB", "read_exr", "read_png", "write_exr", "write_png", "write_visibility"]

NAN_RGB = (40, 48, 72)
"""8-bit RGB colour of NaN pixels in PNG previews: a dark blue-grey, never a grey level."""

# Header entries OpenEXR writes itself; a custom attribute may not take one of these names.
_RESERVED_HEADER_KEYS = frozenset(
    {
        "channels",
        "compression",
        "dataWindow",
        "displayWindow",
        "lineOrder",
        "pixelAspectRatio",
        "screenWindowCenter",
        "screenWindowWidth",
        "type",
    }
)

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _import_openexr():
    try:
        import OpenEXR
    except ImportError as exc:
        raise ImportError(
            "EXR files need the OpenEXR package: pip install warpshadow[exr]"
        ) from exc
    return OpenEXR


def _as_channel(name, array) -> np.ndarray:
    """One channel as a C-contiguous float32 (H, W) array; ValueError if it cannot be one."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"channel names must be non-empty strings, got {name!r}")
    array = np.asarray(array)
    if array.ndim != 2:
        raise ValueError(f"channel {name!r} must be 2D (H, W), got shape {array.shape}")
    if array.size == 0:
        raise ValueError(f"channel {name!r} is empty, shape {array.shape}")
    if not (np.issubdtype(array.dtype, np.number) or array.dtype == np.bool_) or np.iscomplexobj(
        array
    ):
        raise ValueError(f"channel {name!r} must hold real numbers, got dtype {array.dtype}")
    return np.ascontiguousarray(array, dtype=np.float32)


def _check_attributes(attributes: Mapping[str, str] | None) -> dict[str, str]:
    attributes = dict(attributes or {})
    for key, value in attributes.items():
        if not isinstance(key, str) or not key:
            raise ValueError(f"attribute names must be non-empty strings, got {key!r}")
        if key in _RESERVED_HEADER_KEYS:
            raise ValueError(f"attribute name {key!r} is a standard EXR header entry")
        if not isinstance(value, str):
            raise ValueError(f"attribute {key!r} must be a str, got {type(value).__name__}")
    return attributes


def write_exr(
    path: str | os.PathLike,
    channels: Mapping[str, np.ndarray],
    *,
    attributes: Mapping[str, str] | None = None,
) -> pathlib.Path:
    """Write named channels of one image to a ZIP-compressed scanline EXR file.

    Args:
        path: Output file; missing parent directories are created, an existing file is replaced.
        channels: Channel name -> (H, W) array of real numbers, all the same shape. Each is stored
            as float32 (float64 is rounded to nearest). NaN and inf are kept as they are; NaN marks
            pixels with no receiver. Names are stored as given, so "R", "G", "B" stay separate.
        attributes: Extra header entries, name -> str value, e.g. ``{"warpshadow:light": path}``.
            Names of standard header entries ("compression", "channels", ...) are refused.

    Returns:
        The path written, as a ``pathlib.Path``.

    Raises:
        ValueError: No channels, a channel that is not a non-empty 2D numeric array, channels of
            different shapes, or a bad attribute.
        ImportError: OpenEXR is not installed.
    """
    if not channels:
        raise ValueError("write_exr needs at least one channel")
    arrays = {name: _as_channel(name, array) for name, array in channels.items()}
    shapes = {name: a.shape for name, a in arrays.items()}
    if len(set(shapes.values())) != 1:
        raise ValueError(f"channels must all have the same (H, W) shape, got {shapes}")
    attributes = _check_attributes(attributes)
    OpenEXR = _import_openexr()

    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage, **attributes}
    with OpenEXR.File(header, arrays) as f:
        f.write(str(path))
    return path


def read_exr(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Read every channel and the string-valued header entries of an EXR file.

    Args:
        path: An EXR file, e.g. one written by `write_exr`.

    Returns:
        ``(channels, attributes)``: channels maps each stored channel name to an (H, W) float32
        array (half and uint channels are converted; nothing is merged into RGB); attributes
        holds every header entry whose value is a str: all custom string attributes of
        `write_exr`, plus any standard string entries a file carries (e.g. "name", "view").

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ImportError: OpenEXR is not installed.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(errno.ENOENT, "no EXR file", str(path))
    OpenEXR = _import_openexr()
    # Copy everything inside the block: OpenEXR empties the header dict when the file closes.
    with OpenEXR.File(str(path), separate_channels=True) as f:
        attributes = {key: value for key, value in f.header().items() if isinstance(value, str)}
        channels = {
            name: np.array(channel.pixels, dtype=np.float32, order="C")
            for name, channel in f.channels().items()
        }
    return channels, attributes


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    crc = zlib.crc32(kind + data) & 0xFFFFFFFF
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)


def _to_uint8(image: np.ndarray, vmin: float, vmax: float) -> np.ndarray:
    """Linear map of [vmin, vmax] to [0, 255], clipped, rounded half up; NaN maps to 0."""
    scaled = np.clip((image - vmin) / (vmax - vmin), 0.0, 1.0) * 255.0
    return np.floor(np.nan_to_num(scaled, nan=0.0) + 0.5).astype(np.uint8)


def write_png(
    path: str | os.PathLike, image: np.ndarray, *, vmin: float = 0.0, vmax: float = 1.0
) -> pathlib.Path:
    """Write an 8-bit preview PNG using only zlib and struct.

    Values are mapped linearly from [vmin, vmax] to [0, 255], clipped (so +-inf give 255 and 0),
    and rounded half up: with the defaults 0 -> 0, 0.5 -> 128 (127.5 rounds up), 1 and above -> 255.

    A 2D image without NaN is written as 8-bit grayscale. A 2D image with NaN is written as 8-bit
    RGB, its values as grey levels and NaN pixels in `NAN_RGB` (a dark blue-grey, distinct from
    every grey). An (H, W, 3) image is written as 8-bit RGB; a pixel with NaN in any channel is
    `NAN_RGB`.

    Args:
        path: Output file; missing parent directories are created.
        image: (H, W) or (H, W, 3) array of real numbers, any float or int dtype.
        vmin: Value drawn as 0.
        vmax: Value drawn as 255; must be greater than ``vmin``.

    Returns:
        The path written, as a ``pathlib.Path``.

    Raises:
        ValueError: Bad shape, an empty image, or ``vmin``/``vmax`` not finite with vmin < vmax.
    """
    image = np.asarray(image, dtype=np.float64)
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)) or image.size == 0:
        raise ValueError(f"image must be a non-empty (H, W) or (H, W, 3) array, got {image.shape}")
    if not (np.isfinite(vmin) and np.isfinite(vmax) and vmin < vmax):
        raise ValueError(f"need finite vmin < vmax, got vmin={vmin}, vmax={vmax}")
    nan = np.isnan(image) if image.ndim == 2 else np.isnan(image).any(axis=2)
    pixels = _to_uint8(image, vmin, vmax)
    if image.ndim == 2 and nan.any():
        pixels = np.repeat(pixels[:, :, None], 3, axis=2)
    if pixels.ndim == 3:
        pixels[nan] = NAN_RGB

    height, width = pixels.shape[:2]
    color_type = 0 if pixels.ndim == 2 else 2
    rows = pixels.reshape(height, -1)
    raw = np.hstack([np.zeros((height, 1), np.uint8), rows]).tobytes()  # filter type 0 per row
    ihdr = struct.pack(">IIBBBBB", width, height, 8, color_type, 0, 0, 0)
    data = (
        _PNG_SIGNATURE
        + _png_chunk(b"IHDR", ihdr)
        + _png_chunk(b"IDAT", zlib.compress(raw, 6))
        + _png_chunk(b"IEND", b"")
    )
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def read_png(path: str | os.PathLike) -> np.ndarray:
    """Decode a PNG of the kind `write_png` makes (for tests and quick looks).

    Only 8-bit grayscale or RGB, non-interlaced, with filter type 0 on every row is supported;
    chunk CRCs are checked.

    Args:
        path: A PNG file.

    Returns:
        (H, W) uint8 for grayscale, (H, W, 3) uint8 for RGB.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: Not a PNG, a bad CRC, or a PNG feature outside the subset above.
    """
    data = pathlib.Path(path).read_bytes()
    if not data.startswith(_PNG_SIGNATURE):
        raise ValueError(f"{path}: not a PNG file")
    pos, header, idat = len(_PNG_SIGNATURE), None, []
    while pos + 12 <= len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length : pos + 12 + length])
        if zlib.crc32(kind + body) & 0xFFFFFFFF != crc:
            raise ValueError(f"{path}: bad CRC in {kind!r} chunk")
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
        pos += 12 + length
    if header is None:
        raise ValueError(f"{path}: no IHDR chunk")
    width, height, depth, color_type, _, _, interlace = header
    if depth != 8 or color_type not in (0, 2) or interlace != 0:
        raise ValueError(f"{path}: only 8-bit gray/RGB non-interlaced PNGs are supported")
    channels = 1 if color_type == 0 else 3
    raw = np.frombuffer(zlib.decompress(b"".join(idat)), np.uint8)
    rows = raw.reshape(height, 1 + width * channels)
    if np.any(rows[:, 0] != 0):
        raise ValueError(f"{path}: only filter type 0 rows are supported")
    pixels = rows[:, 1:].reshape((height, width) if channels == 1 else (height, width, 3))
    return pixels.copy()


def write_visibility(
    out_dir: str | os.PathLike,
    stem: str,
    visibility_image: np.ndarray,
    *,
    attributes: Mapping[str, str] | None = None,
) -> tuple[pathlib.Path, pathlib.Path]:
    """Write a visibility image as ``<stem>.exr`` (channel "visibility") and ``<stem>.png``.

    Args:
        out_dir: Folder for both files; created if missing.
        stem: File name without suffix, e.g. ``"afsm_sun"``; no path separators.
        visibility_image: (H, W) float array, fraction of the light visible in [0, 1] per pixel,
            NaN where there is no receiver. The preview maps 0 -> black, 1 -> white and NaN ->
            `NAN_RGB`.
        attributes: Extra EXR header strings, as in `write_exr`.

    Returns:
        ``(exr_path, png_path)``.

    Raises:
        ValueError: A bad stem or image (see `write_exr`).
        ImportError: OpenEXR is not installed.
    """
    if not stem or pathlib.Path(stem).name != stem or stem in (".", ".."):
        raise ValueError(f"stem must be a plain file name, got {stem!r}")
    out_dir = pathlib.Path(out_dir)
    exr_path = write_exr(
        out_dir / f"{stem}.exr", {"visibility": visibility_image}, attributes=attributes
    )
    png_path = write_png(out_dir / f"{stem}.png", visibility_image, vmin=0.0, vmax=1.0)
    return exr_path, png_path
