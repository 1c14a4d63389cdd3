"""Stage 1, reconstruct: a trained splatfacto or langsplat-vdb run as Gaussians and cameras.

``ns-train`` leaves in the run folder (outputs/<data>/<method>/<timestamp>/):

- ``config.yml``: the TrainerConfig (YAML with Python tags);
- ``dataparser_transforms.json``: the map from the capture frame (the dataset's own
  coordinates) to nerfstudio's training frame, x_train = scale * (A @ x + t);
- ``nerfstudio_models/step-XXXXXXXXX.ckpt``: {"step", "pipeline": state dict, ...}.

:func:`load_run` reads the Gaussians straight from the checkpoint's state dict and builds no
model, so it needs no GPU and no LPIPS weights, and plain splatfacto runs load the same way
as langsplat-vdb runs. The training cameras come from running the run's own dataparser on
the dataset (same split, order and downscale as in training; no image is decoded except the
one nerfstudio opens to choose a downscale), and are checked against the saved
``dataparser_transforms.json`` so that a dataset changed since training is caught.

Everything returned is in the training frame, where the Gaussians live;
:class:`DataparserTransform` maps points back to the capture frame.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Optional, Sequence, Union

import numpy as np
import torch
from torch import Tensor

from lang_splat_vdb.cameras import Cameras, viewmats_from_c2w_opengl
from lang_splat_vdb.gaussians import Gaussians, rgb_to_sh_dc

PathLike = Union[str, os.PathLike]

GAUSSIAN_PARAMS = ("means", "scales", "quats", "features_dc", "features_rest", "opacities")
"""splatfacto's ``gauss_params`` (before activation), in the order they are fingerprinted."""

DATAPARSER_TRANSFORMS = "dataparser_transforms.json"


def checkpoint_safe_globals() -> list:
    """What a nerfstudio checkpoint holds besides tensors: numpy float64 scalars (the
    learning rates of its ExponentialDecayScheduler). torch >= 2.6 loads with
    weights_only=True and refuses them unless they are allow-listed."""
    try:
        from numpy._core.multiarray import scalar  # numpy >= 2
    except ImportError:
        from numpy.core.multiarray import scalar
    dtypes = {type(np.dtype(t)) for t in (np.float64, np.float32, np.int64, np.int32, np.bool_)}
    return [scalar, np.dtype, *sorted(dtypes, key=lambda t: t.__name__)]


# ----------------------------------------------------------------------------- frames


@dataclass(frozen=True)
class DataparserTransform:
    """nerfstudio's capture -> training map: x_train = scale * (A @ x + t).

    Attributes:
        transform: [3, 4] float64, [A | t] (A a rotation, possibly with an axis swap).
        scale: the dataparser's scale factor (training units per capture unit).
    """

    transform: Tensor
    scale: float

    def __post_init__(self) -> None:
        t = torch.as_tensor(np.asarray(self.transform, dtype=np.float64))
        if t.shape != (3, 4) or not bool(torch.isfinite(t).all()):
            raise ValueError(f"a dataparser transform must be a finite [3, 4] matrix; got {list(t.shape)}")
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"a dataparser scale must be a positive number; got {self.scale!r}")
        object.__setattr__(self, "transform", t)
        object.__setattr__(self, "scale", float(self.scale))

    @classmethod
    def read(cls, path: PathLike) -> "DataparserTransform":
        """Read ``dataparser_transforms.json`` (the file, or the run folder holding it)."""
        path = Path(path)
        if path.is_dir():
            path = path / DATAPARSER_TRANSFORMS
        if not path.is_file():
            raise ValueError(
                f"{path} does not exist; ns-train writes {DATAPARSER_TRANSFORMS} beside config.yml when "
                "training starts. Give the run folder of a nerfstudio run."
            )
        data = json.loads(path.read_text())
        if "transform" not in data or "scale" not in data:
            raise ValueError(f"{path} lacks 'transform' or 'scale'; is it nerfstudio's {DATAPARSER_TRANSFORMS}?")
        return cls(torch.tensor(data["transform"], dtype=torch.float64), float(data["scale"]))

    @classmethod
    def identity(cls) -> "DataparserTransform":
        return cls(torch.eye(3, 4, dtype=torch.float64), 1.0)

    def to_training(self, xyz: Tensor) -> Tensor:
        """Capture-frame points [..., 3] -> training frame, same dtype and device."""
        xyz = torch.as_tensor(xyz)
        t = self.transform.to(xyz.device)
        out = self.scale * (xyz.double() @ t[:, :3].T + t[:, 3])
        return out.to(xyz.dtype)

    def to_capture(self, xyz: Tensor) -> Tensor:
        """Training-frame points [..., 3] -> capture frame, same dtype and device."""
        xyz = torch.as_tensor(xyz)
        t = self.transform.to(xyz.device)
        out = (xyz.double() / self.scale - t[:, 3]) @ torch.linalg.inv(t[:, :3]).T
        return out.to(xyz.dtype)

    def allclose(self, other: "DataparserTransform", atol: float = 1e-5) -> bool:
        return bool(torch.allclose(self.transform, other.transform, atol=atol)) and abs(
            self.scale - other.scale
        ) <= atol * max(1.0, abs(self.scale))


