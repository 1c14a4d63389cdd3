"""2D semantics stage: label maps + embeddings per image, cached, resumable, with meaning."""

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from lang_splat_vdb.encode import tiny_clip_config
from lang_splat_vdb.masks import FelzenszwalbMasksConfig, Masks
from lang_splat_vdb.semantics2d import ImageSemantics, Semantics2D, Semantics2DConfig, image_hash, semantics2d

ROOT = Path(__file__).resolve().parents[1]


def config(cache_dir, **encoder):
    return Semantics2DConfig(masks=FelzenszwalbMasksConfig(scale=200), encoder=tiny_clip_config(device="cpu", **encoder), cache_dir=cache_dir)


def photo(name, size=(64, 48)):
    import skimage.data

    im = np.asarray(getattr(skimage.data, name)())
    if im.ndim == 2:
        im = np.stack([im] * 3, -1)
    return np.asarray(Image.fromarray(im[..., :3]).resize(size, Image.BILINEAR))


def write_images(folder: Path, n: int, shift: int = 0) -> list:
    folder.mkdir(parents=True, exist_ok=True)
    names = ["chelsea", "astronaut", "coffee", "rocket", "coins", "camera", "moon", "immunohistochemistry"]
    paths = []
    for i in range(n):
        p = folder / f"frame_{i:05d}.png"
        img = photo(names[i % len(names)])
        img = np.roll(img, 3 * i + shift, axis=1)  # distinct pixels per frame
        Image.fromarray(img).save(p)
        paths.append(p)
    return paths


def test_entries_have_label_maps_embeddings_and_model(tmp_path):
    paths = write_images(tmp_path / "images", 3)
    summary = semantics2d(paths, config(tmp_path / "cache"), progress=False)
    assert summary.computed == [str(p) for p in paths] and not summary.cached and not summary.unreadable
    for p in paths:
        sem = summary.load(p)
        assert sem.label_maps.shape == (1, 48, 64) and sem.label_maps.dtype == np.int32
        m = sem.embeddings.shape[0]
        assert m > 0 and sem.embeddings.shape == (m, 64) and sem.embed_dim == 64
        assert sem.model_name == "LSVDB-Tiny" and sem.levels == ("default",)
        np.testing.assert_allclose(np.linalg.norm(sem.embeddings, axis=1), 1.0, atol=1e-5)
        assert sem.label_maps.min() >= -1 and sem.label_maps.max() == m - 1
        assert sem.image_hash == image_hash(np.asarray(Image.open(p).convert("RGB")))
    assert (summary.root / "settings.json").exists()


def test_rerun_uses_cache_without_building_models(tmp_path):
    paths = write_images(tmp_path / "images", 3)
    cfg = config(tmp_path / "cache")
    first = cfg.setup().run(paths)
    stage = cfg.setup()
    second = stage.run(paths + write_images(tmp_path / "more", 1, shift=1))
    assert second.cached == [str(p) for p in paths] and len(second.computed) == 1
    again = cfg.setup()
    third = again.run(paths)
    assert len(third.cached) == 3 and not third.computed
    assert again._generator is None and again._encoder is None  # nothing loaded for a cached run
    np.testing.assert_array_equal(first.load(paths[0]).embeddings, third.load(paths[0]).embeddings)
    # Same pixels under another name: the same entry.
    copy = tmp_path / "renamed.png"
    copy.write_bytes(paths[1].read_bytes())
    assert again.run([copy]).cached == [str(copy)]


def test_settings_that_change_embeddings_change_the_cache_folder(tmp_path):
    a = config(tmp_path).setup().root
    assert a == config(tmp_path, batch_size=3).setup().root
    assert a != config(tmp_path, crop="box").setup().root
    levels = Semantics2DConfig(masks=FelzenszwalbMasksConfig(levels=("whole", "part")), encoder=tiny_clip_config(), cache_dir=tmp_path)
    assert a != levels.setup().root


