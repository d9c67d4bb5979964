"""Bitmap textures for spectrum-valued BSDF parameters (Mitsuba's ``bitmap`` texture, RGB only).

.. list-table::
   :header-rows: 1

   * - Parameter
     - Type
     - Description
   * - data
     - ``np.ndarray`` (H, W, 3), (H, W, 1) or (H, W)
     - Linear (already sRGB-decoded) texel values; one channel is broadcast to RGB, a fourth
       (alpha) channel is dropped.
   * - filter_type
     - ``"bilinear"`` | ``"nearest"``
     - Reconstruction filter (Default: ``"bilinear"``).
   * - wrap_mode
     - ``"repeat"`` | ``"clamp"`` | ``"mirror"``
     - Behaviour outside [0, 1]^2 (Default: ``"repeat"``).
   * - to_uv
     - 4x4 (or 3x3) nested list
     - Affine transform of the texture coordinates; as Mitsuba, rows/columns 0, 1 and 3 of a 4x4
       matrix act on ``(u, v, 1)`` (Default: identity).

UV convention: ``uv`` is Mitsuba's surface-interaction ``si.uv`` (what the scene loader stores:
OBJ files get ``v -> 1 - v`` on load, as in Mitsuba). Row 0 of ``data`` is the top row of the
image and sits at ``v = 0``: texel column ``x = u W``, row ``y = v H``; bilinear filtering puts
texel centres at ``+0.5``. This is exactly what Mitsuba's ``bitmap.eval(si)`` computes (checked
in ``tests/test_materials.py``); in terms of the file's ``v`` it is row ``(1 - v_file) H``.
"""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["BitmapTexture", "MeshAttributeTexture", "FILTERS", "WRAP_MODES"]

FILTERS = ("bilinear", "nearest")
WRAP_MODES = ("repeat", "clamp", "mirror")

#: Rec. 709 luminance weights, as Mitsuba's ``luminance()`` (used for the texture mean).
_LUMINANCE = (0.212671, 0.715160, 0.072169)


