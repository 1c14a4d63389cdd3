"""A real browser on the real viewer: headless Chromium opens nerfstudio's viewer of a tiny
trained `ns-train langsplat-vdb` run, types a query into the language panel, and the
screenshot after it shows the highlight colour where the object is (pixels compared with the
screenshot before the query, inside the object's box as the ground truth puts it and the
viewer's camera projects it). Clear brings the frame back.

Needs Debian's chromium and chromium-driver (`apt-get install -y chromium chromium-driver`)
and selenium (pip); skipped without them. The viewer binds to 127.0.0.1 on a free port.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import socket
import tempfile
import threading
import time
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
import torch

CHROMIUM = next((p for p in (shutil.which("chromium"), shutil.which("chromium-browser")) if p), None)
CHROMEDRIVER = shutil.which("chromedriver")
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(CHROMIUM is None or CHROMEDRIVER is None,
                       reason="needs Debian's chromium and chromium-driver (apt-get install -y chromium chromium-driver)"),
]
webdriver = pytest.importorskip("selenium.webdriver", reason="needs selenium (pip install selenium)")
ns_method = pytest.importorskip("lang_splat_vdb.nerfstudio_method")

from lang_splat_vdb.query import LookupTextEncoder  # noqa: E402
from lang_splat_vdb.synthetic import make_scene, write_scene  # noqa: E402

CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    # WebGL without a GPU: SwiftShader, asked for explicitly (Chromium stopped falling back to it by itself).
    "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
)
TARGET = "astronaut"
MAGENTA = np.array([1.0, 0.0, 1.0])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout: float, what: str, step: float = 0.1):
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(step)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def concept_semantics(data):
    """A SemanticsFactory: each object's masks carry its concept's one-hot vector, and the
    pixels of no object one more mask with a vector of its own (the run's segmenter,
    Felzenszwalb, covers every pixel too)."""
    gt = json.loads((data / "ground_truth.json").read_text())
    concepts = sorted({o["label"] for o in gt["objects"]})
    dim = len(concepts) + 1  # the last axis is the background's
    vectors = torch.eye(dim)[[concepts.index(o["label"]) for o in gt["objects"]] + [len(concepts)]]
    background = len(gt["objects"])
    masks = {Path(im["file_path"]).name: data / im["instance_mask_path"] for im in gt["images"]}

    def factory(config, cameras, run_dir):
        from lang_splat_vdb.synthetic import read_instance_mask

        def view(c):
            inst = read_instance_mask(masks[Path(cameras.image_names[c]).name]).long() - 1
            return torch.where(inst < 0, background, inst), vectors

        return ns_method.SceneSemantics(view, dim, "oracle:concepts")

    return factory, LookupTextEncoder(concepts, np.eye(len(concepts), dim, dtype=np.float32))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny ns-train langsplat-vdb run (64x48 synthetic scene, 60 steps), embedded at its end."""
    import tyro
    from nerfstudio.configs.method_configs import AnnotatedBaseConfigUnion
    from nerfstudio.scripts.train import main

    root = tmp_path_factory.mktemp("browser")
    truth = make_scene("ci")
    data = write_scene(truth, root / "scene")
    # Seed splatfacto from every Gaussian's centre (a dense SfM cloud) rather than a tenth of
    # them: after a few steps the model is then sharp enough to tell objects apart on screen.
    from lang_splat_vdb.gaussians import write_point_cloud_ply

    write_point_cloud_ply(data / "sparse_pc.ply", truth.gaussians.means, truth.gaussians.rgb)
    factory, encoder = concept_semantics(data)
    args = [
        "langsplat-vdb", "--data", str(data), "--output-dir", str(root / "outputs"), "--experiment-name", "ci",
        "--timestamp", "run", "--max-num-iterations", "60", "--vis", "tensorboard",
        # 60 steps at splatfacto's opacity rate barely move the opacities from their initial
        # 0.1 (a haze); a faster rate makes the surfaces opaque, as a long run would.
        "--optimizers.opacities.optimizer.lr", "0.3",
        # One-hot concept vectors (not CLIP's narrow band): a Gaussian matches when most of
        # what its pixels saw was the object.
        "--pipeline.model.query-threshold", "0.7",
        "--pipeline.datamanager.cache-images", "cpu",
        "nerfstudio-data", "--eval-mode", "interval", "--eval-interval", "4",
        "pipeline.model.semantics.masks:felzenszwalb",
    ]  # fmt: skip
    config = tyro.cli(AnnotatedBaseConfigUnion, args=args)
    with mock.patch.object(ns_method, "cached_semantics2d", factory):
        main(config)
    import gc

    gc.collect()  # the trainer's model held the store open (one owner per store)
    return truth, data, root / "outputs" / "ci" / "langsplat-vdb" / "run", encoder


