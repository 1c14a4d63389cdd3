"""Stages 3 + 4 per training image: label maps and mask embeddings, cached on disk.

`semantics2d(images, config)` runs the mask generator and the encoder over images and keeps
one file per image, so the lifting can read them back in any order and a re-run does only
what is missing. Layout:

    <cache_dir>/<settings key>/settings.json      what made these files (models, levels, crops)
    <cache_dir>/<settings key>/<image hash>.npz   one image: label maps, embeddings, scores

The settings key hashes every setting that changes the output (mask generator and its
weights, levels, encoder name and weights, crop mode); device, precision and batch sizes do
not count. The image hash is SHA-256 of the decoded pixels, so renaming or re-encoding
an image losslessly keeps its entry. Each file is written to a temporary name and renamed
into place, so a crash never leaves a half file that looks done; a file thread reads the next
image and writes the last one's entry while the models work, so a kill loses at most the image
in flight and the one being written (an image reported done is on disk).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import warnings
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from lang_splat_vdb.encode import OpenCLIPEncoderConfig
from lang_splat_vdb.masks import MasksConfig, SAMMasksConfig

FORMAT_VERSION = 1


@dataclass
class ImageSemantics:
    """One image's 2D semantics.

    label_maps: [L, H, W] int32, per level the row of `embeddings` owning each pixel, -1 none.
    embeddings: [M, D] float32, unit norm, one per mask (rows shared by all levels).
    scores: [M] float32, the mask generator's confidence.
    levels: [L] level names. model_name / embed_dim: the encoder that made the embeddings.
    image_hash: SHA-256 of the pixels; source: the path it was read from.
    """

    label_maps: np.ndarray
    embeddings: np.ndarray
    scores: np.ndarray
    levels: Tuple[str, ...]
    model_name: str
    embed_dim: int
    image_hash: str
    source: str = ""

    @property
    def no_masks(self) -> bool:
        return self.embeddings.shape[0] == 0

    def save(self, path: Path) -> None:
        """Atomically: a temporary file in the same folder, fsynced, renamed into place."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        meta = {
            "levels": list(self.levels),
            "model_name": self.model_name,
            "embed_dim": self.embed_dim,
            "image_hash": self.image_hash,
            "source": self.source,
            "format": FORMAT_VERSION,
        }
        m = self.embeddings.shape[0]
        labels = self.label_maps.astype(np.int16 if m < np.iinfo(np.int16).max else np.int32)
        with open(tmp, "wb") as f:
            np.savez_compressed(
                f,
                label_maps=labels,
                embeddings=self.embeddings.astype(np.float32),
                scores=self.scores.astype(np.float32),
                meta=np.array(json.dumps(meta)),
            )
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: Path) -> "ImageSemantics":
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            return cls(
                label_maps=z["label_maps"].astype(np.int32),
                embeddings=z["embeddings"],
                scores=z["scores"],
                levels=tuple(meta["levels"]),
                model_name=meta["model_name"],
                embed_dim=int(meta["embed_dim"]),
                image_hash=meta["image_hash"],
                source=meta.get("source", ""),
            )


@dataclass
class Semantics2DSummary:
    """What a run did. Paths are as given; hashes name the cache files."""

    root: Path
    hashes: Dict[str, str] = field(default_factory=dict)
    computed: List[str] = field(default_factory=list)
    cached: List[str] = field(default_factory=list)
    no_masks: List[str] = field(default_factory=list)
    unreadable: Dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0

    def entry(self, image: Union[str, Path]) -> Path:
        """The cache file of an image of this run."""
        return self.root / f"{self.hashes[str(image)]}.npz"

    def load(self, image: Union[str, Path]) -> ImageSemantics:
        return ImageSemantics.load(self.entry(image))

    def __str__(self) -> str:
        n = len(self.hashes) + len(self.unreadable)
        return (
            f"{n} images: {len(self.computed)} computed, {len(self.cached)} from cache, "
            f"{len(self.no_masks)} without masks, {len(self.unreadable)} unreadable (skipped) "
            f"in {self.seconds:.1f} s; cache {self.root}"
        )


