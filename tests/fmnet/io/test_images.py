"""Tests of fmnet.io.images: decoding and conversion, size checks, resizing, default sizes."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest
import torch

from fmnet.io import (default_size, image_from_tensor, list_images, parse_size, read_image, read_images,
                      resize_image, tensor_from_image, write_image)


def _rgb(h=12, w=16, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


class TestReadImage:
    def test_rgb_png_roundtrip_exact(self, tmp_path):
        img = _rgb()
        write_image(tmp_path / "a.png", img)
        out = read_image(tmp_path / "a.png")
        assert out.dtype == np.float32 and out.shape == (12, 16, 3)
        err = np.abs(out * 255 - img).max()
        assert err < 1e-3, f"RGB round trip off by {err} grey levels (channel order swapped?)"

    def test_grayscale_repeated(self, tmp_path, caplog):
        g = _rgb()[..., 0]
        cv2.imwrite(str(tmp_path / "g.png"), g)
        with caplog.at_level(logging.INFO):
            out = read_image(tmp_path / "g.png")
        assert out.shape == (12, 16, 3)
        assert np.allclose(out[..., 0], out[..., 2]) and np.allclose(out[..., 0] * 255, g, atol=1e-3)
        assert "grayscale" in caplog.text

    def test_grayscale_logged_once_per_folder(self, tmp_path, caplog):
        g = _rgb()[..., 0]
        for d in ("a", "b"):
            (tmp_path / d).mkdir()
            for i in range(3):
                cv2.imwrite(str(tmp_path / d / f"{i}.png"), g)
        with caplog.at_level(logging.DEBUG, logger="fmnet.io.images"):
            for d in ("a", "b"):
                for i in range(3):
                    read_image(tmp_path / d / f"{i}.png")
        info = [r for r in caplog.records if r.levelno == logging.INFO and "grayscale" in r.message]
        debug = [r for r in caplog.records if r.levelno == logging.DEBUG and "grayscale" in r.message]
        assert len(info) == 2 and len(debug) == 4, [r.message for r in caplog.records]
        assert "0.png" in info[0].message and str(tmp_path / "b") in info[1].message

    def test_rgba_alpha_dropped_with_warning(self, tmp_path, caplog):
        img = _rgb()
        bgra = np.concatenate([img[..., ::-1], np.full((12, 16, 1), 7, np.uint8)], axis=2)
        cv2.imwrite(str(tmp_path / "a.png"), bgra)
        with caplog.at_level(logging.WARNING):
            out = read_image(tmp_path / "a.png")
        assert out.shape == (12, 16, 3)
        assert np.abs(out * 255 - img).max() < 1e-3
        assert any(r.levelno == logging.WARNING and "alpha" in r.message for r in caplog.records)

    def test_16bit_scaled(self, tmp_path):
        v = np.random.default_rng(1).integers(0, 65536, (8, 9, 3), dtype=np.uint16)
        cv2.imwrite(str(tmp_path / "h.png"), v)
        out = read_image(tmp_path / "h.png")
        expect = v[..., ::-1].astype(np.float64) / 65535
        err = np.abs(out - expect).max()
        assert err < 1e-6 and out.max() <= 1.0, f"16-bit scaling off by {err}"

    def test_missing_file(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="nope.png"):
            read_image(tmp_path / "nope.png")

    @pytest.mark.parametrize("content", [b"", b"not an image at all"])
    def test_unreadable_file(self, tmp_path, content):
        (tmp_path / "bad.png").write_bytes(content)
        with pytest.raises(ValueError, match="bad.png.*not a readable image"):
            read_image(tmp_path / "bad.png")


class TestListImages:
    def test_natural_order_and_filter(self, tmp_path):
        for name in ["img10.png", "img2.png", "img1.jpg", "notes.txt"]:
            (tmp_path / name).write_bytes(b"x")
        assert [p.name for p in list_images(tmp_path)] == ["img1.jpg", "img2.png", "img10.png"]

    def test_pattern(self, tmp_path):
        for name in ["f1.color.png", "f1.depth.png", "f2.color.png"]:
            (tmp_path / name).write_bytes(b"x")
        assert [p.name for p in list_images(tmp_path, "*.color.png")] == ["f1.color.png", "f2.color.png"]
        with pytest.raises(ValueError, match="matching"):
            list_images(tmp_path, "*.jpg")

    def test_empty_and_missing(self, tmp_path):
        with pytest.raises(ValueError, match="no image"):
            list_images(tmp_path)
        with pytest.raises(FileNotFoundError):
            list_images(tmp_path / "missing")


class TestReadImages:
    def test_same_size_stacked(self, tmp_path):
        for i in range(3):
            write_image(tmp_path / f"{i}.png", _rgb(seed=i))
        imgs, size = read_images([tmp_path / f"{i}.png" for i in range(3)])
        assert imgs.shape == (3, 12, 16, 3) and size == (16, 12)

    def test_different_sizes_refused_naming_files(self, tmp_path):
        write_image(tmp_path / "a.png", _rgb(12, 16))
        write_image(tmp_path / "b.png", _rgb(24, 32))
        with pytest.raises(ValueError, match=r"a\.png 16x12, b\.png 32x24.*--size"):
            read_images([tmp_path / "a.png", tmp_path / "b.png"])

    def test_different_sizes_same_aspect_resized_with_size(self, tmp_path):
        write_image(tmp_path / "a.png", _rgb(12, 16))
        write_image(tmp_path / "b.png", _rgb(24, 32))
        imgs, size = read_images([tmp_path / "a.png", tmp_path / "b.png"], size=(32, 24))
        assert imgs.shape == (2, 24, 32, 3) and size == (16, 12)

    def test_different_aspect_refused_even_with_size(self, tmp_path):
        write_image(tmp_path / "a.png", _rgb(12, 16))
        write_image(tmp_path / "b.png", _rgb(16, 16))
        with pytest.raises(ValueError, match="aspect"):
            read_images([tmp_path / "a.png", tmp_path / "b.png"], size=(32, 24))

    def test_empty(self):
        with pytest.raises(ValueError, match="paths"):
            read_images([])


class TestDefaultSize:
    @pytest.mark.parametrize("wh", [(640, 480), (1920, 1080), (320, 256), (480, 640), (100, 3000)])
    def test_multiple_of_32_and_aspect(self, wh):
        w, h = default_size(*wh)
        assert w % 32 == 0 and h % 32 == 0 and w >= 32 and h >= 32
        if max(wh) / min(wh) < 4:
            rel = abs((w / h) / (wh[0] / wh[1]) - 1)
            assert rel < 0.15, f"aspect off by {rel:.1%} for {wh} -> {w}x{h}"
            assert abs(w * h / (320 * 256) - 1) < 0.25, f"{w}x{h} far from 320x256 pixels"

    def test_known_values(self):
        assert default_size(640, 480) == (320, 256)
        assert default_size(320, 256) == (320, 256)
        assert default_size(640, 480, pixels=256 * 192) == (256, 192)

    def test_bad(self):
        with pytest.raises(ValueError, match="positive"):
            default_size(0, 10)


class TestParseSize:
    def test_ok(self):
        assert parse_size("320x256") == (320, 256) and parse_size(" 64X48 ") == (64, 48)

    @pytest.mark.parametrize("text", ["320", "320x", "0x10", "ax b", "-3x4"])
    def test_bad(self, text):
        with pytest.raises(ValueError, match="WxH"):
            parse_size(text)


class TestResizeImage:
    @pytest.mark.parametrize("size", [(8, 6), (32, 24), (16, 12)])
    def test_shape_and_range(self, size):
        img = _rgb().astype(np.float32) / 255
        out = resize_image(img, size)
        assert out.shape == (size[1], size[0], 3) and out.min() >= 0 and out.max() <= 1

    def test_constant_stays_constant(self):
        out = resize_image(np.full((12, 16, 3), 0.25, np.float32), (7, 5))
        assert np.abs(out - 0.25).max() < 1e-6


class TestTensorConversions:
    @pytest.mark.parametrize("shape", [(5, 6, 3), (2, 5, 6, 3)])
    def test_tensor_from_image(self, shape):
        arr = np.random.default_rng(0).random(shape, dtype=np.float32)
        t = tensor_from_image(arr)
        assert t.dtype == torch.float32 and t.shape[-3] == 3
        assert torch.equal(t.movedim(-3, -1), torch.from_numpy(arr))

    def test_image_from_tensor(self):
        t = torch.rand(3, 5, 6)
        img = image_from_tensor(t)
        assert img.dtype == np.uint8 and img.shape == (5, 6, 3)
        assert np.abs(img / 255.0 - t.permute(1, 2, 0).numpy()).max() <= 0.5 / 255 + 1e-6
        with pytest.raises(ValueError, match="3, H, W"):
            image_from_tensor(torch.rand(4, 5, 6))


class TestWriteImage:
    def test_float_written(self, tmp_path):
        p = write_image(tmp_path / "sub" / "x.png", np.full((4, 5, 3), 0.5, np.float32))
        assert p.is_file() and cv2.imread(str(p)).shape == (4, 5, 3)

    def test_bad_shape(self, tmp_path):
        with pytest.raises(ValueError, match="img"):
            write_image(tmp_path / "x.png", np.zeros((4, 5)))


def _png_header_only(path, width, height):
    """A tiny PNG whose header declares ``width x height`` (its pixel data is one empty compressed block)."""
    import struct
    import zlib

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
                     + chunk(b"IEND", b""))
    return path


class TestUnboundedImages:
    """Issue 23: sizes are checked before an image is read or decoded."""

    @pytest.mark.parametrize("wh", [(20000, 20000), (12000, 9000)])
    def test_declared_size_refused_before_decoding(self, tmp_path, wh):
        from fmnet.io import read_image_size

        path = _png_header_only(tmp_path / "bomb.png", *wh)
        assert path.stat().st_size < 200
        for reader in (read_image, read_image_size):
            with pytest.raises(ValueError, match=rf"bomb\.png.*{wh[0]}x{wh[1]}.*megapixels"):
                reader(path)

    def test_declared_size_in_bytes_refused(self):
        import tempfile
        from pathlib import Path

        from fmnet.io.images import decode_image

        with tempfile.TemporaryDirectory() as d:
            data = _png_header_only(Path(d) / "b.png", 20000, 20000).read_bytes()
        with pytest.raises(ValueError, match="20000x20000"):
            decode_image(data, "sample 3")

    def test_huge_file_refused_before_reading(self, tmp_path):
        big = tmp_path / "big.png"
        with open(big, "wb") as fh:  # sparse: 2 GiB declared, nothing written
            fh.truncate(2**31)
        with pytest.raises(ValueError, match=r"big\.png.*2,147,483,648 bytes"):
            read_image(big)

    def test_not_a_regular_file(self):
        with pytest.raises(ValueError, match="not a regular file"):
            read_image("/dev/zero")

    def test_normal_image_still_reads(self, tmp_path):
        img = (np.random.default_rng(0).random((40, 50, 3)) * 255).astype(np.uint8)
        path = write_image(tmp_path / "ok.png", img)
        assert read_image(path).shape == (40, 50, 3)
