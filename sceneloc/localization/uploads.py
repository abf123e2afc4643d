"""Images that arrive as bytes (a service's uploads): format and size read from the header before any pixel is
decoded, completeness checked, then decoded by OpenCV as image files are (EXIF orientation and focal length).

An upload is untrusted: a few hundred bytes can declare a 100000x100000 image (a decompression bomb), so the
header's size is checked against ``max_pixels`` first; a truncated JPEG decodes without an error in OpenCV (grey
below the cut), so a JPEG must reach its end-of-image marker and a PNG its IEND chunk. Only JPEG and PNG are
read: every other decoder OpenCV carries is attack surface no client needs.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

import cv2
import numpy as np

from sceneloc.errors import InputError
from sceneloc.localization.queries import DecodedImage, rgb_and_exif_focal

FORMATS = ("jpeg", "png")
MEDIA_TYPES = {"image/jpeg": "jpeg", "image/jpg": "jpeg", "image/pjpeg": "jpeg", "image/png": "png"}
MIN_SIDE = 8  # as for arrays (queries._check_array)
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (their segment holds the size): C0-CF less DHT (C4), JPG (C8) and DAC (CC)
_SOF = {m for m in range(0xC0, 0xD0)} - {0xC4, 0xC8, 0xCC}


class UploadError(InputError):
    """An upload that is not a usable image; ``code`` names the problem for a service's error answer:
    ``empty``, ``not_an_image``, ``unsupported_format``, ``truncated``, ``too_small``, ``too_many_pixels``."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


@dataclass
class ImageHeader:
    format: str  # "jpeg" or "png"
    width: int
    height: int


def read_header(data: bytes, name: str = "upload") -> ImageHeader:
    """Format and size of a JPEG or PNG from its first bytes; UploadError where it is neither, or cut short."""
    if not data:
        raise UploadError("empty", f"{name}: empty (0 bytes)")
    if data.startswith(_PNG_SIGNATURE):
        if len(data) < 33 or data[12:16] != b"IHDR":
            raise UploadError("truncated", f"{name}: PNG ends before its header")
        width, height = struct.unpack(">II", data[16:24])
        # the IEND chunk closes every PNG; a cut one lacks it (its 4 bytes occur by chance in 1 file in 4e9/1024)
        if b"IEND" not in data[-1024:]:
            raise UploadError("truncated", f"{name}: truncated PNG (no IEND chunk at its end)")
        return ImageHeader("png", width, height)
    if data.startswith(b"\xff\xd8"):
        return _jpeg_header(data, name)
    raise UploadError("not_an_image" if not _looks_like_image(data) else "unsupported_format",
                      f"{name}: not a JPEG or PNG image" + (" (another image format: send JPEG or PNG)"
                                                            if _looks_like_image(data) else ""))


def _looks_like_image(data: bytes) -> bool:
    return data[:4] in (b"RIFF", b"II*\x00", b"MM\x00*", b"GIF8") or data[:2] == b"BM"


def _jpeg_header(data: bytes, name: str) -> ImageHeader:
    """Walk the JPEG's segments to its first scan: the frame header gives the size; the image must then end with
    EOI (entropy-coded data escapes 0xFF, so FF D9 after the first scan marks the end; segments before it, an
    EXIF thumbnail included, are skipped whole)."""
    pos, size, n = 2, None, len(data)
    while True:
        if pos + 2 > n:
            raise UploadError("truncated", f"{name}: truncated JPEG (ends inside its headers)")
        if data[pos] != 0xFF:
            raise UploadError("not_an_image", f"{name}: damaged JPEG (no marker at byte {pos})")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a segment
            pos += 2
            continue
        if marker == 0xD9:
            raise UploadError("not_an_image", f"{name}: JPEG ends before its image data")
        if pos + 4 > n:
            raise UploadError("truncated", f"{name}: truncated JPEG (ends inside its headers)")
        (length,) = struct.unpack(">H", data[pos + 2:pos + 4])
        if length < 2:
            raise UploadError("not_an_image", f"{name}: damaged JPEG (segment of length {length})")
        if marker in _SOF:
            if pos + 9 > n:
                raise UploadError("truncated", f"{name}: truncated JPEG (ends inside its frame header)")
            height, width = struct.unpack(">HH", data[pos + 5:pos + 9])
            size = (width, height)
        if marker == 0xDA:  # start of scan
            break
        pos += 2 + length
    if size is None:
        raise UploadError("not_an_image", f"{name}: damaged JPEG (no frame header before its image data)")
    if data.find(b"\xff\xd9", pos + 2 + length) < 0:
        raise UploadError("truncated", f"{name}: truncated JPEG (no end-of-image marker)")
    return ImageHeader("jpeg", *size)


def decode_image(data: bytes, name: str = "upload", max_pixels: int = 25_000_000,
                 media_type: str | None = None) -> DecodedImage:
    """A JPEG or PNG upload decoded to RGB, with its EXIF focal length; UploadError where it is not one, is cut
    short, smaller than 8x8 or has more than ``max_pixels`` pixels (checked before decoding). ``media_type``, where
    given (the request's Content-Type), must agree with the bytes."""
    header = read_header(data, name)
    if media_type is not None and MEDIA_TYPES.get(media_type) not in (None, header.format):
        raise UploadError("not_an_image", f"{name}: sent as {media_type} but holds a {header.format.upper()} image")
    w, h = header.width, header.height
    if min(w, h) < MIN_SIDE:
        raise UploadError("too_small", f"{name}: {w}x{h} image; at least {MIN_SIDE}x{MIN_SIDE} pixels needed")
    if w * h > max_pixels:
        raise UploadError("too_many_pixels", f"{name}: {w}x{h} image = {w * h / 1e6:.1f} megapixels, over the "
                                             f"limit of {max_pixels / 1e6:.1f}")
    buf = np.frombuffer(data, np.uint8)
    if hasattr(cv2, "imdecodeWithMetadata"):
        img, types, meta = cv2.imdecodeWithMetadata(buf, cv2.IMREAD_COLOR)
    else:  # older OpenCV: no metadata
        img, types, meta = cv2.imdecode(buf, cv2.IMREAD_COLOR), None, None
    if img is None or img.size == 0:
        raise UploadError("not_an_image", f"{name}: cannot decode the {header.format.upper()} image (damaged)")
    if sorted(img.shape[:2]) != sorted((h, w)):  # EXIF orientation may swap the sides, nothing else may change
        raise UploadError("not_an_image", f"{name}: decoded to {img.shape[1]}x{img.shape[0]}, not the {w}x{h} its "
                                          f"header says")
    rgb, focal = rgb_and_exif_focal(img, types, meta)
    return DecodedImage(rgb, focal)
