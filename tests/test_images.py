"""Image loading: every input kind gives the RGB a viewer shows; bad files give one clear line."""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

Image = pytest.importorskip("PIL.Image", reason="Pillow is not installed here (scripts/setup.sh installs it)")

from model.errors import UniK3DError  # noqa: E402
from model.images import MAX_PIXELS, load_image  # noqa: E402


def png(path: Path, arr: np.ndarray, bit_depth: int = 16, size: tuple[int, int] | None = None) -> Path:
    """A minimal PNG written by hand (Pillow cannot write 48-bit RGB or lie about the size)."""
    h, w = arr.shape[:2]
    c = 1 if arr.ndim == 2 else arr.shape[2]
    color_type = {1: 0, 3: 2, 4: 6}[c]
    dtype = ">u2" if bit_depth == 16 else "u1"
    raw = b"".join(b"\0" + arr[y].astype(dtype).tobytes() for y in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    w, h = size or (w, h)
    ihdr = struct.pack(">IIBBBBB", w, h, bit_depth, color_type, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw))
                     + chunk(b"IEND", b""))
    return path


def refused(src, match: str) -> str:
    with pytest.raises(UniK3DError) as info:
        load_image(src)
    msg = str(info.value)
    assert "\n" not in msg and match in msg, msg
    return msg


def check_rgb(out: np.ndarray, shape: tuple[int, int]) -> None:
    assert out.dtype == np.uint8 and out.shape == (*shape, 3)
    assert out.flags.c_contiguous and out.flags.writeable


def test_rgb_file_path_and_pil_agree(tmp_path):
    arr = np.random.default_rng(0).integers(0, 256, (6, 9, 3), dtype=np.uint8)
    Image.fromarray(arr).save(tmp_path / "a.png")
    out = load_image(tmp_path / "a.png")
    check_rgb(out, (6, 9))
    assert np.array_equal(out, arr)
    assert np.array_equal(load_image(str(tmp_path / "a.png")), arr)
    assert np.array_equal(load_image(Image.fromarray(arr)), arr)
    assert np.array_equal(load_image(arr), arr)


def test_grayscale_repeated(tmp_path):
    gray = np.arange(20, dtype=np.uint8).reshape(4, 5) * 12
    Image.fromarray(gray, "L").save(tmp_path / "g.png")
    for src in (tmp_path / "g.png", gray, gray[:, :, None]):
        out = load_image(src)
        check_rgb(out, (4, 5))
        assert np.array_equal(out, np.repeat(gray[:, :, None], 3, axis=2))


def test_rgba_composited_over_white(tmp_path):
    rgba = np.array([[[255, 0, 0, 255], [255, 0, 0, 0], [0, 0, 255, 128]]], dtype=np.uint8)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "t.png")
    expected = np.array([[[255, 0, 0], [255, 255, 255], [127, 127, 255]]], dtype=np.uint8)
    assert np.array_equal(load_image(tmp_path / "t.png"), expected)
    assert np.array_equal(load_image(rgba), expected)
    la = Image.fromarray(rgba[:, :, [2, 3]], "LA")  # grey 0/0/255 with the same alpha
    assert load_image(la)[0, 1].tolist() == [255, 255, 255]
    assert load_image(la)[0, 0].tolist() == [0, 0, 0]


def test_palette_with_and_without_transparency(tmp_path):
    im = Image.new("P", (3, 1))
    im.putpalette([10, 20, 30, 200, 100, 50] + [0] * 762)
    im.putdata([0, 1, 1])
    assert load_image(im).tolist() == [[[10, 20, 30], [200, 100, 50], [200, 100, 50]]]
    im.save(tmp_path / "p.png", transparency=0)
    assert load_image(tmp_path / "p.png").tolist() == [[[255, 255, 255], [200, 100, 50], [200, 100, 50]]]
    im.save(tmp_path / "p.gif", transparency=1)
    assert load_image(tmp_path / "p.gif").tolist() == [[[10, 20, 30], [255, 255, 255], [255, 255, 255]]]


def test_sixteen_bit_scaled(tmp_path):
    gray = np.array([[0, 257, 40000, 65535]], dtype=np.uint16)
    Image.fromarray(gray).save(tmp_path / "g16.png")
    assert load_image(tmp_path / "g16.png")[0, :, 0].tolist() == [0, 1, 156, 255]
    assert load_image(gray)[0, :, 1].tolist() == [0, 1, 156, 255]
    rgb = np.zeros((2, 3, 3), np.uint16)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 65535, 32896, 257 * 7
    out = load_image(png(tmp_path / "rgb48.png", rgb))
    check_rgb(out, (2, 3))
    assert out[1, 2].tolist() == [255, 128, 7]
    rgba = np.concatenate([rgb, np.zeros((2, 3, 1), np.uint16)], axis=2)
    assert load_image(png(tmp_path / "rgba64.png", rgba))[0, 0].tolist() == [255, 255, 255]


def test_cmyk_tiff(tmp_path):
    cmyk = Image.new("CMYK", (2, 1))
    cmyk.putdata([(0, 255, 255, 0), (0, 0, 0, 0)])
    cmyk.save(tmp_path / "c.tif")
    assert load_image(tmp_path / "c.tif").tolist() == [[[255, 0, 0], [255, 255, 255]]]


