"""Image I/O: multi-layer EXR (OpenEXR), PFM (read), tone-mapped PNG previews, sRGB transfer functions, atomic writes.

    from torch_restcv.io import write_exr, read_exr, write_png
    write_exr("out/f0000.exr", {"color": frame.color, **frame.aovs})   # color.R/G/B + plain R/G/B, ...
    layers = read_exr("out/f0000.exr")                                  # {"color": (H, W, 3), ...}
    write_png("out/f0000.png", frame.color, exposure=0.0, method="aces")
"""
from .atomic import atomic_path, atomic_write
from .color import linear_to_srgb, srgb_to_linear
from .errors import ImageIOError
from .exr import read_exr, read_exr_metadata, write_exr
from .pfm import read_pfm
from .png import tonemap, write_png

__all__ = [
    "write_exr", "read_exr", "read_exr_metadata", "read_pfm", "write_png", "tonemap", "srgb_to_linear",
    "linear_to_srgb", "atomic_write", "atomic_path", "ImageIOError",
]
