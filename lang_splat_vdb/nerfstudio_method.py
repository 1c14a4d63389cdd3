"""``ns-train langsplat-vdb``: splatfacto, plus the contributor hook and the embedding callback.

RGB is splatfacto's. The TrainerConfig is a copy of the one nerfstudio registers for
splatfacto (optimisers, schedules, datamanager, model defaults), and the model subclasses
``SplatfactoModel``, overriding only:

- ``populate_modules``: the LPIPS metric is built at its first use instead (splatfacto builds
  it with the model, which downloads AlexNet's weights: impossible offline); on a device
  other than CUDA, splatfacto's ``.cuda()`` on the seed colours leaves them where they are.
- ``get_outputs``: on CUDA, splatfacto's own (gsplat's CUDA rasteriser). Elsewhere the same
  code, with two of its names resolved differently: ``rasterization`` is
  :func:`gsplat_patch.rasterization` (torch, with absgrad for densification) and
  ``get_viewmat`` is not compiled (torch.compile costs seconds on a CPU's first call); and
  the camera's intrinsics ignore the ``.cuda()`` it applies to them. While the viewer's
  language panel highlights a query's matches (``self.highlight``, never in training), the
  same code again, its ``rasterization`` recolouring the matched Gaussians on the way in
  (:func:`lang_splat_vdb.viewer_panel.recolour`): live, no parameter is touched.
- ``get_image_metrics_and_images``: drops LPIPS when its weights are unavailable.
- ``get_training_callbacks``: adds the embedding callback.

and adding :meth:`LangSplatVDBModel.get_gaussians`,
:meth:`LangSplatVDBModel.get_contributors` (the contributor hook, for a camera),
:meth:`LangSplatVDBModel.last_contributors` (from the last forward pass's meta), and the
viewer's language panel (``language_panel``, a ViewerElement, and ``viewer_control``: see
:mod:`lang_splat_vdb.viewer_panel`). The viewer binds to 127.0.0.1 unless told otherwise
(``--viewer.websocket-host 0.0.0.0`` opens it to the network).

Around the model, for machines without CUDA: ``machine.device_type`` defaults to "cpu"
there; ``--pipeline.datamanager.cache-images cpu`` caches without pinning memory (pinning
needs a CUDA driver); and the nerfstudio-data dataparser reads ``sparse_pc.ply`` with plyfile
when open3d cannot be imported (it needs system libraries such as libusb that slim images
lack).

The embedding callback runs masks -> encode -> lift -> store over the training views at the
end of training (and every ``embed_every`` steps if set), and leaves the store in the run
folder beside config.yml. Its settings, like every other, are fields of
:class:`LangSplatVDBModelConfig`, so ``ns-train langsplat-vdb --help`` lists them and they
are saved in config.yml.
"""

from __future__ import annotations

import copy
import functools
import inspect
import shutil
import sys
import time
import types
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Callable, Dict, List, Optional, Tuple, Type

import numpy as np
import torch
from nerfstudio.cameras.cameras import Cameras as NerfstudioCameras
from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanager, FullImageDatamanagerConfig
from nerfstudio.data.dataparsers.nerfstudio_dataparser import Nerfstudio, NerfstudioDataParserConfig
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation
from nerfstudio.models import splatfacto
from nerfstudio.models.splatfacto import SplatfactoModel, SplatfactoModelConfig
from nerfstudio.plugins.types import MethodSpecification
from nerfstudio.utils.rich_utils import CONSOLE
from torch import Tensor
from torch.overrides import TorchFunctionMode

import gsplat_patch
from gsplat_patch import Contributors, contributors_from_meta
from lang_splat_vdb.cameras import Cameras
from lang_splat_vdb.gaussians import Gaussians
from lang_splat_vdb.lift import check_min_labelled_share
from lang_splat_vdb.mapping import ViewSemantics, map_embeddings, store_lifted
from lang_splat_vdb.masks import SAMMasksConfig
from lang_splat_vdb.reconstruct import (
    DataparserTransform,
    applied_transform_of,
    cameras_from_nerfstudio,
    checkpoint_safe_globals,
    gaussians_from_splatfacto,
    scene_fingerprint,
)
from lang_splat_vdb.semantics2d import Semantics2DConfig
from lang_splat_vdb.store import Provenance, StoreConfig