# ----------------------------------------------------------------------------- Gaussians


def gaussians_from_splatfacto(params: Mapping[str, Tensor], sh_degree: int) -> Gaussians:
    """The Gaussians of splatfacto's ``gauss_params`` (raw, before activation), as gsplat sees them.

    Args:
        params: means [N, 3], scales [N, 3] (log), quats [N, 4] (any length), opacities
            [N, 1] or [N] (logit), features_dc [N, 3], features_rest [N, B - 1, 3].
        sh_degree: the run's ``pipeline.model.sh_degree``. With 0, splatfacto keeps colours
            as logits in features_dc (sigmoid activation) rather than as an SH band.
    Returns:
        Gaussians on the params' device: scales exp'd, opacities sigmoid'ed, quats
        normalised, sh [N, B, 3] (frame: whatever the params are in, training for a run).
    """
    missing = [k for k in GAUSSIAN_PARAMS if k not in params]
    if missing:
        raise ValueError(
            f"splatfacto Gaussian parameters {missing} are missing (got {sorted(params)}); "
            "the checkpoint is not from a splatfacto-family model."
        )
    p = {k: params[k].detach().float() for k in GAUSSIAN_PARAMS}
    dc = p["features_dc"]
    sh0 = dc if sh_degree > 0 else rgb_to_sh_dc(torch.sigmoid(dc))
    sh = torch.cat([sh0[:, None, :], p["features_rest"]], dim=1)
    return Gaussians(
        means=p["means"],
        quats=torch.nn.functional.normalize(p["quats"], dim=-1),
        scales=torch.exp(p["scales"]),
        opacities=torch.sigmoid(p["opacities"]).reshape(-1),
        sh=sh,
    )


