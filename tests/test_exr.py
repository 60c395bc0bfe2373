"""EXR round trips (needs OpenEXR) and the dependency-free PNG writer/reader."""

import struct
import sys
import zlib

import numpy as np
import pytest

from warpshadow.io.exr import (
    NAN_RGB,
    read_exr,
    read_png,
    write_exr,
    write_png,
    write_visibility,
)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def openexr():
    return pytest.importorskip("OpenEXR")


def _channels(rng, shape=(5, 7)):
    visibility = rng.random(shape, dtype=np.float32)
    visibility[0, 0] = np.nan
    visibility[-1, 3] = np.nan
    return {
        "visibility": visibility,
        "shadow": 1.0 - visibility,
        "R": rng.random(shape, dtype=np.float32),  # must stay a channel of its own, not merged
        "depth": rng.random(shape) * 10.0,  # float64, stored as float32
    }


# ---------------------------------------------------------------- EXR


def test_exr_round_trip_exact_with_nan(openexr, tmp_path, rng):
    channels = _channels(rng)
    path = write_exr(tmp_path / "a" / "b" / "bake.exr", channels)  # parents created
    assert path.is_file() and path == tmp_path / "a" / "b" / "bake.exr"

    read, _ = read_exr(path)
    assert set(read) == set(channels)
    for name, array in channels.items():
        got = read[name]
        assert got.dtype == np.float32 and got.shape == (5, 7)
        assert np.array_equal(got, array.astype(np.float32), equal_nan=True), name
    assert np.isnan(read["visibility"][0, 0]) and np.isnan(read["visibility"][-1, 3])
    assert np.count_nonzero(np.isnan(read["visibility"])) == 2


def test_exr_attributes_round_trip(openexr, tmp_path, rng):
    attributes = {"warpshadow:light": "/World/Lights/Sun", "warpshadow:method": "afsm"}
    path = write_exr(tmp_path / "x.exr", {"visibility": rng.random((3, 4))}, attributes=attributes)
    _, read = read_exr(path)
    assert all(isinstance(v, str) for v in read.values())
    assert {k: read[k] for k in attributes} == attributes


def test_exr_is_zip_scanline(openexr, tmp_path, rng):
    path = write_exr(tmp_path / "x.exr", {"v": rng.random((2, 3))})
    with openexr.File(str(path)) as f:
        assert f.header()["compression"] == openexr.ZIP_COMPRESSION
        assert f.header()["type"] == openexr.scanlineimage


def test_exr_accepts_non_contiguous_and_int_input(openexr, tmp_path):
    base = np.arange(24, dtype=np.float64).reshape(4, 6)
    channels = {"t": base.T, "i": np.arange(24, dtype=np.int32).reshape(6, 4)}
    read, _ = read_exr(write_exr(tmp_path / "x.exr", channels))
    assert np.array_equal(read["t"], base.T.astype(np.float32))
    assert np.array_equal(read["i"], np.arange(24, dtype=np.float32).reshape(6, 4))


@pytest.mark.parametrize(
    "channels, match",
    [
        ({}, "at least one channel"),
        ({"a": np.zeros((2, 3)), "b": np.zeros((3, 2))}, "same"),
        ({"a": np.zeros((2, 3, 3))}, "2D"),
        ({"a": np.zeros(4)}, "2D"),
        ({"a": np.zeros((0, 3))}, "empty"),
        ({"a": np.array([["x"]])}, "real numbers"),
        ({"": np.zeros((2, 2))}, "non-empty"),
    ],
)
def test_write_exr_rejects_bad_channels(tmp_path, channels, match):
    # Validation comes before OpenEXR is imported, so these run without it too.
    with pytest.raises(ValueError, match=match):
        write_exr(tmp_path / "x.exr", channels)
    assert not (tmp_path / "x.exr").exists()


@pytest.mark.parametrize(
    "attributes, match",
    [({"compression": "none"}, "standard"), ({"k": 3}, "str"), ({"": "v"}, "non-empty")],
)
def test_write_exr_rejects_bad_attributes(tmp_path, attributes, match):
    with pytest.raises(ValueError, match=match):
        write_exr(tmp_path / "x.exr", {"v": np.zeros((2, 2))}, attributes=attributes)


def test_read_exr_missing_file(tmp_path):
    missing = tmp_path / "nope.exr"
    with pytest.raises(FileNotFoundError, match="nope.exr"):
        read_exr(missing)


def test_missing_openexr_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "OpenEXR", None)  # makes `import OpenEXR` fail
    with pytest.raises(ImportError, match=r"pip install warpshadow\[exr\]"):
        write_exr(tmp_path / "x.exr", {"v": np.zeros((2, 2))})