METHOD_NAME = "langsplat-vdb"
DESCRIPTION = "splatfacto with one CLIP embedding per Gaussian, lifted from SAM masks, queried through Qdrant"

# nerfstudio 1.1.5 loads checkpoints with a bare torch.load (ns-viewer, ns-eval, --load-dir),
# which torch >= 2.6 runs with weights_only=True; its checkpoints hold numpy scalars that
# this refuses. nerfstudio imports this module whenever it lists its methods, so allow-list
# them here: without it no splatfacto-family checkpoint loads back into nerfstudio.
torch.serialization.add_safe_globals(checkpoint_safe_globals())


# ----------------------------------------------------------------------------- host (non-CUDA) path


class _CudaCallsStayPut(TorchFunctionMode):
    """Inside it, ``tensor.cuda()`` returns the tensor unchanged.

    For splatfacto's populate_modules, which moves its seed colours with ``.cuda()`` (the
    rest of it follows the model's device). Torch function modes are thread-local. Not used
    around rendering: a mode sees every torch call, which costs ~15% of a CPU render.
    """

    def __torch_function__(self, func, types, args=(), kwargs=None):
        if func is Tensor.cuda:
            return args[0]
        return func(*args, **(kwargs or {}))


class _IntrinsicsStayPut(Tensor):
    """Camera intrinsics whose ``.cuda()`` returns them where they are, as a plain tensor."""

    def cuda(self, *args, **kwargs):
        return self.as_subclass(Tensor)


def _camera_for_host(camera):
    """A shallow copy of a nerfstudio camera for splatfacto's get_outputs on a host without
    CUDA: its intrinsics ignore the ``.cuda()`` that get_outputs applies to them."""
    host = copy.copy(camera)
    host.get_intrinsics_matrices = lambda: type(camera).get_intrinsics_matrices(host).as_subclass(_IntrinsicsStayPut)
    return host


def _splatfacto_get_outputs_with(rasterization: Callable, get_viewmat: Callable) -> Callable:
    """``SplatfactoModel.get_outputs``, the same code object, with ``rasterization`` and
    ``get_viewmat`` bound to the functions given.

    A function built on a copy of the module's globals: nerfstudio's module is not touched,
    so plain splatfacto in the same process, and other threads, are unaffected. Built on
    use, so that a nerfstudio it does not fit breaks only these paths, not the registry
    (which imports this module for every ns-* command). Building one costs microseconds.
    """
    fn = SplatfactoModel.get_outputs
    needed = {"rasterization", "get_viewmat"}
    if not needed <= set(fn.__code__.co_names):
        raise RuntimeError(
            f"this nerfstudio's SplatfactoModel.get_outputs no longer calls {sorted(needed - set(fn.__code__.co_names))}; "
            "lang_splat_vdb's CPU path was written for nerfstudio 1.1.5 (pip install nerfstudio==1.1.5)."
        )
    names = dict(fn.__globals__)
    names["rasterization"] = rasterization
    names["get_viewmat"] = get_viewmat
    return types.FunctionType(fn.__code__, names, fn.__name__, fn.__defaults__, fn.__closure__)


@functools.lru_cache(maxsize=None)
def _splatfacto_get_outputs_on_host() -> Callable:
    """``SplatfactoModel.get_outputs`` with the torch rasteriser and the uncompiled get_viewmat."""
    return _splatfacto_get_outputs_with(gsplat_patch.rasterization, inspect.unwrap(splatfacto.get_viewmat))


# ----------------------------------------------------------------------------- LPIPS


_ALEXNET_WEIGHTS = "alexnet-owt-7be5be79.pth"


