"""Camera image files: checked without decoding them (size from the header, truncation from the end marker),
and decoded as stored.

Decoders "succeed" on a truncated file (libjpeg pads it with grey), so a download cut short would pass
unnoticed until its pixels are used. calib checks every image this way (a few small reads per file, no
decoding); `read_image` (masks, figures) checks the bytes it decodes with the same `truncation`.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from segprep.errors import InputError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_END = b"IEND\xaeB`\x82"
JPEG_START = b"\xff\xd8"
JPEG_END = b"\xff\xd9"
TAIL_BYTES = 4096  # read from the end of a file for `truncation`, more while it is all padding
PADDING = b"\x00\r\n\t "  # bytes some writers leave after a JPEG's end-of-image marker
EMPTY_IMAGE = "empty image file (0 bytes)"
# JPEG frame headers (SOF0-3, 5-7, 9-11, 13-15) carry the image size; DHT (C4), JPG (C8), DAC (CC) do not
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def truncation(head: bytes, tail: bytes) -> str | None:
    """What is wrong with an image file whose first bytes are `head` and last bytes `tail` if it was cut
    short; None when its end marker is there (or it is neither JPEG nor PNG)."""
    if head[:2] == JPEG_START and not tail.rstrip(PADDING).endswith(JPEG_END):
        return "truncated JPEG (no end-of-image marker)"
    if head[:8] == PNG_SIGNATURE and not tail.endswith(PNG_END):
        return "truncated PNG (no IEND chunk)"
    return None


def png_size(path: Path) -> tuple[int, int]:
    """(H, W) from a PNG's IHDR chunk; refuses a missing, non-PNG, empty or truncated file."""
    with _open(path) as f:
        head = f.read(24)
        if len(head) < 24 or head[:8] != PNG_SIGNATURE or head[12:16] != b"IHDR":
            raise InputError(path, "not a PNG image (no PNG signature / IHDR header)")
        w, h = struct.unpack(">II", head[16:24])
        _check_tail(path, f, head)
    if w == 0 or h == 0:
        raise InputError(path, f"PNG header gives an empty image ({w}x{h})")
    return int(h), int(w)


def jpeg_size(path: Path) -> tuple[int, int]:
    """(H, W) from a JPEG's frame header (walking the marker segments before it); refuses a missing,
    non-JPEG, empty or truncated file."""
    with _open(path) as f:
        head = f.read(2)
        if head != JPEG_START:
            raise InputError(path, "not a JPEG image (no start-of-image marker)")
        while True:
            seg = f.read(4)  # 0xFF, marker, 2-byte length (which counts itself)
            if len(seg) == 4 and seg[0] == 0xFF and seg[1] == 0xFF:  # fill byte before a marker
                f.seek(-3, 1)
                continue
            if len(seg) < 4:
                raise InputError(path, "truncated JPEG (cut before its frame header)")
            if seg[0] != 0xFF or seg[1] in (0xD9, 0xDA):
                raise InputError(path, "not a JPEG image (no frame header before the image data)")
            if seg[1] in _SOF:
                frame = f.read(5)  # precision, height, width
                if len(frame) < 5:
                    raise InputError(path, "truncated JPEG (frame header cut short)")
                h, w = struct.unpack(">HH", frame[1:5])
                break
            f.seek(struct.unpack(">H", seg[2:4])[0] - 2, 1)
        _check_tail(path, f, head)
    if w == 0 or h == 0:
        raise InputError(path, f"JPEG header gives an empty image ({w}x{h})")
    return int(h), int(w)


def _open(path: Path):
    try:
        return open(path, "rb")
    except FileNotFoundError:
        raise InputError(path, "image missing") from None
    except IsADirectoryError:  # told as the other readers tell it (segprep.errors.file_stat), at no extra cost
        raise InputError(path, "is a directory, not a file") from None
    except OSError as e:
        raise InputError(path, f"cannot read image ({e.strerror})") from None


def _check_tail(path: Path, f, head: bytes) -> None:
    """Reads TAIL_BYTES blocks from the end until one holds more than padding (or the file is read)."""
    end = f.seek(0, 2)
    tail = b""
    while end > 0 and len(tail.rstrip(PADDING)) < len(PNG_END):
        start = max(0, end - TAIL_BYTES)
        f.seek(start)
        tail = f.read(end - start) + tail
        end = start
    problem = truncation(head, tail)
    if problem:
        raise InputError(path, problem)


def read_image(path: Path, hw: tuple[int, int]) -> np.ndarray:
    """The image at `path` as (H, W, 3) uint8 RGB, refusing missing, truncated, corrupt or mis-sized files."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, "image not found") from None
    except OSError as e:
        raise InputError(path, f"cannot read the image ({e.strerror})") from None
    if not data:  # OpenCV would fail an assertion, naming no file
        raise InputError(path, EMPTY_IMAGE)
    import cv2

    problem = truncation(data[:8], data)  # decoders "succeed" on truncated files
    if problem:
        raise InputError(path, problem)
    # Pixels as stored: EXIF orientation must not rotate an image away from its calibration.
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if bgr is None:
        raise InputError(path, "cannot decode the image (corrupt, or not an image)")
    if bgr.shape[:2] != tuple(hw):
        raise InputError(path, f"image is {bgr.shape[1]}x{bgr.shape[0]} (WxH), the store's views table says "
                               f"{hw[1]}x{hw[0]} (images changed since calib?)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