def test_write_visibility(openexr, tmp_path):
    image = np.array([[0.0, 0.25, np.nan], [1.0, 0.5, 0.75]], np.float32)
    exr_path, png_path = write_visibility(
        tmp_path / "out", "afsm_sun", image, attributes={"warpshadow:method": "afsm"}
    )
    assert exr_path == tmp_path / "out" / "afsm_sun.exr"
    assert png_path == tmp_path / "out" / "afsm_sun.png"
    channels, attributes = read_exr(exr_path)
    assert list(channels) == ["visibility"]
    assert np.array_equal(channels["visibility"], image, equal_nan=True)
    assert attributes["warpshadow:method"] == "afsm"
    png = read_png(png_path)
    assert png.shape == (2, 3, 3)  # NaN present -> RGB
    assert tuple(png[0, 2]) == NAN_RGB
    assert tuple(png[1, 1]) == (128, 128, 128)


@pytest.mark.parametrize("stem", ["", "a/b", ".."])
def test_write_visibility_rejects_bad_stem(tmp_path, stem):
    with pytest.raises(ValueError, match="stem"):
        write_visibility(tmp_path, stem, np.zeros((2, 2)))


# ---------------------------------------------------------------- PNG


def test_png_gray_mapping_and_header(tmp_path):
    # Linear [0, 1] -> [0, 255], clipped, rounded half up: 0.5 -> 127.5 -> 128.
    image = np.array([[0.0, 0.5, 1.0, 2.0], [-1.0, 0.25, np.inf, -np.inf]])
    path = write_png(tmp_path / "sub" / "g.png", image)
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    assert data[12:16] == b"IHDR"
    width, height, depth, color_type = struct.unpack(">IIBB", data[16:26])
    assert (width, height, depth, color_type) == (4, 2, 8, 0)  # 8-bit grayscale

    pixels = read_png(path)
    assert pixels.dtype == np.uint8
    expected = np.array([[0, 128, 255, 255], [0, 64, 255, 0]], np.uint8)  # 63.75 -> 64
    assert np.array_equal(pixels, expected)


def test_png_vmin_vmax(tmp_path):
    image = np.array([[2.0, 3.0, 4.0, 5.0]])
    pixels = read_png(write_png(tmp_path / "v.png", image, vmin=2.0, vmax=4.0))
    assert np.array_equal(pixels, [[0, 128, 255, 255]])


def test_png_gray_with_nan_is_rgb(tmp_path):
    image = np.array([[0.0, np.nan], [1.0, 0.5]], np.float32)
    pixels = read_png(write_png(tmp_path / "n.png", image))
    assert pixels.shape == (2, 2, 3)
    assert tuple(pixels[0, 1]) == NAN_RGB
    assert len(set(NAN_RGB)) > 1  # not a grey level, so never confused with a value
    assert np.array_equal(pixels[[0, 1, 1], [0, 0, 1]], [[0, 0, 0], [255, 255, 255], [128] * 3])


def test_png_rgb_input(tmp_path):
    image = np.zeros((2, 3, 3))
    image[0, 0] = (1.0, 0.0, 0.5)
    image[0, 1] = (0.0, 1.0, 0.0)
    image[1, 2] = (0.2, np.nan, 0.2)  # NaN in any channel -> NaN colour
    path = write_png(tmp_path / "c.png", image)
    assert struct.unpack(">B", path.read_bytes()[25:26]) == (2,)  # colour type 2: RGB
    pixels = read_png(path)
    assert pixels.shape == (2, 3, 3) and pixels.dtype == np.uint8
    assert tuple(pixels[0, 0]) == (255, 0, 128)
    assert tuple(pixels[0, 1]) == (0, 255, 0)
    assert tuple(pixels[1, 0]) == (0, 0, 0)
    assert tuple(pixels[1, 2]) == NAN_RGB


def test_png_decodes_with_plain_zlib(tmp_path):
    # Independent of read_png: rows are a filter byte 0 followed by the pixel bytes.
    image = np.array([[0.0, 1.0], [0.5, 0.0]])
    data = write_png(tmp_path / "z.png", image).read_bytes()
    (length,) = struct.unpack(">I", data[33:37])
    assert data[37:41] == b"IDAT"
    raw = zlib.decompress(data[41 : 41 + length])
    assert raw == bytes([0, 0, 255, 0, 128, 0])


@pytest.mark.parametrize(
    "image, kwargs, match",
    [
        (np.zeros((2, 2, 4)), {}, "image"),
        (np.zeros(3), {}, "image"),
        (np.zeros((0, 2)), {}, "image"),
        (np.zeros((2, 2)), {"vmin": 1.0, "vmax": 1.0}, "vmin"),
        (np.zeros((2, 2)), {"vmax": np.nan}, "vmin"),
    ],
)
def test_png_rejects_bad_input(tmp_path, image, kwargs, match):
    with pytest.raises(ValueError, match=match):
        write_png(tmp_path / "bad.png", image, **kwargs)


def test_read_png_rejects_other_files(tmp_path):
    path = tmp_path / "not.png"
    path.write_bytes(b"hello world, not a png")
    with pytest.raises(ValueError, match="not a PNG"):
        read_png(path)
    data = bytearray(write_png(tmp_path / "ok.png", np.zeros((2, 2))).read_bytes())
    data[30] ^= 0xFF  # corrupt the IHDR CRC
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="CRC"):
        read_png(path)