class LazyLPIPS(torch.nn.Module):
    """torchmetrics' LPIPS (AlexNet), built at its first call.

    It never joins the model's module tree, so checkpoints do not carry AlexNet's weights
    (and load into splatfacto, which builds its own). When the weights cannot be had (no
    network and nothing in torch's hub cache) it says so once and returns NaN, and the model
    leaves LPIPS out of its metrics.
    """

    def __init__(self, enabled: bool = True, **kwargs):
        super().__init__()
        self.enabled = enabled
        self._kwargs = kwargs
        object.__setattr__(self, "_metric", None)  # outside the module tree on purpose
        self._failed = not enabled

    @property
    def available(self) -> bool:
        return not self._failed

    def _build(self):
        from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity

        # AlexNet's random initialisation draws from the global generator: keep it out of
        # the training's random stream.
        with torch.random.fork_rng(devices=[]):
            return LearnedPerceptualImagePatchSimilarity(**self._kwargs)

    def forward(self, img1: Tensor, img2: Tensor) -> Tensor:
        if self._metric is None and not self._failed:
            try:
                object.__setattr__(self, "_metric", self._build())
            except (OSError, RuntimeError) as err:  # URLError is an OSError
                self._failed = True
                CONSOLE.print(
                    f"[bold yellow]LPIPS is left out of the metrics: it needs torchvision's AlexNet weights "
                    f"({_ALEXNET_WEIGHTS}) and could not get them ({type(err).__name__}: {err}). Copy the file into "
                    f"{Path(torch.hub.get_dir()) / 'checkpoints'} or run once with network access; "
                    "--pipeline.model.eval-lpips False skips it without trying."
                )
        metric = self._metric
        if metric is None:
            return torch.tensor(float("nan"))
        return metric.to(img1.device)(img1, img2)


class _LPIPSBuiltLazily:
    """During splatfacto's populate_modules, its LPIPS class is :class:`LazyLPIPS`.

    splatfacto imports the class inside populate_modules and builds it at once; this swaps
    the module attribute it imports for that one call (model construction runs on one
    thread, before the viewer starts).
    """

    def __init__(self, enabled: bool):
        self.enabled = enabled

    def __enter__(self):
        import torchmetrics.image.lpip as lpip

        self._module, self._original = lpip, lpip.LearnedPerceptualImagePatchSimilarity
        enabled = self.enabled
        lpip.LearnedPerceptualImagePatchSimilarity = lambda **kw: LazyLPIPS(enabled, **kw)
        return self

    def __exit__(self, *exc):
        self._module.LearnedPerceptualImagePatchSimilarity = self._original
        return False


# ----------------------------------------------------------------------------- 2D semantics


@dataclass
class SceneSemantics:
    """The 2D semantics of a set of views, as the lift consumes them.

    views: per view index, its label map and mask embeddings.
    dim: D, the embedding dimension.
    encoder_name: what made the embeddings (recorded in the store's provenance).
    level: the mask level of the label maps (stored with every Gaussian).
    """

    views: ViewSemantics
    dim: int
    encoder_name: str
    level: int = 0


SemanticsFactory = Callable[["LangSplatVDBModelConfig", Cameras, Path], SceneSemantics]
"""(model config, training cameras with image_names = image paths, run folder) -> SceneSemantics."""


def cached_semantics2d(config: "LangSplatVDBModelConfig", cameras: Cameras, run_dir: Path) -> SceneSemantics:
    """Masks and mask embeddings of the training images by :mod:`lang_splat_vdb.semantics2d`,
    cached under ``config.semantics.cache_dir`` (relative: inside the run folder)."""
    from lang_splat_vdb.semantics2d import Semantics2D

    sem_cfg = copy.deepcopy(config.semantics)
    if not Path(sem_cfg.cache_dir).is_absolute():
        sem_cfg.cache_dir = Path(run_dir) / sem_cfg.cache_dir
    stage = Semantics2D(sem_cfg)
    summary = stage.run(cameras.image_names, progress=True)
    if summary.unreadable:
        raise ValueError(f"training images could not be read: {summary.unreadable}")
    level = int(config.embed_level)
    entries = [summary.load(name) for name in cameras.image_names]
    levels = entries[0].levels if entries else ("default",)
    if not 0 <= level < len(levels):
        raise ValueError(f"--pipeline.model.embed-level {level} is not one of the mask levels {levels} (0..{len(levels) - 1})")
    dims = {e.embed_dim for e in entries if not e.no_masks}
    dim = dims.pop() if dims else int(entries[0].embed_dim)
    enc = stage.settings["encoder"]

    def view(c: int) -> Tuple[Tensor, Tensor]:
        e = entries[c]
        if e.label_maps.shape[1:] != (cameras.height, cameras.width):
            raise ValueError(
                f"{cameras.image_names[c]}: masks are {e.label_maps.shape[1:]} but the camera is "
                f"{(cameras.height, cameras.width)}; the image on disk is not the one nerfstudio trained on"
            )
        return torch.from_numpy(e.label_maps[level].astype(np.int64)), torch.from_numpy(e.embeddings).reshape(-1, dim)

    return SceneSemantics(view, dim, f"{enc['encoder']}:{enc['model_name']}/{enc['weights']}", level)