def read_image(path: Union[str, Path]) -> np.ndarray:
    """An image file as [H, W, 3] uint8 RGB (as nerfstudio reads it: no EXIF rotation)."""
    from PIL import Image

    with Image.open(path) as im:
        if im.mode.startswith("I;16") or im.mode == "I":
            # 16-bit greyscale (PNG, TIFF): Pillow's convert("RGB") clips it to 255, a white
            # image; keep its top 8 bits instead, as it does for 16-bit RGB.
            # (Mode "I" whose values all fit in 8 bits is taken as 8-bit.)
            values = np.asarray(im).astype(np.int64).clip(0, 65535)
            grey = (values if im.mode == "I" and values.max(initial=0) <= 255 else values >> 8).astype(np.uint8)
            return np.repeat(grey[..., None], 3, axis=2)
        return np.asarray(im.convert("RGB"), dtype=np.uint8)


def image_hash(image: np.ndarray) -> str:
    """SHA-256 of an [H, W, 3] uint8 image's shape and pixels (32 hex digits)."""
    image = np.ascontiguousarray(image)
    h = hashlib.sha256(f"{image.shape}:{image.dtype}:".encode())
    h.update(image.data)
    return h.hexdigest()[:32]


@dataclass
class Semantics2DConfig:
    """Masks + mask embeddings for every training image, cached on disk."""

    masks: MasksConfig = field(default_factory=SAMMasksConfig)
    """SAM (needs a checkpoint) or the weight-free Felzenszwalb fallback, chosen explicitly."""
    encoder: OpenCLIPEncoderConfig = field(default_factory=OpenCLIPEncoderConfig)
    cache_dir: Path = Path("semantics2d")
    """Folder of the cache; each combination of settings gets its own subfolder."""

    def setup(self) -> "Semantics2D":
        return Semantics2D(self)


