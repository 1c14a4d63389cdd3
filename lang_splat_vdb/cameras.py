"""Pinhole cameras as gsplat takes them, and nerfstudio's transforms.json.

Two conventions meet here:

- gsplat / this project: ``viewmats`` [C, 4, 4] map world -> camera in OpenCV axes
  (x right, y down, z forward); ``Ks`` [C, 3, 3] pinhole intrinsics in pixels, pixel centres
  at (x + 0.5, y + 0.5).
- nerfstudio's transforms.json: ``transform_matrix`` per frame maps camera -> world in
  OpenGL axes (x right, y up, z back), intrinsics ``fl_x fl_y cx cy w h`` at the top level
  (or per frame).

The conversion is the one splatfacto's ``get_viewmat`` applies: flip the y and z columns
of the camera-to-world rotation, then invert. The world frame of transforms.json is the
capture frame (metres); nerfstudio's dataparser later re-orients and rescales it for
training, and ``dataparser_transforms.json`` records that map.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence, Union

import numpy as np
import torch
from torch import Tensor

PathLike = Union[str, os.PathLike]

# Camera axes OpenCV (x right, y down, z forward) <-> OpenGL (x right, y up, z back): the
# same flip both ways, applied to the columns of a camera-to-world rotation.
_CV_GL_FLIP = torch.tensor([1.0, -1.0, -1.0])

_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")


def _as_float32(name: str, value) -> Tensor:
    if isinstance(value, Tensor):
        return value if value.dtype == torch.float32 else value.to(torch.float32)
    try:
        return torch.as_tensor(np.asarray(value, dtype=np.float64), dtype=torch.float32)
    except (TypeError, ValueError) as err:
        raise ValueError(f"Cameras.{name} must be a float tensor or array; got {type(value).__name__}") from err


def viewmats_from_c2w_opengl(c2w: Tensor) -> Tensor:
    """World->camera OpenCV matrices [C, 4, 4] from camera->world OpenGL poses [C, 3|4, 4]."""
    c2w = torch.as_tensor(c2w, dtype=torch.float64)
    rot = c2w[:, :3, :3] * _CV_GL_FLIP.to(torch.float64)
    t = c2w[:, :3, 3:4]
    viewmats = torch.zeros(c2w.shape[0], 4, 4, dtype=torch.float64)
    viewmats[:, :3, :3] = rot.transpose(1, 2)
    viewmats[:, :3, 3:4] = -rot.transpose(1, 2) @ t
    viewmats[:, 3, 3] = 1.0
    return viewmats.to(torch.float32)


def c2w_opengl_from_viewmats(viewmats: Tensor) -> Tensor:
    """Camera->world OpenGL poses [C, 4, 4] from world->camera OpenCV matrices [C, 4, 4]."""
    v = viewmats.detach().to(torch.float64).cpu()
    rot_t = v[:, :3, :3]
    c2w = torch.zeros_like(v)
    c2w[:, :3, :3] = rot_t.transpose(1, 2) * _CV_GL_FLIP.to(torch.float64)
    c2w[:, :3, 3:4] = -rot_t.transpose(1, 2) @ v[:, :3, 3:4]
    c2w[:, 3, 3] = 1.0
    return c2w


@dataclass
class Cameras:
    """C pinhole cameras sharing one image size.

    Attributes:
        viewmats: [C, 4, 4] float32 world -> camera, OpenCV axes (x right, y down, z forward).
        Ks: [C, 3, 3] float32 intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels.
        width, height: image size in pixels.
        image_names: C names, the frames' ``file_path`` relative to the dataset folder.
        distortion: optional [C, 6] (k1, k2, k3, k4, p1, p2) as nerfstudio orders them; carried
            through transforms.json untouched. Nothing in this project undistorts: images
            with strong distortion should be undistorted first.
    """

    viewmats: Tensor
    Ks: Tensor
    width: int
    height: int
    image_names: list[str] = field(default_factory=list)
    distortion: Optional[Tensor] = None

    def __post_init__(self) -> None:
        self.viewmats = _as_float32("viewmats", self.viewmats)
        self.Ks = _as_float32("Ks", self.Ks)
        if self.distortion is not None:
            self.distortion = _as_float32("distortion", self.distortion)
        self.width, self.height = int(self.width), int(self.height)
        if not self.image_names:
            self.image_names = [f"images/frame_{i + 1:05d}.png" for i in range(self.viewmats.shape[0])]
        self.image_names = [str(name) for name in self.image_names]
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming what is malformed, its value, and the fix."""
        v, k = self.viewmats, self.Ks
        if v.ndim != 3 or v.shape[1:] != (4, 4):
            raise ValueError(f"Cameras.viewmats must be [C, 4, 4] world->camera matrices; got {list(v.shape)}")
        c = v.shape[0]
        if k.shape != (c, 3, 3):
            raise ValueError(f"Cameras.Ks must be [C={c}, 3, 3] to match viewmats; got {list(k.shape)}")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"Cameras image size must be positive; got width={self.width}, height={self.height}")
        if len(self.image_names) != c:
            raise ValueError(f"Cameras has {c} viewmats but {len(self.image_names)} image_names")
        for name, t in (("viewmats", v), ("Ks", k)):
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"Cameras.{name} contains NaN or infinite values")
        bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], device=v.device)
        if c and not bool(torch.allclose(v[:, 3], bottom.expand(c, 4))):
            raise ValueError(
                "Cameras.viewmats must have a last row [0, 0, 0, 1]; "
                f"got {v[:, 3][(v[:, 3] - bottom).abs().amax(1) > 1e-6][0].tolist()}"
            )
        rot = v[:, :3, :3].double()
        err = (rot @ rot.transpose(1, 2) - torch.eye(3, dtype=torch.float64, device=v.device)).abs().amax()
        if c and float(err) > 1e-3:
            raise ValueError(
                f"Cameras.viewmats rotations are not orthonormal (max |R R^T - I| = {float(err):.3g}); "
                "they must be rigid world->camera transforms (scale the scene, not the cameras)"
            )
        if c and not bool(((k[:, 0, 0] > 0) & (k[:, 1, 1] > 0)).all()):
            raise ValueError(f"Cameras.Ks focal lengths must be > 0; got fx={k[:, 0, 0].tolist()}")
        if self.distortion is not None and self.distortion.shape != (c, 6):
            raise ValueError(
                f"Cameras.distortion must be [C={c}, 6] (k1, k2, k3, k4, p1, p2); got {list(self.distortion.shape)}"
            )

    # ---------------------------------------------------------------- basics
    @property
    def n(self) -> int:
        """Number of cameras C."""
        return int(self.viewmats.shape[0])

    def __len__(self) -> int:
        return self.n

    @property
    def c2w(self) -> Tensor:
        """Camera -> world [C, 4, 4], OpenCV axes (the inverse of viewmats)."""
        return torch.linalg.inv(self.viewmats.double()).to(torch.float32)

    @property
    def centers(self) -> Tensor:
        """Camera centres [C, 3] in the world frame."""
        rot = self.viewmats[:, :3, :3]
        return -(rot.transpose(1, 2) @ self.viewmats[:, :3, 3:4])[..., 0]

    def to(self, device) -> "Cameras":
        return Cameras(
            viewmats=self.viewmats.to(device),
            Ks=self.Ks.to(device),
            width=self.width,
            height=self.height,
            image_names=list(self.image_names),
            distortion=None if self.distortion is None else self.distortion.to(device),
        )

    def subset(self, ids: Sequence[int]) -> "Cameras":
        """Cameras ``ids`` (int indices, in that order)."""
        idx = [int(i) for i in ids]
        for i in idx:
            if not -self.n <= i < self.n:
                raise ValueError(f"camera index {i} out of range for {self.n} cameras")
        t = torch.tensor(idx, dtype=torch.long, device=self.viewmats.device)
        return Cameras(
            viewmats=self.viewmats[t],
            Ks=self.Ks[t],
            width=self.width,
            height=self.height,
            image_names=[self.image_names[i] for i in idx],
            distortion=None if self.distortion is None else self.distortion[t],
        )

    # ----------------------------------------------------------- constructors
    @classmethod
    def look_at(
        cls,
        eyes,
        targets,
        up=(0.0, 0.0, 1.0),
        *,
        width: int,
        height: int,
        fov_x_deg: float = 60.0,
        Ks=None,
        image_names: Optional[list[str]] = None,
    ) -> "Cameras":
        """Cameras at ``eyes`` [C, 3] looking at ``targets`` [C, 3] or [3], ``up`` [3] upward.

        Image x points along forward x up (to the right), image y down; the principal point
        is the image centre and fx = fy from ``fov_x_deg`` unless ``Ks`` [C, 3, 3] or [3, 3]
        is given.
        """
        eyes = torch.as_tensor(np.asarray(eyes, dtype=np.float64))
        if eyes.ndim != 2 or eyes.shape[1] != 3:
            raise ValueError(f"look_at eyes must be [C, 3]; got {list(eyes.shape)}")
        c = eyes.shape[0]
        targets = torch.as_tensor(np.asarray(targets, dtype=np.float64)).expand(c, 3)
        up = torch.as_tensor(np.asarray(up, dtype=np.float64)).expand(c, 3)
        forward = targets - eyes
        dist = forward.norm(dim=1, keepdim=True)
        if c and float(dist.min()) < 1e-9:
            raise ValueError(f"look_at: camera {int(dist.argmin())} has its eye at its target")
        forward = forward / dist
        right = torch.linalg.cross(forward, up, dim=1)
        rnorm = right.norm(dim=1, keepdim=True)
        if c and float(rnorm.min()) < 1e-6:
            raise ValueError(
                f"look_at: camera {int(rnorm.argmin())} looks along the up vector {up[0].tolist()}; "
                "pick another up or move the eye"
            )
        right = right / rnorm
        down = torch.linalg.cross(forward, right, dim=1)
        rot_c2w = torch.stack([right, down, forward], dim=2)  # columns: camera axes in world
        viewmats = torch.zeros(c, 4, 4, dtype=torch.float64)
        viewmats[:, :3, :3] = rot_c2w.transpose(1, 2)
        viewmats[:, :3, 3] = -(rot_c2w.transpose(1, 2) @ eyes[:, :, None])[..., 0]
        viewmats[:, 3, 3] = 1.0
        if Ks is None:
            Ks = intrinsics_from_fov(width, height, fov_x_deg).expand(c, 3, 3)
        else:
            Ks = torch.as_tensor(np.asarray(Ks, dtype=np.float64)).expand(c, 3, 3)
        return cls(viewmats=viewmats, Ks=Ks.clone(), width=width, height=height, image_names=image_names or [])

    # ----------------------------------------------------------- nerfstudio
    def to_nerfstudio_frames(self) -> dict:
        """The transforms.json content (a dict) for these cameras.

        Intrinsics shared by all cameras go to the top level, otherwise per frame.
        ``transform_matrix`` is camera -> world in OpenGL axes, as nerfstudio expects.
        """
        c2w = c2w_opengl_from_viewmats(self.viewmats)
        k = self.Ks.detach().double().cpu()
        intr = {"fl_x": k[:, 0, 0], "fl_y": k[:, 1, 1], "cx": k[:, 0, 2], "cy": k[:, 1, 2]}
        if self.n and bool((k[:, 0, 1] != 0).any()):
            raise ValueError("nerfstudio's transforms.json has no skew term; Ks[:, 0, 1] must be 0")
        shared = {key: bool((val == val[0]).all()) if self.n else True for key, val in intr.items()}
        meta: dict = {"camera_model": "OPENCV" if self.distortion is not None else "PINHOLE"}
        for key, val in intr.items():
            if shared[key] and self.n:
                meta[key] = float(val[0])
        meta["w"], meta["h"] = self.width, self.height
        dist = None if self.distortion is None else self.distortion.detach().double().cpu()
        dist_shared = dist is not None and self.n and bool((dist == dist[0]).all())
        if dist_shared:
            meta.update({key: float(v) for key, v in zip(_DISTORTION_KEYS, dist[0])})
        frames = []
        for i in range(self.n):
            frame: dict = {"file_path": self.image_names[i]}
            frame["transform_matrix"] = c2w[i].tolist()
            for key, val in intr.items():
                if not shared[key]:
                    frame[key] = float(val[i])
            if dist is not None and not dist_shared:
                frame.update({key: float(v) for key, v in zip(_DISTORTION_KEYS, dist[i])})
            frames.append(frame)
        meta["frames"] = frames
        return meta

    def write_transforms_json(self, path: PathLike, **extra) -> Path:
        """Write transforms.json (``extra`` keys such as ply_file_path go to the top level)."""
        meta = self.to_nerfstudio_frames()
        frames = meta.pop("frames")
        meta.update(extra)
        meta["frames"] = frames
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(meta, indent=2))
        return path

    @classmethod
    def from_nerfstudio_frames(cls, meta: dict, source: str = "transforms.json") -> "Cameras":
        """Cameras from a parsed transforms.json dict (frames kept in file order)."""
        if not isinstance(meta, dict):
            raise ValueError(f"{source} holds a JSON {type(meta).__name__}, not an object; is it a nerfstudio "
                             "transforms.json?")
        frames = meta.get("frames")
        if not frames or not isinstance(frames, list):
            raise ValueError(f"{source} has no 'frames' list; is it a nerfstudio transforms.json?")
        for i, f in enumerate(frames):
            if not isinstance(f, dict) or "file_path" not in f or "transform_matrix" not in f:
                raise ValueError(f"{source}: frame {i} needs a 'file_path' and a 'transform_matrix' (got "
                                 f"{sorted(f) if isinstance(f, dict) else type(f).__name__})")
        model = meta.get("camera_model", "OPENCV")
        if model not in ("PINHOLE", "SIMPLE_PINHOLE", "OPENCV", "SIMPLE_RADIAL", "RADIAL"):
            raise ValueError(
                f"{source}: camera_model {model!r} is not a pinhole camera; only perspective cameras "
                "are supported (undistort fisheye or equirectangular captures first)"
            )

        def get(frame: dict, key: str, default=None):
            if key in frame:
                return frame[key]
            if key in meta:
                return meta[key]
            if default is not None:
                return default
            raise ValueError(f"{source}: frame {frame.get('file_path')!r} has no {key!r} and there is no global one")

        sizes = {(int(get(f, "w")), int(get(f, "h"))) for f in frames}
        if len(sizes) != 1:
            raise ValueError(f"{source}: frames have different image sizes {sorted(sizes)}; one size is supported")
        (width, height), = sizes
        Ks = torch.zeros(len(frames), 3, 3, dtype=torch.float64)
        poses = []
        for i, f in enumerate(frames):
            Ks[i, 0, 0], Ks[i, 1, 1] = float(get(f, "fl_x")), float(get(f, "fl_y"))
            Ks[i, 0, 2], Ks[i, 1, 2] = float(get(f, "cx")), float(get(f, "cy"))
            Ks[i, 2, 2] = 1.0
            m = np.asarray(f["transform_matrix"], dtype=np.float64)
            if m.shape not in ((4, 4), (3, 4)):
                raise ValueError(f"{source}: transform_matrix of {f.get('file_path')!r} has shape {m.shape}")
            poses.append(m[:3, :4])
        if "distortion_params" in meta or any("distortion_params" in f for f in frames):
            dist = torch.tensor([get(f, "distortion_params") for f in frames], dtype=torch.float64)
        else:
            dist = torch.tensor([[float(get(f, key, 0.0)) for key in _DISTORTION_KEYS] for f in frames])
        viewmats = viewmats_from_c2w_opengl(torch.as_tensor(np.stack(poses)))
        return cls(
            viewmats=viewmats,
            Ks=Ks,
            width=width,
            height=height,
            image_names=[str(f["file_path"]) for f in frames],
            distortion=None if bool((dist == 0).all()) else dist,
        )

    @classmethod
    def from_transforms_json(cls, path: PathLike) -> "Cameras":
        """Cameras from a nerfstudio transforms.json (a file, or a folder holding one).

        Frames keep the file's order (nerfstudio's dataparser sorts them by file name).
        Coordinates stay in the file's world frame, i.e. the capture frame.
        """
        path = Path(path)
        if path.is_dir():
            path = path / "transforms.json"
        if not path.exists():
            raise ValueError(f"{path} does not exist; give a nerfstudio dataset folder or its transforms.json")
        return cls.from_nerfstudio_frames(json.loads(path.read_text()), source=str(path))


def intrinsics_from_fov(width: int, height: int, fov_x_deg: float) -> Tensor:
    """Pinhole K [3, 3] (float64) with square pixels, horizontal field of view ``fov_x_deg``
    and the principal point at the image centre."""
    if not 0.0 < fov_x_deg < 180.0:
        raise ValueError(f"fov_x_deg must lie in (0, 180); got {fov_x_deg}")
    f = 0.5 * width / np.tan(np.deg2rad(fov_x_deg) / 2.0)
    return torch.tensor([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
