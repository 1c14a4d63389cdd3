"""Real spherical harmonics colours, degrees 0-4, in torch (gsplat 1.4.0's
``spherical_harmonics``; the basis and its signs are the 3DGS / gsplat convention).

This returns the raw SH sum. gsplat's ``rasterization`` then adds 0.5 and clamps at 0
(rendering.py, after its call to ``spherical_harmonics``); our ``rasterization`` does the
same, this function does not.
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

__all__ = ["spherical_harmonics", "sh_basis"]

# Normalisation constants of the real SH basis Y_l^m, listed per band.
_Y0 = 0.2820947917738781
_Y1 = 0.48860251190292
_Y2 = (1.092548430592079, 0.9461746957575601, 0.3153915652525201, 0.5462742152960395)
_Y3 = (0.5900435899266435, 1.445305721320277, 2.285228997322329, 0.4570457994644658,
       1.865881662950577, 1.119528997770346)
_Y4 = (0.6258357354491763, 1.770130769779931, 3.31161143515146, 0.47308734787878,
       4.683325804901025, 2.007139630671868, 1.984313483298443, 1.006230589874905)


def sh_basis(degree: int, dirs: Tensor) -> Tensor:
    """The (degree + 1)^2 basis functions at unit directions.

    Args:
        degree: 0..4.
        dirs: [..., 3] unit vectors.

    Returns:
        [..., (degree + 1)^2], ordered band by band, m = -l..l within a band.
    """
    out = [torch.full_like(dirs[..., 0], _Y0)]
    if degree >= 1:
        x, y, z = dirs.unbind(-1)
        out += [-_Y1 * y, _Y1 * z, -_Y1 * x]
    if degree >= 2:
        z2 = z * z
        # cos(2 phi) and sin(2 phi) terms scaled by sin^2(theta)
        c1, s1 = x * x - y * y, 2.0 * x * y
        y20 = _Y2[1] * z2 - _Y2[2]
        out += [_Y2[3] * s1, -_Y2[0] * z * y, y20, -_Y2[0] * z * x, _Y2[3] * c1]
    if degree >= 3:
        c2, s2 = x * c1 - y * s1, x * s1 + y * c1
        p31 = -_Y3[2] * z2 + _Y3[3]
        y30 = z * (_Y3[4] * z2 - _Y3[5])
        out += [-_Y3[0] * s2, _Y3[1] * z * s1, p31 * y, y30, p31 * x, _Y3[1] * z * c1,
                -_Y3[0] * c2]
    if degree >= 4:
        c3, s3 = x * c2 - y * s2, x * s2 + y * c2
        p41 = z * (-_Y4[4] * z2 + _Y4[5])
        p42 = _Y4[2] * z2 - _Y4[3]
        y40 = _Y4[6] * z * y30 - _Y4[7] * y20
        out += [_Y4[0] * s3, -_Y4[1] * z * s2, p42 * s1, p41 * y, y40, p41 * x, p42 * c1,
                -_Y4[1] * z * c2, _Y4[0] * c3]
    if degree > 4:
        raise ValueError(f"SH degree must be 0..4, got {degree}.")
    return torch.stack(out, dim=-1)


def spherical_harmonics(
    degree: int, dirs: Tensor, coeffs: Tensor, masks: Optional[Tensor] = None
) -> Tensor:
    """Evaluate SH colours along view directions.

    Args:
        degree: SH degree to use, 0..4; only the first (degree + 1)^2 of the B
            coefficients are read (the rest may hold higher, not yet active bands).
        dirs: [..., 3] view directions (Gaussian centre minus camera centre), any length.
        coeffs: [..., B, 3] SH coefficients per colour channel, B >= (degree + 1)^2.
        masks: optional [...] bool; entries where it is False give 0.

    Returns:
        [..., 3] raw SH colour (no +0.5 offset, no clamp).
    """
    if not 0 <= degree <= 4:
        raise ValueError(f"SH degree must be 0..4, got {degree}.")
    n_basis = (degree + 1) ** 2
    if coeffs.dim() < 2 or coeffs.shape[-1] != 3 or coeffs.shape[-2] < n_basis:
        raise ValueError(
            f"coeffs must be [..., B, 3] with B >= (degree + 1)^2 = {n_basis}, got "
            f"{list(coeffs.shape)}."
        )
    if dirs.shape[-1] != 3 or dirs.shape[:-1] != coeffs.shape[:-2]:
        raise ValueError(
            f"dirs must be [..., 3] matching coeffs [..., B, 3]; got dirs {list(dirs.shape)}, "
            f"coeffs {list(coeffs.shape)}."
        )
    if degree > 0:
        norm = dirs.norm(dim=-1, keepdim=True)
        # A zero direction (camera at the Gaussian's centre) has no colour defined; give
        # it the view-independent part instead of NaN.
        dirs = torch.where(norm > 0, dirs / norm.clamp_min(1e-30), torch.zeros_like(dirs))
    basis = sh_basis(degree, dirs)  # [..., n_basis]
    colors = (basis[..., None] * coeffs[..., :n_basis, :]).sum(dim=-2)
    if masks is not None:
        colors = torch.where(masks[..., None], colors, torch.zeros_like(colors))
    return colors