# ----------------------------------------------------------------------------- config and model


@dataclass
class LangSplatVDBModelConfig(SplatfactoModelConfig):
    """splatfacto's settings, unchanged, and those of the language embedding."""

    _target: Type = field(default_factory=lambda: LangSplatVDBModel)
    contributors_k: int = 8
    """K: Gaussians kept per pixel when lifting 2D embeddings (the top K by weight alpha * T)."""
    query_threshold: float = 0.26
    """Default cosine threshold of a text query (the paper's value for CLIP ViT-B-16)."""
    embed_at_end: bool = True
    """Embed the scene into the store at the end of training."""
    embed_every: int = 0
    """Also embed every this many steps during training (0: only at the end)."""
    semantics: Semantics2DConfig = field(default_factory=Semantics2DConfig)
    """Masks (SAM or Felzenszwalb) and the encoder; cache_dir relative to the run folder."""
    embed_level: int = 0
    """Which mask level (index into semantics.masks.levels) is lifted into the store."""
    min_labelled_share: float = 0.5
    """Store a Gaussian only if at least this share of its blending weight fell on pixels that
    some mask covers. SAM leaves pixels uncovered: a background Gaussian seen once through an
    object's outline would otherwise take that object's embedding. 0 keeps every Gaussian a
    mask saw."""
    store: StoreConfig = field(default_factory=StoreConfig)
    """Where the embeddings go. path None: <run folder>/store (Qdrant Edge)."""
    eval_lpips: bool = True
    """Compute LPIPS in eval metrics (needs torchvision's AlexNet weights, downloaded on first use)."""

    def check_embedding_settings(self) -> None:
        """Raise ValueError now for settings that would only fail at the end of training."""
        if not (self.embed_at_end or self.embed_every):
            return
        if self.contributors_k < 1:
            raise ValueError(f"--pipeline.model.contributors-k must be >= 1; got {self.contributors_k}")
        check_min_labelled_share(self.min_labelled_share)
        if self.embed_every < 0:
            raise ValueError(f"--pipeline.model.embed-every must be >= 0 (0: only at the end); got {self.embed_every}")
        masks = self.semantics.masks
        if isinstance(masks, SAMMasksConfig) and not masks.random_init:
            ckpt = masks.checkpoint
            if ckpt is None or not Path(ckpt).expanduser().is_file():
                raise ValueError(
                    f"langsplat-vdb embeds the scene at the end of training, and SAM needs its checkpoint (it is "
                    f"{ckpt}, not a file). Download e.g. https://dl.fbaipublicfiles.com/segment_anything/sam_vit_h_4b8939.pth "
                    "and add `pipeline.model.semantics.masks:sam --pipeline.model.semantics.masks.checkpoint "
                    "PATH` at the end of the command; or add `pipeline.model.semantics.masks:felzenszwalb` "
                    "(no weights, regions rather than objects); or pass --pipeline.model.embed-at-end False to train only."
                )