class BitmapTexture:
    """A 2D RGB texture on a torch device.

    Args:
        data: (H, W, C) float array, C in {1, 3, 4}, or (H, W). Must be finite (checked by the
            caller, which knows the material and field to name in errors).
        filter_type: one of :data:`FILTERS`.
        wrap_mode: one of :data:`WRAP_MODES`.
        device, dtype: where the texels live.
        to_uv: optional (3, 3) affine matrix acting on ``(u, v, 1)``.

    Attributes:
        data: (H, W, 3) texels.
        mean: mean luminance of the texels (Mitsuba's ``BitmapTexture::mean``), used for the
            plastics' lobe sampling weights.
    """

    def __init__(self, data, filter_type: str = "bilinear", wrap_mode: str = "repeat",
                 device="cpu", dtype=torch.float32, to_uv=None):
        arr = np.asarray(data, dtype=np.float64)
        if arr.ndim == 2:
            arr = arr[..., None]
        if arr.shape[-1] == 4:
            arr = arr[..., :3]
        if arr.shape[-1] == 1:
            arr = np.repeat(arr, 3, axis=-1)
        self.height, self.width = int(arr.shape[0]), int(arr.shape[1])
        self.filter_type = filter_type
        self.wrap_mode = wrap_mode
        self.mean = float((arr @ np.asarray(_LUMINANCE)).mean())
        self.data = torch.as_tensor(arr, dtype=dtype, device=device).contiguous()
        self.to_uv = None if to_uv is None else torch.as_tensor(np.asarray(to_uv, np.float64)[:2], dtype=dtype,
                                                                device=device)

    def to(self, device=None, dtype=None) -> "BitmapTexture":
        out = object.__new__(BitmapTexture)
        out.__dict__.update(self.__dict__)
        out.data = self.data.to(device=device, dtype=dtype or self.data.dtype)
        if self.to_uv is not None:
            out.to_uv = self.to_uv.to(device=device, dtype=dtype or self.data.dtype)
        return out

    def _wrap(self, i: torch.Tensor, n: int) -> torch.Tensor:
        if self.wrap_mode == "clamp":
            return i.clamp(0, n - 1)
        if self.wrap_mode == "mirror":
            i = torch.remainder(i, 2 * n)
            return torch.where(i >= n, 2 * n - 1 - i, i)
        return torch.remainder(i, n)

    def _fetch(self, ix: torch.Tensor, iy: torch.Tensor) -> torch.Tensor:
        flat = self.data.view(-1, 3)
        return flat[self._wrap(iy, self.height) * self.width + self._wrap(ix, self.width)]

    def eval(self, uv: torch.Tensor) -> torch.Tensor:
        """Look up the texture.

        Args:
            uv: (N, 2) texture coordinates (non-finite values are treated as 0).

        Returns:
            (N, 3) texel values in the texture's dtype.
        """
        uv = uv.to(self.data.dtype)
        if self.to_uv is not None:
            uv = uv @ self.to_uv[:, :2].T + self.to_uv[:, 2]
        uv = torch.nan_to_num(uv, nan=0.0, posinf=0.0, neginf=0.0).clamp(-1e6, 1e6)
        x = uv[:, 0] * self.width
        y = uv[:, 1] * self.height
        if self.filter_type == "nearest":
            return self._fetch(torch.floor(x).long(), torch.floor(y).long())
        # Bilinear, texel centres at +0.5
        x = x - 0.5
        y = y - 0.5
        x0 = torch.floor(x)
        y0 = torch.floor(y)
        fx = (x - x0)[:, None]
        fy = (y - y0)[:, None]
        ix, iy = x0.long(), y0.long()
        v00, v10 = self._fetch(ix, iy), self._fetch(ix + 1, iy)
        v01, v11 = self._fetch(ix, iy + 1), self._fetch(ix + 1, iy + 1)
        return (v00 * (1 - fx) + v10 * fx) * (1 - fy) + (v01 * (1 - fx) + v11 * fx) * fy

    def eval_grad(self, uv: torch.Tensor) -> torch.Tensor:
        """Gradient ``(d/du, d/dv)`` of the texture's luminance (Mitsuba's ``eval_1_grad``, used by ``bumpmap``).

        The exact derivative of the bilinear interpolant inside the texel cell (zero for nearest
        filtering, as Mitsuba). With ``f_ab`` the luminance of the four texels and ``(fx, fy)`` the
        cell fractions: ``df/dx = (1 - fy)(f10 - f00) + fy (f11 - f01)``, ``df/dy = (1 - fx)(f01 - f00)
        + fx (f11 - f10)``, in texels; chained through ``to_uv`` by its transposed 2x2 part and scaled
        by the resolution ``(W, H)`` after that mix, exactly as Mitsuba orders it (the same as the
        chain rule whenever ``to_uv`` has no shear between u and v, or the texture is square).

        Args:
            uv: (N, 2) texture coordinates (non-finite values are treated as 0).

        Returns:
            (N, 2) gradient in the texture's dtype.
        """
        uv = uv.to(self.data.dtype)
        if self.filter_type == "nearest":
            return torch.zeros_like(uv)
        if self.to_uv is not None:
            uv = uv @ self.to_uv[:, :2].T + self.to_uv[:, 2]
        uv = torch.nan_to_num(uv, nan=0.0, posinf=0.0, neginf=0.0).clamp(-1e6, 1e6)
        x = uv[:, 0] * self.width - 0.5
        y = uv[:, 1] * self.height - 0.5
        x0, y0 = torch.floor(x), torch.floor(y)
        fx, fy = x - x0, y - y0
        ix, iy = x0.long(), y0.long()
        lum = torch.tensor(_LUMINANCE, dtype=self.data.dtype, device=self.data.device)
        f00, f10 = self._fetch(ix, iy) @ lum, self._fetch(ix + 1, iy) @ lum
        f01, f11 = self._fetch(ix, iy + 1) @ lum, self._fetch(ix + 1, iy + 1) @ lum
        dfx = (1 - fy) * (f10 - f00) + fy * (f11 - f01)
        dfy = (1 - fx) * (f01 - f00) + fx * (f11 - f10)
        if self.to_uv is not None:
            a = self.to_uv
            dfx, dfy = a[0, 0] * dfx + a[1, 0] * dfy, a[0, 1] * dfx + a[1, 1] * dfy
        return torch.stack([dfx * self.width, dfy * self.height], dim=-1)


class MeshAttributeTexture:
    """Mitsuba's ``mesh_attribute`` texture: ``scale`` times the hit's mesh attribute ``name``.

    The attribute is interpolated with the barycentrics (``vertex_*``) or constant per triangle
    (``face_*``) by :class:`~torch_restcv.tracing.surface.SceneGeometry` (``SurfaceInteraction.
    attributes``); this texture only scales it. One-channel attributes arrive as three equal channels.
    """

    def __init__(self, name: str, scale: float = 1.0):
        self.name, self.scale = name, float(scale)

    def eval_attributes(self, attributes: dict | None, lanes: torch.Tensor) -> torch.Tensor:
        """(M, 3) values at rows ``lanes`` (M,) of ``attributes`` (``{name: (N, 3)}``)."""
        if attributes is None or self.name not in attributes:
            raise ValueError(f"mesh_attribute texture '{self.name}': the hits carry no such attribute "
                             "(gather needs the interaction's attributes: use MaterialTable.at(si))")
        return attributes[self.name].index_select(0, lanes) * self.scale
