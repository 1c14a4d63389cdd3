"""EWA projection of 3D Gaussians into pinhole cameras, in torch.

Follows gsplat 1.4.0's ``fully_fused_projection`` (packed=False, pinhole camera):
the same Jacobian with its clamp of x/z and y/z to 1.3x the field of view, the same
``eps2d`` blur, the same 3-sigma radius and the same culling rules, so that the
outputs can be fed to gsplat's rasteriser or to ours interchangeably.

Frames: ``viewmats`` map world to camera coordinates with OpenCV axes (x right,
y down, z forward); pixel (u, v) has its centre at (u + 0.5, v + 0.5).
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import torch
from torch import Tensor

__all__ = ["Projection", "project_gaussians", "quat_scale_to_covar"]


class Projection(NamedTuple):
    """Gaussians as seen by C cameras. Entries with ``radii == 0`` are culled and
    hold zeros in every other field."""

    means2d: Tensor  # [C, N, 2] pixel coordinates of the centres
    conics: Tensor  # [C, N, 3] (a, b, c): inverse 2D covariance [[a, b], [b, c]]
    depths: Tensor  # [C, N] camera-space z
    radii: Tensor  # [C, N] int32, 3-sigma extent in pixels, 0 = culled
    compensations: Tensor  # [C, N] sqrt(det(cov2d) / det(cov2d + eps2d I)), antialiasing


def quat_scale_to_covar(quats: Tensor, scales: Tensor) -> Tensor:
    """World-frame covariances R S S^T R^T.

    Args:
        quats: [N, 4] rotations as (w, x, y, z); need not be normalised.
        scales: [N, 3] standard deviations along the rotated axes (already exp'd).

    Returns:
        [N, 3, 3] covariances.
    """
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    # Rotation matrix of a unit quaternion, rows of R.
    R = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*quats.shape[:-1], 3, 3)
    M = R * scales[..., None, :]  # R @ diag(s)
    return M @ M.transpose(-1, -2)


def project_gaussians(
    means: Tensor,
    quats: Optional[Tensor],
    scales: Optional[Tensor],
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    radius_clip: float = 0.0,
    covars: Optional[Tensor] = None,
) -> Projection:
    """Project N Gaussians into C pinhole cameras (EWA splatting, as gsplat 1.4.0).

    Args:
        means: [N, 3] centres, world frame.
        quats: [N, 4] (w, x, y, z), normalised here. Ignored when ``covars`` is given.
        scales: [N, 3] (already exp'd). Ignored when ``covars`` is given.
        viewmats: [C, 4, 4] world-to-camera transforms (OpenCV axes).
        Ks: [C, 3, 3] pinhole intrinsics (fx, fy, cx, cy used).
        width, height: image size in pixels.
        near_plane, far_plane: Gaussians whose centre has z outside [near, far] are culled.
        eps2d: added to the diagonal of each 2D covariance (a blur of about one pixel
            that keeps tiny Gaussians visible).
        radius_clip: Gaussians whose radius is <= this many pixels are culled.
        covars: optional [N, 3, 3] world-frame covariances instead of quats/scales.

    Returns:
        :class:`Projection` with means2d [C, N, 2], conics [C, N, 3], depths [C, N],
        radii [C, N] int32, compensations [C, N]. Differentiable w.r.t. means, quats,
        scales (or covars) and viewmats; radii are not.
    """
    if covars is None:
        covars = quat_scale_to_covar(quats, scales)  # [N, 3, 3]
    R = viewmats[:, :3, :3]  # [C, 3, 3]
    t = viewmats[:, :3, 3]  # [C, 3]
    means_c = torch.einsum("cij,nj->cni", R, means) + t[:, None, :]  # [C, N, 3]
    covars_c = torch.einsum("cij,njk,clk->cnil", R, covars, R)  # [C, N, 3, 3]

    x, y, z = means_c.unbind(-1)
    # gsplat culls z < near and z > far (a centre exactly on a plane is kept).
    depth_ok = (z >= near_plane) & (z <= far_plane)
    # Culled entries go through the same maths with a harmless depth so that neither
    # the forward values nor the gradients (0 * inf) turn into NaN.
    z_safe = torch.where(depth_ok, z, torch.ones_like(z))

    fx = Ks[:, 0, 0, None]
    fy = Ks[:, 1, 1, None]
    cx = Ks[:, 0, 2, None]
    cy = Ks[:, 1, 2, None]
    # Clamp x/z and y/z to the image's view frustum widened by 30% of the half field of
    # view on each side, as gsplat does: it keeps the Jacobian of Gaussians far outside
    # the image from blowing up their 2D footprint.
    tan_fovx = 0.5 * width / fx
    tan_fovy = 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + 0.3 * tan_fovx
    lim_x_neg = cx / fx + 0.3 * tan_fovx
    lim_y_pos = (height - cy) / fy + 0.3 * tan_fovy
    lim_y_neg = cy / fy + 0.3 * tan_fovy
    rz = 1.0 / z_safe
    tx = z_safe * torch.minimum(lim_x_pos, torch.maximum(-lim_x_neg, x * rz))
    ty = z_safe * torch.minimum(lim_y_pos, torch.maximum(-lim_y_neg, y * rz))

    zeros = torch.zeros_like(z_safe)
    rz2 = rz * rz
    J = torch.stack(
        [fx * rz, zeros, -fx * tx * rz2, zeros, fy * rz, -fy * ty * rz2], dim=-1
    ).reshape(*z.shape, 2, 3)  # [C, N, 2, 3]
    cov2d = J @ covars_c @ J.transpose(-1, -2)  # [C, N, 2, 2]
    means2d = torch.stack([fx * x * rz + cx, fy * y * rz + cy], dim=-1)  # [C, N, 2]

    a = cov2d[..., 0, 0]
    b = cov2d[..., 0, 1]
    c = cov2d[..., 1, 1]
    det_orig = a * c - b * b
    a = a + eps2d
    c = c + eps2d
    det = a * c - b * b
    det_ok = det > 0
    det_safe = torch.where(det_ok, det, torch.ones_like(det))
    ratio = det_orig / det_safe
    ratio_ok = ratio > 0
    compensations = torch.where(
        ratio_ok, torch.sqrt(torch.where(ratio_ok, ratio, torch.ones_like(ratio))), zeros
    )
    conics = torch.stack([c / det_safe, -b / det_safe, a / det_safe], dim=-1)

    with torch.no_grad():
        # 3 sigma along the major axis of the blurred covariance; the 0.01 floor on the
        # discriminant is gsplat's.
        half_trace = 0.5 * (a + c)
        v1 = half_trace + torch.sqrt(torch.clamp(half_trace * half_trace - det, min=0.01))
        radius = torch.ceil(3.0 * torch.sqrt(v1))
        mx, my = means2d.unbind(-1)
        on_image = (
            (mx + radius > 0) & (mx - radius < width) & (my + radius > 0) & (my - radius < height)
        )
        keep = depth_ok & det_ok & (radius > radius_clip) & on_image
        radii = torch.where(keep, radius, torch.zeros_like(radius)).to(torch.int32)

    keep_f = keep[..., None]
    return Projection(
        means2d=torch.where(keep_f, means2d, torch.zeros_like(means2d)),
        conics=torch.where(keep_f, conics, torch.zeros_like(conics)),
        depths=torch.where(keep, z, zeros),
        radii=radii,
        compensations=torch.where(keep, compensations, zeros),
    )


def check_cameras(viewmats: Tensor, Ks: Tensor, width, height) -> int:
    """Validate camera tensors and the image size; returns C. Raises ValueError."""
    if not isinstance(viewmats, Tensor) or viewmats.dim() != 3 or viewmats.shape[1:] != (4, 4):
        shape = tuple(viewmats.shape) if isinstance(viewmats, Tensor) else type(viewmats).__name__
        raise ValueError(
            f"viewmats must be a [C, 4, 4] tensor of world-to-camera matrices, got {shape}; "
            "for a single camera use viewmat[None]."
        )
    if not isinstance(Ks, Tensor) or Ks.dim() != 3 or Ks.shape[1:] != (3, 3):
        shape = tuple(Ks.shape) if isinstance(Ks, Tensor) else type(Ks).__name__
        raise ValueError(
            f"Ks must be a [C, 3, 3] tensor of pinhole intrinsics, got {shape}; "
            "for a single camera use K[None]."
        )
    if Ks.shape[0] != viewmats.shape[0]:
        raise ValueError(
            f"viewmats and Ks must describe the same cameras: {viewmats.shape[0]} viewmats "
            f"vs {Ks.shape[0]} Ks."
        )
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int (pixels), got {value!r}.")
    for name, value in (("viewmats", viewmats), ("Ks", Ks)):
        if not value.is_floating_point():
            raise ValueError(f"{name} must be a floating-point tensor, got {value.dtype}.")
        _check_finite(name, value)
    fx, fy = Ks[:, 0, 0], Ks[:, 1, 1]
    if not bool(((fx > 0) & (fy > 0)).all()):
        raise ValueError(
            f"Ks must have positive focal lengths fx, fy; got fx={fx.tolist()}, fy={fy.tolist()}."
        )
    return int(viewmats.shape[0])


def check_gaussians(
    means: Tensor,
    quats: Optional[Tensor],
    scales: Optional[Tensor],
    opacities: Tensor,
    covars: Optional[Tensor] = None,
    strict_ranges: bool = False,
) -> int:
    """Validate Gaussian parameter tensors; returns N. Raises ValueError.

    ``strict_ranges`` also rejects negative scales and opacities outside [0, 1], the
    usual sign of passing splatfacto's raw log-scales or opacity logits.
    """
    if not isinstance(means, Tensor) or means.dim() != 2 or means.shape[1] != 3:
        shape = tuple(means.shape) if isinstance(means, Tensor) else type(means).__name__
        raise ValueError(f"means must be an [N, 3] tensor, got {shape}.")
    N = means.shape[0]
    expected = {"means": (means, (N, 3)), "opacities": (opacities, (N,))}
    if covars is None:
        expected["quats"] = (quats, (N, 4))
        expected["scales"] = (scales, (N, 3))
    else:
        expected["covars"] = (covars, (N, 3, 3))
    for name, (value, shape) in expected.items():
        if not isinstance(value, Tensor):
            raise ValueError(
                f"{name} must be a tensor of shape {list(shape)}, got {type(value).__name__}."
            )
        if tuple(value.shape) != shape:
            hint = " (squeeze the last axis of [N, 1] opacities)" if name == "opacities" else ""
            raise ValueError(
                f"{name} must have shape {list(shape)} for N={N} Gaussians, got "
                f"{list(value.shape)}{hint}."
            )
        if not value.is_floating_point():
            raise ValueError(f"{name} must be a floating-point tensor, got {value.dtype}.")
        if value.device != means.device:
            raise ValueError(
                f"{name} is on {value.device} but means is on {means.device}; move them together."
            )
        _check_finite(name, value)
    if covars is None and N:
        qn = quats.norm(dim=-1)
        if bool((qn == 0).any()):
            bad = torch.nonzero(qn == 0).flatten()[:5].tolist()
            raise ValueError(
                f"quats must be non-zero quaternions; zero-length at Gaussian indices {bad}."
            )
    if strict_ranges and N:
        if covars is None and bool((scales < 0).any()):
            raise ValueError(
                f"scales must be >= 0 (standard deviations, already exp'd); min is "
                f"{scales.min().item():.4g}. Pass torch.exp(log_scales)."
            )
        if bool(((opacities < 0) | (opacities > 1)).any()):
            raise ValueError(
                f"opacities must lie in [0, 1] (already sigmoid'ed); got range "
                f"[{opacities.min().item():.4g}, {opacities.max().item():.4g}]. "
                "Pass torch.sigmoid(opacity_logits)."
            )
    return N


def _check_finite(name: str, value: Tensor) -> None:
    finite = torch.isfinite(value)
    if not bool(finite.all()):
        bad = (~finite).reshape(value.shape[0], -1).any(-1) if value.dim() else ~finite
        idx = torch.nonzero(bad).flatten()[:5].tolist()
        raise ValueError(
            f"{name} contains NaN or inf (first bad rows: {idx}); fix or drop those "
            "entries before rendering."
        )