class LangSplatVDBModel(SplatfactoModel):
    """splatfacto with the contributor hook and the embedding callback (see the module docstring)."""

    config: LangSplatVDBModelConfig

    def populate_modules(self):
        device = torch.device(self.kwargs.get("device", "cuda" if torch.cuda.is_available() else "cpu"))
        with _LPIPSBuiltLazily(self.config.eval_lpips):
            if device.type == "cuda":
                super().populate_modules()
            else:
                with _CudaCallsStayPut():
                    super().populate_modules()
        self.semantics_factory: SemanticsFactory = cached_semantics2d
        self.store = None
        """The store of the last embedding, left open for the viewer (one owner per store)."""
        from nerfstudio.viewer.viewer_elements import ViewerControl

        from lang_splat_vdb.viewer_panel import LanguagePanel

        # Found by nerfstudio's viewer (ViewerElement and ViewerControl attributes); neither
        # is a torch module, so checkpoints are splatfacto's.
        self.viewer_control = ViewerControl()
        self.language_panel = LanguagePanel(self, self.viewer_control)
        self.highlight = None
        """A :class:`lang_splat_vdb.viewer_panel.Highlight` that eval renders apply, or None."""
        self.highlight_rendered: Optional[Tuple[object, float]] = None
        """(highlight, time.perf_counter()) of the last render that applied one (latency)."""

    # --- rendering

    def _on_host(self) -> bool:
        return self.means.device.type != "cuda"

    def get_outputs(self, camera):
        on_host = self._on_host() and isinstance(camera, NerfstudioCameras)
        highlight = self._highlight_to_render()
        if highlight is not None and isinstance(camera, NerfstudioCameras):
            out = self._get_outputs_highlighted(camera, highlight, on_host)
            self.highlight_rendered = (highlight, time.perf_counter())
            return out
        if on_host:
            return _splatfacto_get_outputs_on_host()(self, _camera_for_host(camera))
        return super().get_outputs(camera)

    def _highlight_to_render(self):
        """The panel's highlight when this pass should show it: never in training (the loss
        sees the real colours), and not once the Gaussians changed in number since."""
        h = getattr(self, "highlight", None)
        if h is None or self.training or h.mask.shape[0] != self.num_points or h.mask.device != self.means.device:
            return None
        return h

    def _get_outputs_highlighted(self, camera, highlight, on_host: bool):
        """splatfacto's get_outputs whose rasterization call gets the highlighted colours."""
        from lang_splat_vdb.viewer_panel import recolour

        mask = highlight.mask
        if self.crop_box is not None:  # the rows get_outputs keeps (it crops outside training)
            mask = mask[self.crop_box.within(self.means).reshape(-1)]
        raster = gsplat_patch.rasterization if on_host else splatfacto.rasterization

        def rasterization(**kwargs):
            kwargs["colors"] = recolour(kwargs["colors"], mask, highlight.rgb)
            return raster(**kwargs)

        viewmat = inspect.unwrap(splatfacto.get_viewmat) if on_host else splatfacto.get_viewmat
        return _splatfacto_get_outputs_with(rasterization, viewmat)(self, _camera_for_host(camera) if on_host else camera)

    def get_image_metrics_and_images(self, outputs, batch):
        metrics, images = super().get_image_metrics_and_images(outputs, batch)
        if not self.lpips.available:
            for key in ("lpips", "cc_lpips"):
                metrics.pop(key, None)
        return metrics, images

    # --- the scene and its contributors

    def get_gaussians(self) -> Gaussians:
        """The Gaussians, activated, as gsplat renders them (training frame, detached)."""
        return gaussians_from_splatfacto(dict(self.gauss_params.items()), self.config.sh_degree)

    @torch.no_grad()
    def get_contributors(self, camera, K: Optional[int] = None) -> Contributors:
        """The top-K contributing Gaussians of every pixel of one camera, at its full resolution.

        Args:
            camera: nerfstudio Cameras of one camera (training frame). Its optimised pose is
                used when the camera optimiser is on and camera.metadata["cam_idx"] is set.
            K: contributors per pixel (default: config.contributors_k).
        Returns:
            Contributors ids, weights [1, H, W, K]; ids index all of the model's Gaussians
            (the viewer's crop box does not apply), as in :meth:`get_gaussians`.
        """
        K = int(K if K is not None else self.config.contributors_k)
        camera = camera.to(self.device).reshape((1,))
        c2w = self.camera_optimizer.apply_to_camera(camera)
        viewmat = inspect.unwrap(splatfacto.get_viewmat)(c2w)
        Ks = camera.get_intrinsics_matrices().to(self.device)
        W, H = int(camera.width.item()), int(camera.height.item())
        raster = gsplat_patch.rasterization if self._on_host() else splatfacto.rasterization
        # One render pass for its meta (projection and tile lists exactly as the RGB pass,
        # antialiasing compensation included); its one-channel colours are not used.
        _, _, meta = raster(
            means=self.means,
            quats=self.quats,
            scales=torch.exp(self.scales),
            opacities=torch.sigmoid(self.opacities).squeeze(-1),
            colors=self.means.new_zeros(self.num_points, 1),
            viewmats=viewmat,
            Ks=Ks,
            width=W,
            height=H,
            packed=False,
            near_plane=0.01,
            far_plane=1e10,
            render_mode="RGB",
            sh_degree=None,
            rasterize_mode=self.config.rasterize_mode,
        )
        return contributors_from_meta(meta, K)

    @torch.no_grad()
    def last_contributors(self, K: Optional[int] = None) -> Contributors:
        """Top-K contributors of the image the last forward pass rendered (``self.info``).

        At that pass's resolution (training passes are downscaled early in training); ids
        index all Gaussians, the viewer's crop undone.
        """
        info = getattr(self, "info", None)
        if not info:
            raise ValueError("no forward pass yet: render a camera first (get_outputs), or use get_contributors(camera)")
        contrib = contributors_from_meta(info, int(K if K is not None else self.config.contributors_k))
        if self.crop_box is not None and int(info["means2d"].shape[-2]) != self.num_points:
            kept = torch.nonzero(self.crop_box.within(self.means).squeeze(), as_tuple=False).flatten()
            ids = torch.where(contrib.ids >= 0, kept[contrib.ids.clamp(min=0)], contrib.ids)
            contrib = Contributors(ids, contrib.weights)
        return contrib

    # --- embedding

    def get_training_callbacks(self, training_callback_attributes: TrainingCallbackAttributes) -> List[TrainingCallback]:
        callbacks = super().get_training_callbacks(training_callback_attributes)
        if self.config.embed_at_end or self.config.embed_every:
            self.config.check_embedding_settings()
            callbacks.append(
                TrainingCallback(
                    [TrainingCallbackLocation.AFTER_TRAIN_ITERATION],
                    self._embedding_step,
                    args=[training_callback_attributes],
                )
            )
        return callbacks

    def _embedding_step(self, attrs: TrainingCallbackAttributes, step: int) -> None:
        trainer = attrs.trainer
        last = trainer._start_step + trainer.config.max_num_iterations - 1 if trainer is not None else None
        periodic = self.config.embed_every > 0 and step > 0 and step % self.config.embed_every == 0
        if not (periodic or (self.config.embed_at_end and step == last)):
            return
        try:
            self.embed(attrs.pipeline.datamanager, trainer.base_dir if trainer is not None else Path("."))
            self.embedding_error = None
        except Exception as err:  # noqa: BLE001  the final checkpoint is saved after this: training must survive
            self.embedding_error = err
            CONSOLE.print(
                f"[bold red]langsplat-vdb: embedding at step {step} failed ({type(err).__name__}: {err}). The checkpoint "
                "is saved as usual; fix the cause and embed the run again (lsvdb embed <run>/config.yml)."
            )

    def embed(self, datamanager, run_dir: Path):
        """masks -> encode -> lift -> store over the training views (see :func:`embed_scene`);
        the store is left open in ``self.store`` (for the viewer) and returned.

        Images are the training image files (the dataparser's image_filenames); masks and
        embeddings are cached in <run_dir>/semantics2d unless configured otherwise.
        """
        dataset = datamanager.train_dataset
        cameras = cameras_from_nerfstudio(dataset.cameras, dataset.image_filenames)
        outputs = datamanager.train_dataparser_outputs
        # With the dataset's applied_transform, so that the payload xyz is in transforms.json's
        # frame (what Scene reports), not in COLMAP's.
        data = getattr(getattr(getattr(datamanager, "dataparser", None), "config", None), "data", None)
        transform = DataparserTransform.from_outputs(outputs, applied_transform_of(data))
        semantics = self.semantics_factory(self.config, cameras, Path(run_dir))
        if getattr(self, "language_panel", None) is not None:
            self.language_panel.release_store()  # it may hold the store on disk that this replaces
        if self.store is not None:
            self.store.close()
            self.store = None
        self.store = embed_scene(
            self.get_gaussians(), cameras, transform, scene_fingerprint(dict(self.gauss_params.items())),
            semantics, self.config.store, run_dir, K=self.config.contributors_k,
            min_labelled_share=self.config.min_labelled_share,
        )  # fmt: skip
        return self.store