@pytest.fixture(scope="module")
def viewer(trained):
    """nerfstudio's viewer of the run, as ns-viewer starts it, in this process."""
    from nerfstudio.utils.eval_utils import eval_setup
    from nerfstudio.viewer.viewer import Viewer

    truth, data, run, encoder = trained
    config, pipeline, _, _ = eval_setup(run / "config.yml", test_mode="test")
    assert config.viewer.websocket_host == "127.0.0.1"  # our default
    config.viewer.websocket_port = free_port()
    pipeline.model.language_panel.text_encoder = encoder
    v = Viewer(config.viewer, log_filename=run / config.viewer.relative_log_filename,
               datapath=pipeline.datamanager.get_datapath(), pipeline=pipeline, train_lock=threading.Lock())
    v.init_scene(train_dataset=pipeline.datamanager.train_dataset, train_state="completed")
    v.control_panel._max_res.value = 256  # CPU rendering: keep frames small
    yield v, pipeline, config.viewer.websocket_port
    for sm in list(v.render_statemachines.values()):
        sm.running = False
    pipeline.model.language_panel.release_store()
    v.viser_server.stop()


@pytest.fixture(scope="module")
def browser():
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="lsvdb-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in CHROMIUM_FLAGS + (f"--user-data-dir={profile}", "--window-size=900,640"):
        opts.add_argument(flag)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    yield driver
    driver.quit()
    shutil.rmtree(profile, ignore_errors=True)


def canvas_rect(driver):
    """(left, top, width, height) in CSS pixels of the largest canvas: the 3D view."""
    return driver.execute_script(
        "let best=null; for (const c of document.querySelectorAll('canvas')) {"
        " const r=c.getBoundingClientRect(); if (!best || r.width*r.height > best[2]*best[3]) best=[r.left,r.top,r.width,r.height]; }"
        " return best;")


def screenshot(driver) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(driver.get_screenshot_as_png())).convert("RGB"), dtype=np.float32) / 255.0


def settled_frame(driver, rect, timeout=60.0):
    """A screenshot of the 3D view once two in a row, 1 s apart, are the same."""
    l, t, w, h = (int(round(x)) for x in rect)
    last = None
    deadline = time.time() + timeout
    while time.time() < deadline:
        shot = screenshot(driver)[t : t + h, l : l + w]
        if last is not None and np.abs(shot - last).max() < 2 / 255:
            return shot
        last = shot
        time.sleep(1.0)
    raise AssertionError("the 3D view did not settle")


def viewer_panel_debounce() -> float:
    from lang_splat_vdb.viewer_panel import DEBOUNCE_S

    return DEBOUNCE_S


def save_shots(**images):
    """Keep the screenshots where $LSVDB_BROWSER_SHOTS says (to look at a failure)."""
    folder = os.environ.get("LSVDB_BROWSER_SHOTS")
    if not folder:
        return
    from PIL import Image

    Path(folder).mkdir(parents=True, exist_ok=True)
    for name, img in images.items():
        Image.fromarray((np.clip(img, 0, 1) * 255).round().astype(np.uint8)).save(Path(folder) / f"{name}.png")


def project(points_viser, camera, w, h) -> np.ndarray:
    """Pixels [M, 2] of viser-frame points through the client's camera (OpenCV axes, vertical
    fov) onto a view of w x h pixels."""
    import viser.transforms as vtf

    R = vtf.SO3(np.asarray(camera.wxyz)).as_matrix()
    pc = (np.asarray(points_viser) - np.asarray(camera.position)) @ R
    f = (h / 2) / np.tan(camera.fov / 2)
    return np.stack([f * pc[:, 0] / pc[:, 2] + w / 2, f * pc[:, 1] / pc[:, 2] + h / 2], 1)


