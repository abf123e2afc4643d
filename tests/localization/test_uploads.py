"""Uploads as bytes (sceneloc/localization/uploads.py): sizes from headers, cut files, bombs, EXIF as from files."""
import struct
import zlib

import cv2
import numpy as np
import pytest

from sceneloc.localization.queries import read_image
from sceneloc.localization.uploads import UploadError, decode_image, read_header


def _image(w=96, h=64) -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 255, (h, w, 3), dtype=np.uint8)


def _encode(ext: str, rgb: np.ndarray, params=()) -> bytes:
    ok, buf = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), list(params))
    assert ok
    return buf.tobytes()


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _png(w: int, h: int, rows: bytes) -> bytes:
    """A PNG of w x h 8-bit RGB pixels from its raw scanlines (filter byte + pixels each)."""
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + _png_chunk(b"IDAT", zlib.compress(rows, 9)) + _png_chunk(b"IEND", b""))


@pytest.mark.parametrize("ext,params", [(".jpg", ()), (".jpg", (cv2.IMWRITE_JPEG_PROGRESSIVE, 1)), (".png", ())])
def test_decoded_bytes_equal_the_image_and_cut_ones_are_refused(ext, params, tmp_path):
    rgb = _image()
    data = _encode(ext, rgb, params)
    head = read_header(data)
    assert (head.width, head.height) == (96, 64) and head.format == ("png" if ext == ".png" else "jpeg")
    out = decode_image(data)
    (tmp_path / f"a{ext}").write_bytes(data)
    assert np.array_equal(out.rgb, read_image(tmp_path / f"a{ext}")[0])  # as the same bytes read from a file
    if ext == ".png":
        assert np.array_equal(out.rgb, rgb)  # lossless
    for frac in np.linspace(0.05, 0.97, 12):  # wherever the file is cut, no half-grey image gets through
        with pytest.raises(UploadError) as e:
            decode_image(data[:int(len(data) * frac)])
        assert e.value.code in ("truncated", "not_an_image")


def test_not_an_image_empty_other_formats_and_a_wrong_content_type():
    for data, code in [(b"", "empty"), (b"hello world, not an image", "not_an_image"),
                       (_encode(".bmp", _image()), "unsupported_format"), (b"\xff\xd8\xff\xd9", "not_an_image")]:
        with pytest.raises(UploadError) as e:
            decode_image(data, "x")
        assert e.value.code == code and str(e.value).startswith("x: ")
    with pytest.raises(UploadError, match="sent as image/png but holds a JPEG"):
        decode_image(_encode(".jpg", _image()), media_type="image/png")
    with pytest.raises(UploadError) as e:
        decode_image(_encode(".png", _image(6, 6)))
    assert e.value.code == "too_small"


def test_a_decompression_bomb_is_refused_before_decoding():
    # 6000 x 5000 black pixels: 90 MB of pixels in a 90 kB file; refused from the header alone
    w, h = 6000, 5000
    bomb = _png(w, h, (b"\x00" + b"\x00" * (3 * w)) * h)
    assert len(bomb) < 200_000
    with pytest.raises(UploadError) as e:
        decode_image(bomb, max_pixels=24_000_000)
    assert e.value.code == "too_many_pixels" and "6000x5000" in str(e.value)
    # a header that lies bigger than any buffer: the same refusal, no allocation
    liar = b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", 100000, 100000, 8, 2, 0, 0, 0)) + \
        _png_chunk(b"IEND", b"")
    with pytest.raises(UploadError, match="too_many|megapixels"):
        decode_image(liar)
    ok = _png(64, 48, (b"\x00" + b"\x7f" * (3 * 64)) * 48)
    assert decode_image(ok, max_pixels=64 * 48).rgb.shape == (48, 64, 3)


def test_real_photos_decode_as_their_files(stairs_sample):
    photos = sorted((stairs_sample.parent / "lund").glob("*.jpg"))[:3]
    if not photos:
        pytest.skip("../shared/data/lund is absent")
    for p in photos:
        rgb, focal = read_image(p)
        up = decode_image(p.read_bytes(), p.name)
        assert np.array_equal(up.rgb, rgb) and up.exif_focal_px == focal