def embed_scene(
    gaussians: Gaussians,
    cameras: Cameras,
    transform: DataparserTransform,
    fingerprint: str,
    semantics: SceneSemantics,
    store: StoreConfig,
    run_dir: Path,
    K: int = 8,
    min_labelled_share: float = 0.5,
):
    """Lift ``semantics`` onto the Gaussians and populate the store; returns it, open.

    Args:
        gaussians, cameras: the scene and its training views, both in the training frame
            (e.g. :func:`lang_splat_vdb.reconstruct.load_run`'s).
        transform: capture <-> training map, with the dataset's applied_transform
            (:meth:`DataparserTransform.from_outputs`); the store's xyz is
            ``transform.to_capture(means)``, in the capture frame that
            :class:`lang_splat_vdb.scene.Scene` reports (transforms.json's).
        fingerprint: :func:`lang_splat_vdb.reconstruct.scene_fingerprint` of the scene,
            recorded as the store's provenance.
        semantics: per view label maps and mask embeddings (e.g. :func:`cached_semantics2d`).
        store: where to write; an edge store with no path goes to <run_dir>/store, and a
            store there of an earlier embedding (another state of the scene) is replaced. A
            store at a path given in the config is left to the store's own checks (refused
            if it holds another scene).
        K: contributors per pixel.
        min_labelled_share: see LangSplatVDBModelConfig.min_labelled_share.
    """
    from lang_splat_vdb.store import open_store

    lifted = map_embeddings(gaussians, cameras, semantics.views, semantics.dim, K=K)
    store_cfg = copy.deepcopy(store)
    default_path = store_cfg.backend == "edge" and store_cfg.path is None
    if default_path:
        store_cfg.path = Path(run_dir) / "store"
        if (store_cfg.path / "manifest.json").is_file():
            shutil.rmtree(store_cfg.path)
    provenance = Provenance(
        checkpoint_sha256=fingerprint, encoder_name=semantics.encoder_name, encoder_dim=semantics.dim, frame="capture"
    )
    seen = lifted.kept(min_labelled_share)
    if not bool(seen.any()):
        raise ValueError(f"no Gaussian was seen by any mask of the {cameras.n} training views (with at least "
                         f"{min_labelled_share:.0%} of its weight on masked pixels): nothing to store. Check that the "
                         "views show the scene and that the masks are not empty, or lower min_labelled_share")
    opened = open_store(store_cfg, provenance)
    try:
        store_lifted(opened, lifted, seen, transform.to_capture(gaussians.means).cpu().numpy(),
                     gaussians.rgb.detach().cpu().numpy(), semantics.level)
    except BaseException:
        opened.close()
        raise
    return opened