def test_unreadable_image_is_skipped_with_warning_and_counted(tmp_path):
    paths = write_images(tmp_path / "images", 2)
    broken = tmp_path / "images" / "broken.png"
    broken.write_bytes(b"not a png")
    with pytest.warns(UserWarning, match="skipping unreadable image .*broken.png"):
        summary = config(tmp_path / "cache").setup().run([paths[0], broken, paths[1]])
    assert list(summary.unreadable) == [str(broken)]
    assert summary.computed == [str(paths[0]), str(paths[1])]
    assert "1 unreadable" in str(summary)


class NoMasks:
    """A mask generator that finds nothing (a blank wall)."""

    levels = ("default",)

    def settings(self):
        return {"generator": "none"}

    def __call__(self, image):
        h, w = image.shape[:2]
        return Masks(torch.zeros(0, h, w, dtype=torch.bool), torch.zeros(0), torch.full((1, h, w), -1, dtype=torch.int32), self.levels)


def test_a_damaged_cache_entry_is_computed_again_with_a_warning(tmp_path):
    paths = write_images(tmp_path / "images", 2)
    cfg = config(tmp_path / "cache")
    first = cfg.setup().run(paths)
    entry = cfg.setup().entry(first.hashes[str(paths[0])])
    entry.write_bytes(entry.read_bytes()[:100])  # cut short, as by a full disk
    with pytest.warns(UserWarning, match="cache entry .* is damaged"):
        again = cfg.setup().run(paths)
    assert again.computed == [str(paths[0])] and again.cached == [str(paths[1])]
    np.testing.assert_array_equal(again.load(paths[0]).embeddings, first.load(paths[0]).embeddings)


def test_16_bit_greyscale_images_keep_their_pixels(tmp_path):
    """Pillow's convert("RGB") clips 16-bit grey to 255 (a white image); the top 8 bits stay."""
    from lang_splat_vdb.semantics2d import read_image

    grey = (np.arange(48 * 64).reshape(48, 64) * 21).astype(np.uint16)
    Image.fromarray(grey).save(tmp_path / "g16.png")
    img = read_image(tmp_path / "g16.png")
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8
    np.testing.assert_array_equal(img[..., 0], grey >> 8)
    assert (img[..., 0] == img[..., 2]).all()


def test_image_without_masks_is_recorded_not_an_error(tmp_path):
    paths = write_images(tmp_path / "images", 1)
    cfg = config(tmp_path / "cache")
    summary = Semantics2D(cfg, generator=NoMasks()).run(paths)
    assert summary.no_masks == [str(paths[0])]
    sem = summary.load(paths[0])
    assert sem.no_masks and sem.embeddings.shape == (0, 64) and (sem.label_maps == -1).all()
    assert Semantics2D(cfg, generator=NoMasks()).run(paths).no_masks == [str(paths[0])]  # from cache too


class FailsOn:
    """The fallback mask generator, raising on one image (by its top-left pixel)."""

    def __init__(self, bad: np.ndarray):
        self.inner = FelzenszwalbMasksConfig(scale=200).setup()
        self.levels, self.bad = self.inner.levels, bad

    def settings(self):
        return self.inner.settings()

    def __call__(self, image):
        if np.array_equal(image, self.bad):
            raise RuntimeError("out of memory (test)")
        return self.inner(image)


def test_done_means_on_disk_in_the_images_order(tmp_path):
    """Entries are written while the next image is computed: an image is reported (and
    summarised) only once its entry is on disk, and reports keep the images' order."""
    paths = write_images(tmp_path / "images", 5)
    cfg = config(tmp_path / "cache")
    cfg.setup().run(paths[1:2])  # one cached in the middle
    broken = tmp_path / "images" / "broken.png"
    broken.write_bytes(b"not a png")
    order = [paths[0], paths[1], broken, paths[2], paths[3], paths[4]]
    stage = cfg.setup()
    hashes = {str(p): image_hash(np.asarray(Image.open(p).convert("RGB"))) for p in paths}
    seen = []

    def on_image(key, status):
        seen.append((key, status))
        if status != "unreadable":
            assert stage.entry(hashes[key]).exists(), key

    with pytest.warns(UserWarning, match="unreadable"):
        summary = stage.run(order, on_image=on_image)
    expected = ["computed", "cached", "unreadable", "computed", "computed", "computed"]
    assert seen == [(str(p), s) for p, s in zip(order, expected)]
    assert summary.computed == [str(p) for p in (paths[0], paths[2], paths[3], paths[4])]