class Semantics2D:
    """The stage with its cache; models are built on the first image not in the cache.

    generator / encoder: objects to use instead of building them from the config (anything
    with the MaskGenerator / MaskEncoder protocol, e.g. ground-truth masks of a synthetic
    scene); their settings() then key the cache.
    """

    def __init__(self, config: Semantics2DConfig, generator=None, encoder=None):
        self.config = config
        self.settings = {
            "format": FORMAT_VERSION,
            "masks": (generator or config.masks).settings(),
            "encoder": (encoder or config.encoder).settings(),
        }
        key = hashlib.sha256(json.dumps(self.settings, sort_keys=True).encode()).hexdigest()[:16]
        self.root = Path(config.cache_dir) / key
        self._generator = generator
        self._encoder = encoder

    @property
    def generator(self):
        if self._generator is None:
            self._generator = self.config.masks.setup()
        return self._generator

    @property
    def encoder(self):
        if self._encoder is None:
            self._encoder = self.config.encoder.setup()
        return self._encoder

    def entry(self, hash_: str) -> Path:
        return self.root / f"{hash_}.npz"

    def compute(self, image: np.ndarray, hash_: str = "", source: str = "") -> ImageSemantics:
        """Masks and embeddings of one image, not cached. image [H, W, 3] uint8."""
        masks = self.generator(image)
        emb = self.encoder.encode_masks(image, masks.segmentations)
        return ImageSemantics(
            label_maps=masks.label_maps.cpu().numpy().astype(np.int32),
            embeddings=emb.cpu().numpy().astype(np.float32),
            scores=masks.scores.cpu().numpy().astype(np.float32),
            levels=masks.levels,
            model_name=self.encoder.model_name,
            embed_dim=int(emb.shape[1]),
            image_hash=hash_ or image_hash(image),
            source=source,
        )

    def run(
        self,
        images: Sequence[Union[str, Path]],
        progress: bool = False,
        on_image: Optional[Callable[[str, str], None]] = None,
    ) -> Semantics2DSummary:
        """Every image's entry, computing those not in the cache.

        on_image(path, status) is called after each image with status "computed", "cached",
        or "unreadable" (e.g. for progress output).
        """
        t0 = time.time()
        self.root.mkdir(parents=True, exist_ok=True)
        self._write_settings()
        self._remove_stale_temporaries()
        summary = Semantics2DSummary(root=self.root)
        images = list(images)
        it = images
        if progress:
            from tqdm import tqdm

            it = tqdm(images, desc="masks + embeddings", unit="image")
        # One thread for the files: it reads and hashes the next image and writes the last
        # one's entry while the models work on this one. An image counts as done (summary,
        # on_image) once its entry is on disk, and callbacks come in the images' order.
        pending: Optional[Tuple[str, bool, Future]] = None  # the entry being written

        def finish_pending() -> None:
            nonlocal pending
            if pending is None:
                return
            key, no_masks, write = pending
            pending = None
            write.result()
            summary.computed.append(key)
            if no_masks:
                summary.no_masks.append(key)
            if on_image:
                on_image(key, "computed")

        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="semantics2d-files") as files:
            next_read = files.submit(_read_and_hash, images[0]) if images else None
            try:
                for i, path in enumerate(it):
                    key = str(path)
                    image, h, error = next_read.result()
                    next_read = files.submit(_read_and_hash, images[i + 1]) if i + 1 < len(images) else None
                    if error is not None:
                        finish_pending()
                        warnings.warn(f"skipping unreadable image {path} ({error})")
                        summary.unreadable[key] = error
                        if on_image:
                            on_image(key, "unreadable")
                        continue
                    summary.hashes[key] = h
                    entry = self.entry(h)
                    no_masks = _cached_entry_has_no_masks(entry) if entry.exists() else None
                    if no_masks is not None:
                        finish_pending()
                        summary.cached.append(key)
                        if no_masks:
                            summary.no_masks.append(key)
                        if on_image:
                            on_image(key, "cached")
                        continue
                    sem = self.compute(image, h, key)
                    finish_pending()
                    pending = (key, sem.no_masks, files.submit(sem.save, entry))
            finally:
                finish_pending()  # what was computed is kept, also when a later image fails
        summary.seconds = time.time() - t0
        return summary

    def load(self, image: Union[str, Path, np.ndarray]) -> ImageSemantics:
        """The cached entry of an image (path or pixels); KeyError if it was never computed."""
        pixels = read_image(image) if not isinstance(image, np.ndarray) else image
        entry = self.entry(image_hash(pixels))
        if not entry.exists():
            raise KeyError(f"no 2D semantics cached for {image if not isinstance(image, np.ndarray) else 'this image'} under {self.root}: run the stage first.")
        return ImageSemantics.load(entry)

    def _write_settings(self) -> None:
        path = self.root / "settings.json"
        if path.exists():
            return
        tmp = path.with_name(f".settings.json.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(self.settings, indent=2, sort_keys=True) + "\n")
        os.replace(tmp, path)

    def _remove_stale_temporaries(self) -> None:
        """Half-written files of processes that died (a live writer's are left alone)."""
        for tmp in self.root.glob(".*.tmp"):
            try:
                pid = int(tmp.name.rsplit(".", 2)[-2])
            except ValueError:
                continue
            if pid == os.getpid() or not _pid_alive(pid):
                tmp.unlink(missing_ok=True)


def _read_and_hash(path) -> Tuple[Optional[np.ndarray], str, Optional[str]]:
    """(pixels, hash, None), or (None, "", why) for an image that cannot be read."""
    try:
        image = read_image(path)
    except Exception as e:  # PIL raises OSError, ValueError, DecompressionBombError...
        return None, "", f"{type(e).__name__}: {e}"
    return image, image_hash(image), None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _cached_entry_has_no_masks(path: Path) -> Optional[bool]:
    """Whether a cached entry holds no masks; None (with a warning, the file removed) for an
    entry that cannot be read, e.g. cut short by a full disk or edited: it is computed again."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return z["embeddings"].shape[0] == 0
    except Exception as e:  # zipfile.BadZipFile, EOFError, OSError, KeyError, ValueError...
        warnings.warn(f"cache entry {path} is damaged ({type(e).__name__}: {e}); computing it again")
        path.unlink(missing_ok=True)
        return None


def semantics2d(
    images: Sequence[Union[str, Path]], config: Semantics2DConfig, progress: bool = True
) -> Semantics2DSummary:
    """The stage's entry: label maps + mask embeddings for every image, cached (see module doc)."""
    return config.setup().run(images, progress=progress)