# ----------------------------------------------------------------------------- datamanager, dataparser


@dataclass
class LangSplatVDBDatamanagerConfig(FullImageDatamanagerConfig):
    """splatfacto's datamanager settings, unchanged."""

    _target: Type = field(default_factory=lambda: LangSplatVDBDatamanager)


class LangSplatVDBDatamanager(FullImageDatamanager):
    """splatfacto's datamanager; ``cache_images="cpu"`` works on machines without CUDA."""

    def _load_images(self, split, cache_images_device):
        if cache_images_device == "cpu" and not torch.cuda.is_available() and torch.device(self.device).type == "cpu":
            # "cpu" caching pins memory, which needs a CUDA driver. Without one the device is
            # the CPU, and the "gpu" branch caches on the device: the same place, unpinned.
            cache_images_device = "gpu"
        return super()._load_images(split, cache_images_device)


class NerfstudioWithPlyfile(Nerfstudio):
    """nerfstudio-data, reading ``sparse_pc.ply`` with plyfile when open3d is not importable."""

    def _load_3D_points(self, ply_file_path: Path, transform_matrix: Tensor, scale_factor: float):
        try:
            import open3d  # noqa: F401
        except (ImportError, OSError):
            return _points_from_ply(ply_file_path, transform_matrix, scale_factor)
        return super()._load_3D_points(ply_file_path, transform_matrix, scale_factor)