def test_exif_orientation_applied(tmp_path):
    arr = np.zeros((2, 4, 3), np.uint8)
    arr[0, 0] = (255, 0, 0)     # red at the stored top-left
    im = Image.fromarray(arr)
    exif = im.getexif()
    exif[0x0112] = 6            # "rotate 90° clockwise to display"
    im.save(tmp_path / "r.png", exif=exif.tobytes())
    out = load_image(tmp_path / "r.png")
    check_rgb(out, (4, 2))
    assert out[0, 1].tolist() == [255, 0, 0] and out[0, 0].tolist() == [0, 0, 0]


def test_arrays_of_other_dtypes():
    f = np.array([[[0.0, 0.5, 1.0]]], dtype=np.float64)
    assert load_image(f).tolist() == [[[0, 128, 255]]]
    assert load_image(np.array([[True, False]])).tolist() == [[[255] * 3, [0] * 3]]
    assert load_image(np.array([[[1, 2, 3]]], dtype=np.int64)).tolist() == [[[1, 2, 3]]]
    refused(np.full((2, 2, 3), 255.0), "outside 0..1")
    refused(np.array([[[1, 2, 300]]], dtype=np.int32), "outside 0..255")
    refused(np.array([[[np.nan, 0, 0]]]), "NaN")
    refused(np.zeros((3, 8, 8), np.uint8), "channels first")
    refused(np.zeros((0, 8, 3), np.uint8), "zero-size")
    refused(np.zeros((2, 2, 3), np.complex64), "unsupported dtype")


def test_npy_files(tmp_path):
    arr = np.random.default_rng(1).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    np.save(tmp_path / "packed.npy", arr)
    assert np.array_equal(load_image(tmp_path / "packed.npy"), arr)
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    refused(tmp_path / "obj.npy", "not a plain numpy array")
    data = (tmp_path / "packed.npy").read_bytes()
    (tmp_path / "cut.npy").write_bytes(data[:-20])
    refused(tmp_path / "cut.npy", "cut.npy: truncated .npy file")
    # A header claiming 100000×100000×3 is refused before anything is allocated.
    header = data[:128].replace(b"(5, 7, 3)", b"(100000, 100000, 3)")
    (tmp_path / "bomb.npy").write_bytes(header + data[128:])
    refused(tmp_path / "bomb.npy", "more than")
    (tmp_path / "text.npy").write_text("hello")
    refused(tmp_path / "text.npy", "not a .npy array file")


def test_bad_files_refused(tmp_path):
    refused(tmp_path / "missing.jpg", "no such file")
    refused(tmp_path, "is a folder")
    (tmp_path / "empty.png").write_bytes(b"")
    refused(tmp_path / "empty.png", "empty file")
    (tmp_path / "notes.jpg").write_text("definitely not a picture\n")
    refused(tmp_path / "notes.jpg", "not an image")
    refused(12, "expected a path, a PIL image or a numpy array")


@pytest.mark.parametrize("fmt", ["PNG", "JPEG"])
def test_truncated_image(tmp_path, fmt):
    arr = np.random.default_rng(2).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    path = tmp_path / f"full.{fmt.lower()}"
    Image.fromarray(arr).save(path, format=fmt)
    data = path.read_bytes()
    cut = tmp_path / f"cut.{fmt.lower()}"
    cut.write_bytes(data[: len(data) // 2])
    refused(cut, "truncated or corrupt image")


def test_decompression_bomb_and_zero_size(tmp_path):
    # The header claims 20000×20000 (400 MP); refused from the header, before any decoding.
    bomb = png(tmp_path / "bomb.png", np.zeros((1, 1), np.uint8), bit_depth=8, size=(20000, 20000))
    msg = refused(bomb, "image too large")
    assert f"{MAX_PIXELS:,}" in msg
    refused(Image.new("RGB", (0, 4)), "zero-size")


def test_shown_as_stored_only_for_plain_rgb_jpeg_and_png(tmp_path):
    """The worker tells the add-on when Blender's own loader shows the decoded pixels, so that the
    file itself is packed: only 8-bit RGB JPEG/PNG without EXIF rotation or transparency."""
    from model.images import shown_as_stored
    rgb = np.random.default_rng(3).integers(0, 255, (12, 16, 3), dtype=np.uint8)
    im = Image.fromarray(rgb)
    im.save(tmp_path / "a.jpg")
    im.save(tmp_path / "a.png")
    im.save(tmp_path / "a.bmp")
    im.convert("L").save(tmp_path / "gray.png")
    im.convert("RGBA").save(tmp_path / "rgba.png")
    im.save(tmp_path / "keyed.png", transparency=(0, 0, 0))
    exif = im.getexif()
    exif[0x0112] = 6
    im.save(tmp_path / "rotated.jpg", exif=exif.tobytes())
    exif[0x0112] = 1
    im.save(tmp_path / "upright.jpg", exif=exif.tobytes())
    (tmp_path / "broken.jpg").write_bytes(b"\xff\xd8 not really")
    np.save(tmp_path / "pixels.npy", rgb)
    verdict = {name: shown_as_stored(tmp_path / name) for name in
               ("a.jpg", "a.png", "upright.jpg", "a.bmp", "gray.png", "rgba.png", "keyed.png",
                "rotated.jpg", "broken.jpg", "missing.png", "pixels.npy")}
    assert verdict == {"a.jpg": True, "a.png": True, "upright.jpg": True, "a.bmp": False,
                       "gray.png": False, "rgba.png": False, "keyed.png": False,
                       "rotated.jpg": False, "broken.jpg": False, "missing.png": False,
                       "pixels.npy": False}