def scene_fingerprint(params: Mapping[str, Tensor]) -> str:
    """sha256 of splatfacto's raw Gaussian parameters (float32 bytes, fixed order).

    The identity of a scene for a store's provenance: the same for a live model and for any
    checkpoint saved from it (the bytes are those the checkpoint stores), unlike a hash of
    the .ckpt file, which also holds optimiser state.
    """
    h = hashlib.sha256()
    for k in GAUSSIAN_PARAMS:
        t = params[k].detach().to("cpu", torch.float32).contiguous()
        h.update(f"{k}{list(t.shape)}".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


def splatfacto_params_from_state_dict(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """splatfacto's raw Gaussian parameters from a checkpoint's ``pipeline`` state dict.

    Accepts the keys nerfstudio writes (``_model.gauss_params.means``), with DDP's
    ``module.`` prefix, and the older layout without ``gauss_params`` (``_model.means``).
    """
    out = {}
    for name in GAUSSIAN_PARAMS:
        for key in (f"_model.gauss_params.{name}", f"_model.module.gauss_params.{name}", f"_model.{name}"):
            if key in state:
                out[name] = state[key]
                break
    missing = [k for k in GAUSSIAN_PARAMS if k not in out]
    if missing:
        sample = [k for k in state if not k.startswith("_model.lpips")][:8]
        raise ValueError(
            f"the checkpoint has no splatfacto Gaussians ({missing} not found; keys start {sample}); "
            "give a run of splatfacto, splatfacto-big or langsplat-vdb."
        )
    return out


# ----------------------------------------------------------------------------- cameras


def cameras_from_nerfstudio(cameras, image_names: Optional[Sequence[PathLike]] = None) -> Cameras:
    """Our :class:`Cameras` (world -> camera, OpenCV) from nerfstudio's ``Cameras``.

    Args:
        cameras: nerfstudio Cameras [C] (camera -> world [C, 3, 4], OpenGL axes), all
            perspective and of one image size, in the frame they are given in.
        image_names: C image paths (default: nerfstudio-style names).
    """
    from nerfstudio.cameras.cameras import CameraType

    c2w = cameras.camera_to_worlds.detach().cpu().reshape(-1, 3, 4)
    n = c2w.shape[0]
    types = cameras.camera_type.detach().cpu().reshape(-1)
    if bool((types != CameraType.PERSPECTIVE.value).any()):
        raise ValueError(
            f"only perspective (pinhole) cameras are supported; this dataset has camera types "
            f"{sorted(set(types.tolist()))} (PERSPECTIVE = {CameraType.PERSPECTIVE.value}). Undistort fisheye or "
            "equirectangular captures first."
        )
    widths = cameras.width.detach().cpu().reshape(-1)
    heights = cameras.height.detach().cpu().reshape(-1)
    sizes = sorted({(int(w), int(h)) for w, h in zip(widths, heights)})
    if len(sizes) != 1:
        raise ValueError(f"the training images have different sizes {sizes[:5]}; one image size is supported")
    Ks = torch.zeros(n, 3, 3, dtype=torch.float64)
    Ks[:, 0, 0] = cameras.fx.detach().cpu().reshape(-1).double()
    Ks[:, 1, 1] = cameras.fy.detach().cpu().reshape(-1).double()
    Ks[:, 0, 2] = cameras.cx.detach().cpu().reshape(-1).double()
    Ks[:, 1, 2] = cameras.cy.detach().cpu().reshape(-1).double()
    Ks[:, 2, 2] = 1.0
    dist = cameras.distortion_params
    if dist is not None:
        dist = dist.detach().cpu().reshape(n, -1)
        dist = None if bool((dist == 0).all()) else dist
    names = [str(p) for p in image_names] if image_names is not None else []
    return Cameras(
        viewmats=viewmats_from_c2w_opengl(c2w.double()),
        Ks=Ks,
        width=sizes[0][0],
        height=sizes[0][1],
        image_names=names,
        distortion=dist,
    )


def training_cameras(config, data: Optional[PathLike] = None) -> tuple[Cameras, DataparserTransform]:
    """The training views of a run, by running its dataparser on the dataset.

    Args:
        config: the run's TrainerConfig (e.g. from :func:`read_config`); not modified.
        data: the dataset folder, when it is no longer where config.yml says.
    Returns:
        (cameras in the training frame with image_names = the image paths, in training order;
        the dataparser transform that this dataset gives).
    """
    dm = config.pipeline.datamanager
    dp = copy.deepcopy(dm.dataparser)
    root = Path(data) if data is not None else (dm.data if getattr(dm, "data", None) is not None else dp.data)
    if root is None or not Path(root).exists():
        raise ValueError(
            f"the run's dataset {root} does not exist (relative paths are taken from the current folder "
            f"{Path.cwd()}); pass data=... with the dataset folder"
        )
    dp.data = Path(root)
    if hasattr(dp, "load_3D_points"):
        dp.load_3D_points = False  # cameras only; the Gaussians come from the checkpoint
    outputs = dp.setup().get_dataparser_outputs(split="train")
    transform = DataparserTransform(outputs.dataparser_transform, float(outputs.dataparser_scale))
    return cameras_from_nerfstudio(outputs.cameras, outputs.image_filenames), transform


# ----------------------------------------------------------------------------- runs


def read_config(run: PathLike):
    """(TrainerConfig, path of config.yml) of a run folder or of its config.yml."""
    import yaml

    path = Path(run)
    if path.is_dir():
        path = path / "config.yml"
    if not path.is_file():
        raise ValueError(f"{path} does not exist; give a nerfstudio run folder (holding config.yml) or its config.yml")
    # config.yml holds Python tags (the config classes); yaml.Loader is what nerfstudio uses.
    config = yaml.load(path.read_text(), Loader=yaml.Loader)
    if not hasattr(config, "pipeline") or not hasattr(config.pipeline, "model"):
        raise ValueError(f"{path} is not a nerfstudio TrainerConfig (no pipeline.model)")
    return config, path


def find_checkpoint(run_dir: PathLike, step: Optional[int] = None, relative_model_dir: PathLike = "nerfstudio_models") -> Path:
    """The run's checkpoint of ``step`` (default: the latest), under the run folder itself.

    The folder is taken beside config.yml rather than from the output_dir recorded in it, so
    a run that was moved or copied still loads.
    """
    ckpt_dir = Path(run_dir) / relative_model_dir
    ckpts = sorted(ckpt_dir.glob("step-*.ckpt")) if ckpt_dir.is_dir() else []
    if not ckpts:
        raise ValueError(f"no checkpoint (step-*.ckpt) in {ckpt_dir}; has the run saved one yet?")
    if step is None:
        return max(ckpts, key=lambda p: int(p.stem.split("-")[1]))
    path = ckpt_dir / f"step-{int(step):09d}.ckpt"
    if not path.is_file():
        raise ValueError(f"{path} does not exist; saved steps: {[int(p.stem.split('-')[1]) for p in ckpts]}")
    return path


@dataclass
class Reconstruction:
    """A trained run, loaded.

    Attributes:
        gaussians: the scene, training frame.
        cameras: the training views, training frame, image_names = the image paths; None
            when loaded with ``with_cameras=False``.
        transform: capture -> training map (``transform.to_capture(xyz)`` goes back).
        fingerprint: :func:`scene_fingerprint` of the checkpoint's Gaussians.
        step: the checkpoint's training step.
        run_dir, config_path, checkpoint_path: where it came from.
        config: the run's TrainerConfig.
    """

    gaussians: Gaussians
    cameras: Optional[Cameras]
    transform: DataparserTransform
    fingerprint: str
    step: int
    run_dir: Path
    config_path: Path
    checkpoint_path: Path
    config: object

    @property
    def method_name(self) -> str:
        return str(getattr(self.config, "method_name", ""))

    def capture_frame_means(self) -> Tensor:
        """Gaussian centres [N, 3] in the capture frame."""
        return self.transform.to_capture(self.gaussians.means)


def load_run(
    run: PathLike,
    step: Optional[int] = None,
    data: Optional[PathLike] = None,
    device: Union[str, torch.device] = "cpu",
    with_cameras: bool = True,
) -> Reconstruction:
    """Load a splatfacto / splatfacto-big / langsplat-vdb run.

    Args:
        run: the run folder (holding config.yml) or its config.yml.
        step: which checkpoint (default: the latest).
        data: the dataset folder, if it moved since training (for the cameras).
        device: where the Gaussians go.
        with_cameras: False skips the dataset (cameras None; the transform is read from
            dataparser_transforms.json).
    Returns:
        :class:`Reconstruction`, everything in the training frame.
    Raises:
        ValueError: no config / checkpoint / dataset, not a splatfacto-family run, or a
            dataset whose dataparser transform differs from the one saved at training.
    """
    config, config_path = read_config(run)
    run_dir = config_path.parent
    ckpt = find_checkpoint(run_dir, step, getattr(config, "relative_model_dir", "nerfstudio_models"))
    try:
        # mmap: only the Gaussian tensors are read from a checkpoint that also holds
        # optimiser state (about 3x their size).
        with torch.serialization.safe_globals(checkpoint_safe_globals()):
            loaded = torch.load(ckpt, map_location="cpu", mmap=True, weights_only=True)
    except Exception as err:  # unpickling errors have many types; say which file
        raise ValueError(f"could not read checkpoint {ckpt}: {type(err).__name__}: {err}") from err
    if "pipeline" not in loaded:
        raise ValueError(f"{ckpt} has no 'pipeline' state; is it a nerfstudio checkpoint?")
    params = splatfacto_params_from_state_dict(loaded["pipeline"])
    sh_degree = int(getattr(config.pipeline.model, "sh_degree", 3))
    gaussians = gaussians_from_splatfacto(params, sh_degree).to(device)
    fingerprint = scene_fingerprint(params)

    saved = run_dir / DATAPARSER_TRANSFORMS
    saved_transform = DataparserTransform.read(saved) if saved.is_file() else None
    if with_cameras:
        cameras, transform = training_cameras(config, data)
        if saved_transform is not None and not transform.allclose(saved_transform):
            raise ValueError(
                f"the dataset gives a dataparser transform {transform.transform.tolist()} x {transform.scale:.6g} but "
                f"training saved {saved_transform.transform.tolist()} x {saved_transform.scale:.6g} in {saved}: the "
                "dataset changed since training, or data= points at another dataset"
            )
    else:
        if saved_transform is None:
            raise ValueError(f"{saved} does not exist; pass with_cameras=True to recompute it from the dataset")
        cameras = None
        transform = saved_transform
    return Reconstruction(
        gaussians=gaussians,
        cameras=cameras,
        transform=transform,
        fingerprint=fingerprint,
        step=int(loaded.get("step", -1)),
        run_dir=run_dir,
        config_path=config_path,
        checkpoint_path=ckpt,
        config=config,
    )