def _points_from_ply(path: Path, transform_matrix: Tensor, scale_factor: float) -> Optional[Dict[str, Tensor]]:
    """nerfstudio's seed points from a PLY point cloud (ASCII or binary), as its dataparser makes them:
    points3D_xyz [P, 3] float32 in the training frame, points3D_rgb [P, 3] uint8."""
    from plyfile import PlyData

    vertex = PlyData.read(str(path))["vertex"]
    if vertex.count == 0:
        return None
    xyz = torch.from_numpy(np.stack([vertex[k] for k in ("x", "y", "z")], -1).astype(np.float32))
    names = vertex.data.dtype.names
    if all(k in names for k in ("red", "green", "blue")):
        rgb = np.stack([vertex[k] for k in ("red", "green", "blue")], -1)
        if rgb.dtype.kind == "f":  # open3d reads float colours as 0..1
            rgb = np.clip(rgb * 255.0, 0, 255)
        rgb = torch.from_numpy(rgb.astype(np.uint8))
    else:
        rgb = torch.full((vertex.count, 3), 128, dtype=torch.uint8)
    xyz = torch.cat([xyz, torch.ones_like(xyz[:, :1])], -1) @ transform_matrix.T.float()
    return {"points3D_xyz": xyz * scale_factor, "points3D_rgb": rgb}


# ----------------------------------------------------------------------------- registration


def _splatfacto_trainer_config():
    """A deep copy of the TrainerConfig nerfstudio registers as "splatfacto".

    nerfstudio's method registry imports this module from inside
    nerfstudio.configs.method_configs, after splatfacto is defined there but before that
    module has finished; read it from sys.modules then, import it otherwise.
    """
    module = sys.modules.get("nerfstudio.configs.method_configs")
    configs = getattr(module, "method_configs", None) if module is not None else None
    if configs is None or "splatfacto" not in configs:
        from nerfstudio.configs import method_configs as module

        configs = module.method_configs
    return copy.deepcopy(configs["splatfacto"])


def _init_fields(config, exclude=("_target",)) -> dict:
    return {f.name: getattr(config, f.name) for f in fields(config) if f.init and f.name not in exclude}


def langsplat_vdb_trainer_config():
    """splatfacto's TrainerConfig with langsplat-vdb's model, datamanager and dataparser.

    Differences from splatfacto: method_name; the model config (splatfacto's fields with
    their values, plus ours); the datamanager and nerfstudio-data dataparser targets (same
    settings); machine.device_type "cpu" when this machine has no CUDA;
    viewer.websocket_host "127.0.0.1" (splatfacto's viewer binds 0.0.0.0).
    """
    config = _splatfacto_trainer_config()
    config.method_name = METHOD_NAME
    pipeline = config.pipeline
    pipeline.model = LangSplatVDBModelConfig(**_init_fields(pipeline.model))
    pipeline.datamanager = LangSplatVDBDatamanagerConfig(**_init_fields(pipeline.datamanager))
    parser = pipeline.datamanager.dataparser
    if type(parser) is NerfstudioDataParserConfig and parser._target is Nerfstudio:
        parser._target = NerfstudioWithPlyfile
    if not torch.cuda.is_available():
        config.machine.device_type = "cpu"
    # nerfstudio's viewer listens on every interface by default; ours on this machine only.
    config.viewer.websocket_host = "127.0.0.1"
    return config


def __getattr__(name: str):
    # The entry point's object is built on first access (PEP 562), not at import: building
    # it reads nerfstudio's method_configs, which imports this module through the registry.
    if name == "langsplat_vdb_method":
        spec = MethodSpecification(config=langsplat_vdb_trainer_config(), description=DESCRIPTION)
        globals()[name] = spec
        return spec
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