def test_an_error_keeps_every_image_computed_before_it(tmp_path):
    paths = write_images(tmp_path / "images", 4)
    cfg = config(tmp_path / "cache")
    bad = np.asarray(Image.open(paths[2]).convert("RGB"))
    stage = Semantics2D(cfg, generator=FailsOn(bad))
    with pytest.raises(RuntimeError, match="out of memory"):
        stage.run(paths)
    # Images 0 and 1 are on disk (1 was being written while 2 failed); a re-run computes the rest.
    assert len(list(stage.root.glob("*.npz"))) == 2
    summary = cfg.setup().run(paths)
    assert summary.cached == [str(p) for p in paths[:2]] and summary.computed == [str(p) for p in paths[2:]]


def test_kill_mid_run_loses_at_most_the_image_in_flight(tmp_path):
    paths = write_images(tmp_path / "images", 8)
    cache = tmp_path / "cache"
    child = textwrap.dedent(
        f"""
        import sys
        from pathlib import Path
        sys.path.insert(0, {str(ROOT)!r})
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_semantics2d import config
        paths = sorted(Path({str(tmp_path / "images")!r}).glob("*.png"))
        config(Path({str(cache)!r})).setup().run(paths, on_image=lambda p, s: print("done", p, flush=True))
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    done = []
    for line in proc.stdout:
        if line.startswith("done"):
            done.append(line.split()[1])
            if len(done) == 3:
                os.kill(proc.pid, signal.SIGKILL)  # mid-run, while the 4th image is in flight
                break
    proc.wait()
    stage = config(cache).setup()
    entries = sorted(stage.root.glob("*.npz"))
    assert 3 <= len(entries) <= 4  # the three reported, maybe the one in flight had just landed
    for e in entries:
        ImageSemantics.load(e)  # every file that looks done is whole
    summary = stage.run(paths)
    assert set(done) <= set(summary.cached)
    assert len(summary.cached) == len(entries) and len(summary.computed) == 8 - len(entries)
    assert not list(stage.root.glob(".*.tmp"))


def test_cat_pixels_carry_an_embedding_nearest_the_word_cat(tmp_path):
    """Every concept's photo on a grey wall, fallback masks, the tiny model: the cat's
    pixels carry an embedding whose nearest word is "cat", and so for nearly every photo."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("train_tiny_clip", ROOT / "scripts" / "train_tiny_clip.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    words = list(script.CONCEPTS)
    cols, tw, th, gap = 7, 80, 64, 16
    img = np.full((2 * (th + gap) + gap, cols * (tw + gap) + gap, 3), 110, np.uint8)
    centres = []
    for i, source in enumerate(script.CONCEPTS.values()):
        r, c = divmod(i, cols)
        y, x = gap + r * (th + gap), gap + c * (tw + gap)
        img[y : y + th, x : x + tw] = np.asarray(Image.fromarray(script.load_photo(source)).resize((tw, th), Image.BILINEAR))
        centres.append((y + th // 2, x + tw // 2))
    path = tmp_path / "wall.png"
    Image.fromarray(img).save(path)
    cfg = Semantics2DConfig(masks=FelzenszwalbMasksConfig(scale=500, min_area_fraction=0.01), encoder=tiny_clip_config(device="cpu"),
                            cache_dir=tmp_path / "cache")
    stage = cfg.setup()
    sem = stage.run([path]).load(path)
    txt = stage.encoder.encode_text(words).numpy()
    nearest = [words[int(np.argmax(txt @ sem.embeddings[sem.label_maps[0, y, x]]))] for y, x in centres]
    assert nearest[words.index("cat")] == "cat"
    assert sum(n == w for n, w in zip(nearest, words)) >= 10, nearest
