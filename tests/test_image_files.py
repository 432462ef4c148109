"""Image headers and end markers read without decoding (segprep.datasets.image_files)."""

from __future__ import annotations

import io

import cv2
import numpy as np
import pytest
from PIL import Image

from segprep.datasets.image_files import TAIL_BYTES, jpeg_size, png_size, truncation
from segprep.errors import InputError


def _image(h=37, w=53):
    rng = np.random.default_rng(0)
    return rng.integers(0, 255, (h, w, 3), dtype=np.uint8)


def _pil_bytes(fmt: str, **kw) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(_image()).save(buf, fmt, **kw)
    return buf.getvalue()


@pytest.mark.parametrize("variant", ["opencv", "progressive", "exif", "icc+restart", "trailing nulls",
                                     "trailing nulls beyond TAIL_BYTES"])
def test_jpeg_size_reads_the_frame_header(tmp_path, variant):
    if variant == "opencv":
        data = cv2.imencode(".jpg", _image())[1].tobytes()
    elif variant == "progressive":
        data = _pil_bytes("JPEG", progressive=True)
    elif variant == "exif":
        exif = Image.Exif()
        exif[0x0112] = 6  # orientation: the stored pixels, not the rotated view, are what calib describes
        data = _pil_bytes("JPEG", exif=exif.tobytes())
    elif variant == "icc+restart":
        data = _pil_bytes("JPEG", icc_profile=b"\0" * 3000, restart_marker_blocks=1)
    elif variant == "trailing nulls":
        data = cv2.imencode(".jpg", _image())[1].tobytes() + b"\0" * 1000  # padded to a block size
    else:
        data = cv2.imencode(".jpg", _image())[1].tobytes() + b"\0" * (2 * TAIL_BYTES + 5)
    path = tmp_path / "x.jpg"
    path.write_bytes(data)
    assert jpeg_size(path) == (37, 53)
    assert truncation(data[:8], data) is None  # what masks checks on the bytes it decodes: the same verdict
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    assert decoded.shape[:2] == (37, 53)


def test_png_size(tmp_path):
    path = tmp_path / "x.png"
    path.write_bytes(_pil_bytes("PNG"))
    assert png_size(path) == (37, 53)


@pytest.mark.parametrize("fmt", ["JPEG", "PNG"])
def test_a_cut_file_is_truncated(tmp_path, fmt):
    data = _pil_bytes(fmt)
    path = tmp_path / "x.img"
    size = jpeg_size if fmt == "JPEG" else png_size
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=f"truncated {fmt}") as e:
        size(path)
    assert e.value.path == str(path)
    assert truncation(data[:8], data[-64:]) is None
    assert truncation(data[:8], data[: len(data) // 2][-64:]).startswith(f"truncated {fmt}")


@pytest.mark.parametrize("content, problem", [
    (b"", "not a JPEG image"),
    (b"\xff\xd8", "truncated JPEG (cut before its frame header)"),
    (b"\xff\xd8\xff\xe0\x00\x10JFIF\x00\x01\x01\x00\x00\x01\x00\x01\x00\x00\xff",
     "truncated JPEG (cut before its frame header)"),
    (b"\xff\xd8\xff\xd9\x00\x00", "not a JPEG image (no frame header"),
    (b"GIF89a" + b"\0" * 100, "not a JPEG image"),
    (b"\xff\xd8\xff\xc0\x00\x11", "truncated JPEG (frame header cut short)"),
])
def test_not_a_jpeg(tmp_path, content, problem):
    path = tmp_path / "x.jpg"
    path.write_bytes(content)
    with pytest.raises(InputError, match=problem.replace("(", r"\(").replace(")", r"\)")):
        jpeg_size(path)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="image missing"):
        jpeg_size(tmp_path / "none.jpg")
    with pytest.raises(InputError, match="image missing"):
        png_size(tmp_path / "none.png")


def test_a_directory_in_place_of_an_image(tmp_path):
    """A directory where an image should be is told as such (before: "cannot read image (Is a directory)")."""
    for name, size in (("x.jpg", jpeg_size), ("x.png", png_size)):
        (tmp_path / name).mkdir()
        with pytest.raises(InputError) as e:
            size(tmp_path / name)
        assert (e.value.path, e.value.problem) == (str(tmp_path / name), "is a directory, not a file")
