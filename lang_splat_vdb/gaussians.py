"""Gaussian splatting scenes as splatfacto holds them, and the standard 3DGS PLY file.

A scene is N anisotropic 3D Gaussians in the capture frame (metres):

- ``means``     [N, 3]  centres.
- ``quats``     [N, 4]  rotations as quaternions (w, x, y, z). Unit length is expected;
  rasterisers normalise, so any non-zero length is accepted.
- ``scales``    [N, 3]  standard deviations along the Gaussian's own axes, linear (already
  exp'd), > 0.
- ``opacities`` [N]     in [0, 1] (already sigmoid'ed).
- ``sh``        [N, B, 3] spherical-harmonic colour coefficients, B = (degree + 1) ** 2;
  band 0 is the DC term, colour = 0.5 + SH_C0 * sh[:, 0] for degree 0.

The PLY layout is the one the original 3D Gaussian Splatting code writes and that other
splat viewers (SuperSplat, antimatter15/splat, nerfstudio's ``ns-export gaussian-splat``)
open: one ``vertex`` element, binary little-endian float32 properties in the order
``x y z nx ny nz f_dc_0..2 f_rest_0..(3*(B-1)-1) opacity scale_0..2 rot_0..3``, with
scales stored as log, opacity as logit and ``f_rest`` channel-major (all red coefficients of
bands 1.., then green, then blue).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Union

import numpy as np
import torch
from torch import Tensor

SH_C0 = 0.28209479177387814
"""Band-0 spherical-harmonic constant: colour = 0.5 + SH_C0 * dc."""

# logit(1) is infinite: opacities are pulled this far inside (0, 1) before writing.
_OPACITY_EPS = 1e-6

PathLike = Union[str, os.PathLike]


def rgb_to_sh_dc(rgb: Tensor) -> Tensor:
    """Band-0 SH coefficient [..., 3] that renders as colour ``rgb`` [..., 3] (0..1)."""
    return (rgb - 0.5) / SH_C0


def sh_dc_to_rgb(dc: Tensor) -> Tensor:
    """Colour [..., 3] (unclamped) of the band-0 SH coefficient ``dc`` [..., 3]."""
    return 0.5 + SH_C0 * dc


def quats_from_rotmats(rotmats: Tensor) -> Tensor:
    """Unit quaternions (w, x, y, z) [..., 4] of rotation matrices [..., 3, 3].

    Picks, per matrix, the largest of the four candidate denominators (Shepperd's method) so
    that rotations near 180 degrees stay accurate; w >= 0 in the output.
    """
    m = rotmats
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # 4 * q_i^2 for i = w, x, y, z.
    four_sq = torch.stack(
        [
            1.0 + m00 + m11 + m22,
            1.0 + m00 - m11 - m22,
            1.0 - m00 + m11 - m22,
            1.0 - m00 - m11 + m22,
        ],
        dim=-1,
    )
    # Each row: the quaternion scaled by 4 * q_i, for the choice of i.
    candidates = torch.stack(
        [
            torch.stack([four_sq[..., 0], m21 - m12, m02 - m20, m10 - m01], dim=-1),
            torch.stack([m21 - m12, four_sq[..., 1], m10 + m01, m02 + m20], dim=-1),
            torch.stack([m02 - m20, m10 + m01, four_sq[..., 2], m12 + m21], dim=-1),
            torch.stack([m10 - m01, m20 + m02, m21 + m12, four_sq[..., 3]], dim=-1),
        ],
        dim=-2,
    )
    best = four_sq.argmax(dim=-1)
    q = torch.gather(candidates, -2, best[..., None, None].expand(*best.shape, 1, 4))[..., 0, :]
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def rotmats_from_quats(quats: Tensor) -> Tensor:
    """Rotation matrices [..., 3, 3] of quaternions (w, x, y, z) [..., 4] (normalised here)."""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        dim=-2,
    )


def _as_float32(name: str, value) -> Tensor:
    if isinstance(value, Tensor):
        return value if value.dtype == torch.float32 else value.to(torch.float32)
    try:
        return torch.as_tensor(np.asarray(value), dtype=torch.float32)
    except (TypeError, ValueError) as err:
        raise ValueError(f"Gaussians.{name} must be a float tensor or array; got {type(value).__name__}") from err


@dataclass
class Gaussians:
    """N 3D Gaussians in the capture frame, as splatfacto passes them to gsplat.

    Attributes (torch float32, one device):
        means: [N, 3] centres, metres.
        quats: [N, 4] rotations (w, x, y, z); unit length expected, any non-zero accepted.
        scales: [N, 3] linear standard deviations along the Gaussian's axes, metres, > 0.
        opacities: [N] in [0, 1].
        sh: [N, B, 3] SH colour coefficients, B = (sh_degree + 1) ** 2 (B = 1: DC only).

    Arrays are converted to float32 tensors on construction and every field is checked
    (shapes, one N, finite values, ranges), so a bad checkpoint fails here with a message
    rather than deep inside a rasteriser.
    """

    means: Tensor
    quats: Tensor
    scales: Tensor
    opacities: Tensor
    sh: Tensor

    def __post_init__(self) -> None:
        for f in fields(self):
            setattr(self, f.name, _as_float32(f.name, getattr(self, f.name)))
        self.validate()

    # ------------------------------------------------------------------ checks
    def validate(self) -> None:
        """Raise ValueError naming the field, its value and the fix if anything is malformed."""
        if self.means.ndim != 2 or self.means.shape[1] != 3:
            raise ValueError(f"Gaussians.means must be [N, 3]; got {list(self.means.shape)}")
        n = self.means.shape[0]
        expected = {"quats": (n, 4), "scales": (n, 3), "opacities": (n,)}
        for name, shape in expected.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise ValueError(
                    f"Gaussians.{name} must be {list(shape)} to match means [N={n}, 3]; got {list(got)}"
                )
        if self.sh.ndim != 3 or self.sh.shape[0] != n or self.sh.shape[2] != 3:
            raise ValueError(
                f"Gaussians.sh must be [N={n}, B, 3] with B = (degree + 1) ** 2; got {list(self.sh.shape)}"
                " (for plain RGB colours use Gaussians.from_rgb)"
            )
        b = self.sh.shape[1]
        if math.isqrt(b) ** 2 != b:
            raise ValueError(
                f"Gaussians.sh has B = {b} coefficients per channel; B must be (degree + 1) ** 2 "
                "(1, 4, 9, 16 for degrees 0..3)"
            )
        devices = {f.name: getattr(self, f.name).device for f in fields(self)}
        if len(set(devices.values())) > 1:
            raise ValueError(f"Gaussians fields are on different devices: {devices}; move them with .to(device)")
        for f in fields(self):
            t = getattr(self, f.name)
            bad = ~torch.isfinite(t)
            if bool(bad.any()):
                rows = bad.reshape(n, -1).any(dim=1).nonzero()[:5, 0].tolist()
                raise ValueError(
                    f"Gaussians.{f.name} has {int(bad.sum())} NaN or infinite values (first Gaussians: {rows});"
                    " remove or fix those Gaussians (e.g. g.subset(mask)) before using the scene"
                )
        if n and bool((self.scales <= 0).any()):
            rows = (self.scales <= 0).any(dim=1).nonzero()[:5, 0].tolist()
            raise ValueError(
                f"Gaussians.scales must be > 0 (linear, not log); Gaussians {rows} have "
                f"{self.scales[rows].tolist()}. If these are log scales, pass scales.exp()"
            )
        if n and bool(((self.opacities < 0) | (self.opacities > 1)).any()):
            lo, hi = float(self.opacities.min()), float(self.opacities.max())
            raise ValueError(
                f"Gaussians.opacities must lie in [0, 1]; got range [{lo:.4g}, {hi:.4g}]. "
                "If these are logits, pass opacities.sigmoid()"
            )
        if n and bool((self.quats.norm(dim=1) < 1e-12).any()):
            rows = (self.quats.norm(dim=1) < 1e-12).nonzero()[:5, 0].tolist()
            raise ValueError(f"Gaussians.quats has zero-length quaternions at Gaussians {rows}")

    # ------------------------------------------------------------- properties
    @property
    def n(self) -> int:
        """Number of Gaussians N."""
        return int(self.means.shape[0])

    def __len__(self) -> int:
        return self.n

    @property
    def sh_degree(self) -> int:
        """SH degree d, where sh has (d + 1) ** 2 coefficients per channel."""
        return math.isqrt(int(self.sh.shape[1])) - 1

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def rgb(self) -> Tensor:
        """View-independent colour [N, 3] in [0, 1] from the DC band (clamped)."""
        return sh_dc_to_rgb(self.sh[:, 0]).clamp(0.0, 1.0)

    # ------------------------------------------------------------ constructors
    @classmethod
    def from_rgb(cls, means, quats, scales, opacities, rgb, sh_degree: int = 0) -> "Gaussians":
        """Gaussians whose colour is ``rgb`` [N, 3] (0..1) from every direction.

        Higher SH bands (``sh_degree`` > 0) are zero, as a freshly initialised splatfacto has.
        """
        rgb = _as_float32("rgb", rgb)
        if rgb.ndim != 2 or rgb.shape[1] != 3:
            raise ValueError(f"rgb must be [N, 3]; got {list(rgb.shape)}")
        if sh_degree < 0:
            raise ValueError(f"sh_degree must be >= 0; got {sh_degree}")
        sh = torch.zeros(rgb.shape[0], (sh_degree + 1) ** 2, 3, dtype=torch.float32, device=rgb.device)
        sh[:, 0] = rgb_to_sh_dc(rgb)
        return cls(means=means, quats=quats, scales=scales, opacities=opacities, sh=sh)

    @classmethod
    def concatenate(cls, parts: "list[Gaussians]") -> "Gaussians":
        """One scene made of ``parts`` in order (ids of part k follow those of part k-1)."""
        if not parts:
            raise ValueError("Gaussians.concatenate needs at least one part")
        degrees = {p.sh_degree for p in parts}
        if len(degrees) > 1:
            raise ValueError(f"cannot concatenate Gaussians of different SH degrees {sorted(degrees)}")
        return cls(**{f.name: torch.cat([getattr(p, f.name) for p in parts]) for f in fields(cls)})

    # -------------------------------------------------------------- transforms
    def to(self, device) -> "Gaussians":
        """The same Gaussians on ``device``."""
        return Gaussians(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    def subset(self, ids) -> "Gaussians":
        """Gaussians selected by ``ids``: int indices [M] (in that order) or a bool mask [N]."""
        ids = torch.as_tensor(ids, device=self.device)
        if ids.dtype == torch.bool:
            if ids.shape != (self.n,):
                raise ValueError(f"a boolean mask for subset must be [N={self.n}]; got {list(ids.shape)}")
        elif ids.dtype.is_floating_point or ids.ndim != 1:
            raise ValueError(
                f"subset ids must be 1-D integer indices or a bool mask; got {ids.dtype} {list(ids.shape)}"
            )
        elif ids.numel() and (int(ids.min()) < -self.n or int(ids.max()) >= self.n):
            raise ValueError(f"subset ids must lie in [0, {self.n}); got range [{int(ids.min())}, {int(ids.max())}]")
        return Gaussians(**{f.name: getattr(self, f.name)[ids] for f in fields(self)})

    # -------------------------------------------------------------------- PLY
    def write_ply(self, path: PathLike) -> Path:
        """Write the standard 3DGS PLY (see module docstring) and return its path.

        Opacities are clamped to [1e-6, 1 - 1e-6] before the logit so that fully opaque or
        transparent Gaussians stay finite in the file.
        """
        path = Path(path)
        n, b = self.n, self.sh.shape[1]
        names = _ply_property_names(b)
        sh = self.sh.detach().cpu().numpy()
        columns = [
            self.means.detach().cpu().numpy(),
            np.zeros((n, 3), np.float32),  # normals: unused by splat viewers, kept for the layout
            sh[:, 0, :],
            # channel-major: [N, B-1, 3] -> [N, 3, B-1] -> f_rest_{c * (B-1) + k}
            sh[:, 1:, :].transpose(0, 2, 1).reshape(n, 3 * (b - 1)),
            torch.logit(self.opacities.detach().cpu().clamp(_OPACITY_EPS, 1.0 - _OPACITY_EPS).double())
            .numpy()[:, None],
            np.log(self.scales.detach().cpu().numpy()),
            self.quats.detach().cpu().numpy(),
        ]
        data = np.ascontiguousarray(np.concatenate(columns, axis=1), dtype="<f4")
        assert data.shape[1] == len(names)
        header = "ply\nformat binary_little_endian 1.0\n"
        header += f"element vertex {n}\n"
        header += "".join(f"property float {name}\n" for name in names)
        header += "end_header\n"
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as fh:
            fh.write(header.encode("ascii"))
            fh.write(data.tobytes())
        return path

    @classmethod
    def read_ply(cls, path: PathLike) -> "Gaussians":
        """Read a 3DGS PLY (ours, the original code's, nerfstudio's export, ...).

        Property order and numeric types are taken from the header; any extra vertex
        properties are ignored. The SH degree follows from the number of ``f_rest_*``.
        """
        path = Path(path)
        vertex = read_ply_vertices(path)
        required = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"]
        required += [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)]
        missing = [name for name in required if name not in vertex]
        if missing:
            raise ValueError(
                f"{path} is not a 3D Gaussian Splatting PLY: vertex properties {missing} are missing "
                f"(found {list(vertex)[:12]}...). A plain point cloud cannot be read as Gaussians."
            )
        n_rest = sum(1 for name in vertex if name.startswith("f_rest_"))
        b = n_rest // 3 + 1
        if n_rest % 3 or math.isqrt(b) ** 2 != b:
            raise ValueError(
                f"{path} has {n_rest} f_rest_* properties; expected 3 * ((degree + 1) ** 2 - 1) "
                "(0, 9, 24 or 45 for degrees 0..3)"
            )

        def col(name: str) -> np.ndarray:
            return vertex[name].astype(np.float32)

        n = len(vertex["x"])
        means = np.stack([col("x"), col("y"), col("z")], axis=1)
        dc = np.stack([col(f"f_dc_{c}") for c in range(3)], axis=1)
        rest = np.stack([col(f"f_rest_{i}") for i in range(n_rest)], axis=1) if n_rest else np.zeros((n, 0))
        sh = np.concatenate([dc[:, None, :], rest.reshape(n, 3, b - 1).transpose(0, 2, 1)], axis=1)
        opacities = 1.0 / (1.0 + np.exp(-col("opacity").astype(np.float64)))
        scales = np.exp(np.stack([col(f"scale_{i}") for i in range(3)], axis=1))
        quats = np.stack([col(f"rot_{i}") for i in range(4)], axis=1)
        try:
            return cls(means=means, quats=quats, scales=scales, opacities=opacities, sh=sh)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from err


def _ply_property_names(b: int) -> list[str]:
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * (b - 1))]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    return names


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def read_ply_vertices(path: PathLike) -> dict[str, np.ndarray]:
    """The ``vertex`` element of a binary PLY file as {property name: array [N]}.

    Handles little- and big-endian binary files whose vertex element comes first and has
    scalar properties only (3DGS scenes, point clouds such as nerfstudio's sparse_pc.ply).
    """
    path = Path(path)
    with open(path, "rb") as fh:
        if fh.readline().strip() != b"ply":
            raise ValueError(f"{path} is not a PLY file (it does not start with 'ply')")
        fmt, elements, current = None, [], None
        while True:
            line = fh.readline()
            if not line:
                raise ValueError(f"{path}: PLY header has no end_header line")
            words = line.decode("ascii", errors="replace").split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "end_header":
                break
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                current = (words[1], int(words[2]), [])
                elements.append(current)
            elif words[0] == "property":
                if current is None:
                    raise ValueError(f"{path}: PLY property before any element")
                if words[1] == "list":
                    current[2].append((words[-1], None))
                else:
                    if words[1] not in _PLY_TYPES:
                        raise ValueError(f"{path}: unknown PLY property type {words[1]!r}")
                    current[2].append((words[2], _PLY_TYPES[words[1]]))
        endian = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt)
        if endian is None:
            raise ValueError(f"{path}: PLY format {fmt!r} is not supported; save it as binary_little_endian")
        if not elements or elements[0][0] != "vertex":
            raise ValueError(f"{path}: the first PLY element must be 'vertex'; got {[e[0] for e in elements]}")
        _, count, props = elements[0]
        if any(t is None for _, t in props):
            raise ValueError(f"{path}: list properties in the vertex element are not supported")
        dtype = np.dtype([(name, endian + t) for name, t in props])
        raw = fh.read(count * dtype.itemsize)
        if len(raw) < count * dtype.itemsize:
            raise ValueError(
                f"{path} is truncated: header says {count} vertices ({count * dtype.itemsize} bytes), "
                f"file has {len(raw)} bytes of data"
            )
        data = np.frombuffer(raw, dtype=dtype, count=count)
    return {name: data[name] for name, _ in props}


def write_point_cloud_ply(path: PathLike, points, colors) -> Path:
    """Write a coloured point cloud as nerfstudio's ``sparse_pc.ply``.

    The properties of nerfstudio's ``create_ply_from_colmap`` (``float x, y, z``, ``uchar red,
    green, blue``), stored binary little-endian rather than ASCII (open3d reads both).

    Args:
        points: [P, 3] positions (metres).
        colors: [P, 3] uint8 colours, or floats in [0, 1].
    """
    pts = np.asarray(points.cpu() if isinstance(points, Tensor) else points, dtype="<f4")
    col = np.asarray(colors.cpu() if isinstance(colors, Tensor) else colors)
    if pts.ndim != 2 or pts.shape[1] != 3 or col.shape != pts.shape:
        raise ValueError(f"points and colors must both be [P, 3]; got {list(pts.shape)} and {list(col.shape)}")
    if col.dtype != np.uint8:
        col = np.clip(np.round(col.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    data = np.empty(len(pts), dtype=dtype)
    data["x"], data["y"], data["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    data["red"], data["green"], data["blue"] = col[:, 0], col[:, 1], col[:, 2]
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(pts)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        "end_header\n"
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(data.tobytes())
    return path
