"""Tests of torch_restcv.io: EXR layers and header, atomic writes, PNG tone mapping, sRGB curves."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

OpenEXR = pytest.importorskip("OpenEXR")

from torch_restcv.io import (  # noqa: E402
    ImageIOError,
    atomic_write,
    linear_to_srgb,
    read_exr,
    srgb_to_linear,
    tonemap,
    write_exr,
    write_png,
)
from torch_restcv.io.exr import read_exr_metadata  # noqa: E402

H, W = 6, 5


def _frame(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "color": torch.rand(H, W, 3, generator=g) * 10,
        "albedo": torch.rand(H, W, 3, generator=g),
        "normal": torch.rand(H, W, 3, generator=g) * 2 - 1,
        "depth": torch.rand(H, W, 1, generator=g) * 100,
        "motion": torch.randn(H, W, 2, generator=g),
        "variance": torch.rand(H, W, 3, generator=g),
    }


def _header_channels(path: Path) -> set[str]:
    with OpenEXR.File(str(path), header_only=True) as f:
        return {c.name for c in f.header()["channels"]}


def _tmp_leftovers(d: Path) -> list[str]:
    return [p.name for p in d.iterdir() if ".tmp" in p.name]


class TestExr:
    def test_round_trip_layers_and_shapes(self, tmp_path):
        frame = _frame()
        path = write_exr(tmp_path / "f.exr", frame)
        back = read_exr(path)
        assert set(back) == set(frame)
        for name, t in frame.items():
            assert back[name].dtype == np.float32
            assert back[name].shape == tuple(t.shape)
            np.testing.assert_array_equal(back[name], t.numpy())

    def test_channel_names_follow_design(self, tmp_path):
        path = write_exr(tmp_path / "f.exr", _frame())
        assert _header_channels(path) == {
            "color.R", "color.G", "color.B", "albedo.R", "albedo.G", "albedo.B",
            "normal.X", "normal.Y", "normal.Z", "depth.Z", "motion.X", "motion.Y",
            "variance.R", "variance.G", "variance.B",
            "R", "G", "B",  # default layer copy of `color`
        }

    def test_default_layer_copy(self, tmp_path):
        frame = _frame()
        path = write_exr(tmp_path / "f.exr", frame)
        with OpenEXR.File(str(path), separate_channels=True) as f:
            ch = f.channels()
            np.testing.assert_array_equal(ch["G"].pixels, frame["color"][:, :, 1].numpy())
        no_copy = write_exr(tmp_path / "g.exr", frame, default_layer=None)
        assert not {"R", "G", "B"} & _header_channels(no_copy)

    def test_zip_compression_float32_by_default(self, tmp_path):
        path = write_exr(tmp_path / "f.exr", _frame())
        with OpenEXR.File(str(path), header_only=True) as f:
            assert f.header()["compression"] == OpenEXR.ZIP_COMPRESSION
        with OpenEXR.File(str(path), separate_channels=True) as f:
            assert all(c.pixels.dtype == np.float32 for c in f.channels().values())

    def test_half(self, tmp_path):
        frame = _frame()
        path = write_exr(tmp_path / "h.exr", frame, half=True)
        with OpenEXR.File(str(path), separate_channels=True) as f:
            assert all(c.pixels.dtype == np.float16 for c in f.channels().values())
        back = read_exr(path)
        assert back["color"].dtype == np.float32
        np.testing.assert_allclose(back["color"], frame["color"].numpy(), rtol=1e-3)

    def test_numpy_2d_and_metadata(self, tmp_path):
        depth = np.arange(H * W, dtype=np.float64).reshape(H, W)
        path = write_exr(tmp_path / "d.exr", {"depth": depth, "mask": depth > 3},
                         metadata={"spp": 65536, "max_depth": 8, "variant": "llvm_ad_rgb", "t": 1.5,
                                   "seeds": [0, 1]})
        assert _header_channels(path) == {"depth.Z", "mask.Y"}
        back = read_exr(path)
        assert back["depth"].shape == (H, W, 1)
        np.testing.assert_array_equal(back["depth"][..., 0], depth)
        meta = read_exr_metadata(path)
        assert meta["spp"] == 65536 and meta["max_depth"] == 8 and meta["variant"] == "llvm_ad_rgb"
        assert meta["t"] == pytest.approx(1.5) and meta["seeds"] == "[0, 1]"

    def test_foreign_plain_rgb_reads_as_color(self, tmp_path):
        rgb = np.random.default_rng(0).random((H, W)).astype(np.float32)
        path = tmp_path / "foreign.exr"
        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        with OpenEXR.File(header, {"R": rgb, "G": rgb * 2, "B": rgb * 3}) as f:
            f.write(str(path))
        back = read_exr(path)
        assert set(back) == {"color"}
        np.testing.assert_array_equal(back["color"][..., 2], rgb * 3)

    @pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
    def test_cuda_tensor(self, tmp_path):
        c = torch.rand(H, W, 3, device="cuda")
        back = read_exr(write_exr(tmp_path / "c.exr", {"color": c}))
        np.testing.assert_array_equal(back["color"], c.cpu().numpy())

    @pytest.mark.parametrize("layers, match", [
        ({}, "at least one layer"),
        ({"color": torch.zeros(H, W, 5)}, "1 to 4 channels"),
        ({"color": torch.zeros(H, W, 3), "depth": torch.zeros(H + 1, W)}, "same"),
        ({"color": torch.zeros(H)}, "shape"),
        ({"bad name": torch.zeros(H, W)}, "layer names"),
        ({"color": [[1.0]]}, "torch.Tensor or numpy"),
    ])
    def test_bad_layers(self, tmp_path, layers, match):
        with pytest.raises(ImageIOError, match=match):
            write_exr(tmp_path / "x.exr", layers)
        assert not (tmp_path / "x.exr").exists() and not _tmp_leftovers(tmp_path)

    def test_bad_options(self, tmp_path):
        with pytest.raises(ImageIOError, match="compression"):
            write_exr(tmp_path / "x.exr", {"color": torch.zeros(H, W, 3)}, compression="lzma")
        with pytest.raises(ImageIOError, match="reserved"):
            write_exr(tmp_path / "x.exr", {"color": torch.zeros(H, W, 3)}, metadata={"channels": 1})

    def test_missing_and_corrupt_files(self, tmp_path):
        missing = tmp_path / "nope.exr"
        with pytest.raises(ImageIOError, match="nope.exr"):
            read_exr(missing)
        garbage = tmp_path / "garbage.exr"
        garbage.write_bytes(b"not an exr at all")
        with pytest.raises(ImageIOError, match="garbage.exr"):
            read_exr(garbage)
        good = write_exr(tmp_path / "good.exr", _frame())
        truncated = tmp_path / "trunc.exr"
        truncated.write_bytes(good.read_bytes()[:200])
        with pytest.raises(ImageIOError, match="trunc.exr"):
            read_exr(truncated)
        assert issubclass(ImageIOError, ValueError)

    def test_flip_reads_our_exr(self, tmp_path):
        flip = pytest.importorskip("flip_evaluator")
        frame = _frame()
        ref = write_exr(tmp_path / "ref.exr", frame)
        test = write_exr(tmp_path / "test.exr", {**frame, "color": frame["color"] * 1.1})
        err_map, mean_same, _ = flip.evaluate(str(ref), str(ref), "HDR")
        _, mean_diff, _ = flip.evaluate(str(ref), str(test), "HDR")
        assert err_map.shape[:2] == (H, W)
        assert mean_same == pytest.approx(0.0, abs=1e-6)
        assert mean_diff > 0.0
        # Arrays from read_exr are accepted too.
        _, mean_arr, _ = flip.evaluate(read_exr(ref)["color"], read_exr(test)["color"], "HDR")
        assert mean_arr == pytest.approx(mean_diff, rel=1e-4)


class TestAtomic:
    def test_writes_and_creates_parents(self, tmp_path):
        dst = tmp_path / "a" / "b" / "out.txt"
        assert atomic_write(dst, lambda p: p.write_text("hello")) == dst
        assert dst.read_text() == "hello"
        assert not _tmp_leftovers(dst.parent)

    def test_failure_keeps_old_file_and_cleans_up(self, tmp_path):
        dst = tmp_path / "out.txt"
        dst.write_text("old")

        def broken(p: Path):
            p.write_text("half-writ")
            raise RuntimeError("disk on fire")

        with pytest.raises(RuntimeError, match="disk on fire"):
            atomic_write(dst, broken)
        assert dst.read_text() == "old"
        assert not _tmp_leftovers(tmp_path)

    def test_writer_that_writes_nothing(self, tmp_path):
        with pytest.raises(ImageIOError, match="did not create"):
            atomic_write(tmp_path / "x.bin", lambda p: None)
        assert list(tmp_path.iterdir()) == []

    def test_exr_failure_keeps_old_file(self, tmp_path, monkeypatch):
        dst = write_exr(tmp_path / "f.exr", _frame(0))
        before = dst.read_bytes()

        class HalfWritingFile:  # writes a partial file, then fails, like a full disk would
            def __init__(self, *a, **k):
                pass

            def __enter__(self):
                return self

            def __exit__(self, *a):
                return False

            def write(self, filename):
                Path(filename).write_bytes(before[:100])
                raise RuntimeError("simulated OpenEXR failure")

        monkeypatch.setattr(OpenEXR, "File", HalfWritingFile)
        with pytest.raises(ImageIOError, match="simulated OpenEXR failure"):
            write_exr(dst, _frame(1))
        monkeypatch.undo()
        assert dst.read_bytes() == before and not _tmp_leftovers(tmp_path)

    def test_permissions_are_not_private(self, tmp_path):
        dst = atomic_write(tmp_path / "p.txt", lambda p: p.write_text("x"))
        umask = os.umask(0)
        os.umask(umask)
        assert dst.stat().st_mode & 0o777 == 0o666 & ~umask


class TestPng:
    def test_known_values(self):
        img = torch.tensor([[[0.0, 1.0, 0.5]]])
        out = tonemap(img)
        assert out.dtype == np.uint8 and out.shape == (1, 1, 3)
        assert out.tolist() == [[[0, 255, 188]]]

    def test_non_finite_and_negative_map_to_zero(self):
        img = torch.tensor([[[float("nan"), float("inf"), -float("inf")], [-1.0, 2.0, 0.0]]])
        assert tonemap(img).tolist() == [[[0, 0, 0], [0, 255, 0]]]

    def test_exposure_and_methods(self):
        img = torch.full((1, 1, 3), 0.25)
        assert tonemap(img, exposure=1.0).tolist() == tonemap(torch.full((1, 1, 3), 0.5)).tolist()
        # Reinhard: 1 -> 0.5 linear -> 188
        assert tonemap(torch.ones(1, 1, 3), method="reinhard").tolist() == [[[188] * 3]]
        aces = tonemap(torch.tensor([[[0.0, 1.0, 1e6]]]), method="aces")
        assert aces[0, 0, 0] == 0 and 0 < aces[0, 0, 1] < 255 and aces[0, 0, 2] == 255

    def test_shapes_and_errors(self):
        assert tonemap(np.ones((2, 3))).shape == (2, 3, 3)
        assert tonemap(np.ones((2, 3, 4), dtype=np.float64)).shape == (2, 3, 3)
        with pytest.raises(ImageIOError, match="shape"):
            tonemap(torch.ones(2, 3, 2))
        with pytest.raises(ImageIOError, match="method"):
            tonemap(torch.ones(2, 3, 3), method="filmic")

    def test_write_png(self, tmp_path):
        from PIL import Image

        img = torch.tensor([[[0.0, 0.5, 1.0], [1.0, 1.0, 1.0]]])
        path = write_png(tmp_path / "sub" / "p.png", img)
        with Image.open(path) as im:
            assert im.mode == "RGB" and im.size == (2, 1)
            assert np.asarray(im).tolist() == [[[0, 188, 255], [255, 255, 255]]]
        assert not _tmp_leftovers(path.parent)


class TestSrgb:
    @pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-12), (torch.float32, 1e-6)])
    def test_inverse(self, dtype, tol):
        x = torch.linspace(0, 1, 10001, dtype=dtype)
        assert (srgb_to_linear(linear_to_srgb(x)) - x).abs().max() < tol
        assert (linear_to_srgb(srgb_to_linear(x)) - x).abs().max() < tol

    def test_known_values_and_knee(self):
        x = torch.tensor([0.0, 0.0031308, 0.5, 1.0], dtype=torch.float64)
        y = linear_to_srgb(x)
        torch.testing.assert_close(y, torch.tensor([0.0, 0.04045, 0.735356983, 1.0], dtype=torch.float64),
                                   atol=1e-6, rtol=0)
        assert srgb_to_linear(torch.tensor([0.04045], dtype=torch.float64)).item() == pytest.approx(0.04045 / 12.92)

    def test_dtype_device_numpy_and_grad(self):
        x = torch.rand(4, 3, dtype=torch.float16)
        assert linear_to_srgb(x).dtype == torch.float16
        a = np.linspace(0, 1, 5)
        assert isinstance(srgb_to_linear(a), np.ndarray)
        g = torch.zeros(3, dtype=torch.float64, requires_grad=True)
        linear_to_srgb(g).sum().backward()
        assert torch.isfinite(g.grad).all()
        with pytest.raises(ImageIOError, match="floating"):
            srgb_to_linear(torch.zeros(3, dtype=torch.uint8))


REFERENCES = Path(__file__).parent / "data" / "references"


class TestReferenceFiles:
    """The checked-in Mitsuba references are readable and agree with their index."""

    def test_index_matches_files(self):
        import json

        index = json.loads((REFERENCES / "index.json").read_text())
        assert index["references"], "index.json lists no references"
        for name, rec in index["references"].items():
            path = REFERENCES / rec["file"]
            layers = read_exr(path)
            assert set(layers) == {"color", "stderr"}, name
            for layer in layers.values():
                assert layer.shape == (rec["height"], rec["width"], 3), name
                assert np.isfinite(layer).all() and (layer >= 0).all(), name
            meta = read_exr_metadata(path)
            assert meta["max_depth"] == rec["max_depth"] and meta["spp"] == rec["spp"], name
            assert meta["compression"] == OpenEXR.ZIP_COMPRESSION, name
            assert rec["spp"] == rec["passes"] * rec["spp_per_pass"], name
            assert layers["stderr"].mean() == pytest.approx(rec["mean_stderr"], rel=1e-3), name