def test_a_typed_query_lights_up_the_object_in_the_browser(trained, viewer, browser):
    import viser.transforms as vtf
    from selenium.webdriver.common.by import By

    from lang_splat_vdb.reconstruct import DataparserTransform
    from lang_splat_vdb.viewer_panel import box_corners

    truth, data, run, _ = trained
    v, pipeline, port = viewer
    model = pipeline.model
    browser.get(f"http://127.0.0.1:{port}")
    client = wait_for(lambda: next(iter(v.viser_server.get_clients().values()), None), 60, "the browser to connect")

    # Look from the training camera that sees the most of the object, as a click on its frustum does.
    gt = json.loads((data / "ground_truth.json").read_text())
    k = truth.instances(TARGET)[0]
    pixels = {Path(im["file_path"]).name: im["object_pixels"][k] for im in gt["images"]}
    dataset = pipeline.datamanager.train_dataset
    idx = max(range(len(dataset)), key=lambda i: pixels[Path(dataset.image_filenames[i]).name])
    cam = dataset.cameras[idx]
    c2w = cam.camera_to_worlds.numpy()
    with client.atomic():
        client.camera.fov = float(2 * np.arctan(cam.height.item() / (2 * cam.fy.item())))
        client.camera.wxyz = (vtf.SO3.from_matrix(c2w[:3, :3]) @ vtf.SO3.from_x_radians(np.pi)).wxyz
        client.camera.position = c2w[:3, 3] * 10.0  # VISER_NERFSTUDIO_SCALE_RATIO
    # Standing where a training camera stood, its frustum's image would fill the view: hide them.
    browser.find_element(By.XPATH, "//button[normalize-space(.)='Hide Train Cams']").click()
    rect = canvas_rect(browser)
    wait_for(lambda: model.last_size is not None, 60, "a first render")
    before = settled_frame(browser, rect)

    # Type the query into the panel's Query box (the panel runs it after a pause).
    box = browser.find_element(By.XPATH, "//*[normalize-space(text())='Query']/following::input[1]")
    box.click()
    box.send_keys(TARGET)
    wait_for(lambda: model.highlight is not None and model.highlight_rendered is not None
             and model.highlight_rendered[0] is model.highlight, 60, "a render with the highlight")
    highlight, rendered = model.highlight_rendered
    print(f"query submitted -> highlighted frame rendered: {1e3 * (rendered - highlight.submitted):.0f} ms "
          f"(after the {viewer_panel_debounce()} s typing pause); panel: {model.language_panel.timings_ms}")
    after = settled_frame(browser, rect)

    # Where the object is: its ground-truth box (capture frame), through the dataparser
    # transform and the viewer's scale, projected by the browser's camera.
    t = DataparserTransform.read(run)
    obj = truth.objects[k]
    corners = torch.from_numpy(box_corners(obj.box_min.numpy(), obj.box_max.numpy()))
    h, w = after.shape[:2]
    # The client renders into the part of the canvas left of the control panel: its camera's
    # aspect says how wide that is, and its principal point is that part's centre.
    uv = project(t.to_training(corners).numpy() * 10.0, client.camera, h * client.camera.aspect, h)
    u0, v0 = np.floor(uv.min(0)) - 6
    u1, v1 = np.ceil(uv.max(0)) + 6
    vv, uu = np.mgrid[0:h, 0:w]
    inside = (uu >= u0) & (uu <= u1) & (vv >= v0) & (vv <= v1)
    assert inside.mean() < 0.5, "the object should fill only part of the view"

    save_shots(before=before, after=after, box=np.where(inside[..., None], after, after * 0.4))
    dist_before = np.linalg.norm(before - MAGENTA, axis=-1) / np.sqrt(3)
    dist_after = np.linalg.norm(after - MAGENTA, axis=-1) / np.sqrt(3)
    toward = dist_before - dist_after > 0.15  # pixels that took on the highlight colour
    view = np.zeros_like(inside)
    view[:, : int(h * client.camera.aspect)] = True  # left of the control panel
    frac_in, frac_out = toward[inside].mean(), toward[view & ~inside].mean()
    print(f"pixels toward the highlight: {frac_in:.0%} of the object's box, {frac_out:.0%} of the rest of the view; "
          f"closest to magenta before {dist_before.min():.2f}, after {dist_after.min():.2f}")
    # The box is the card's projected corners plus a margin: the card covers part of it, so
    # a highlight that stays on the object takes ~40% of the box (seen: 43%, 0% outside).
    assert frac_in > 0.3 and frac_in > 5 * frac_out
    assert dist_before[view].min() > 0.3 and np.mean(dist_after[inside] < 0.1) > 0.1  # the colour itself, where there was none

    # The panel lists the object (capture frame) and the 3D view labels it.
    page = browser.find_element(By.TAG_NAME, "body").text
    assert f"1. {TARGET}" in page and "Capture frame" in page
    best = model.language_panel.answer.objects[0]
    assert best.label == TARGET and np.all(best.centroid >= obj.box_min.numpy() - 0.05) \
        and np.all(best.centroid <= obj.box_max.numpy() + 0.05)

    # Clear: the highlight goes, the frame comes back.
    browser.find_element(By.XPATH, "//button[normalize-space(.)='Clear']").click()
    wait_for(lambda: model.highlight is None, 30, "the highlight to clear")
    time.sleep(1.0)
    cleared = settled_frame(browser, rect)
    back = np.linalg.norm(cleared - MAGENTA, axis=-1) / np.sqrt(3)
    assert (dist_before - back > 0.15)[view].mean() < 0.01
