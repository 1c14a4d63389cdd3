"""`lsvdb` as a user types it: synth -> embed -> query / export, and embed of a nerfstudio run."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import torch

from lang_splat_vdb import synthetic
from lang_splat_vdb.cli import main
from lang_splat_vdb.export import transform_gaussians
from lang_splat_vdb.gaussians import Gaussians
from lang_splat_vdb.scene import Scene, read_run_info


def lsvdb(capsys, *argv) -> tuple[int, str, str]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def inside(point, truth) -> bool:
    p = np.asarray(point)
    return bool(np.all(p >= truth.box_min.numpy()) and np.all(p <= truth.box_max.numpy()))


@pytest.fixture(scope="module")
def mapped(tmp_path_factory):
    """`lsvdb synth` then `lsvdb embed --ply --data` with oracle semantics (no model needed)."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("cli")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["synth", str(root / "data"), "--preset", "ci"]) == 0
        assert main(["embed", "--ply", str(root / "data" / "scene.ply"), "--data", str(root / "data"),
                     "--out", str(root / "run"), "--semantics", "oracle", "--quiet"]) == 0
    return synthetic.load_scene(root / "data"), root


def test_query_prints_objects_and_json(mapped, capsys):
    truth, root = mapped
    cat = truth.objects[truth.instances("cat")[0]]
    rc, out, _ = lsvdb(capsys, "query", root / "run", "cat")
    assert rc == 0 and "cat" in out and "capture frame" in out
    rc, out, _ = lsvdb(capsys, "query", root / "run", "cat; moon", "--json", "--members")
    assert rc == 0
    answer = json.loads(out)
    assert answer["text"] == "cat; moon" and answer["mode"] == "cosine" and set(answer["n_matches"]) == {"cat", "moon"}
    first_cat = next(o for o in answer["objects"] if o["label"] == "cat")
    assert inside(first_cat["centroid"], cat) and len(first_cat["member_ids"]) == first_cat["n_gaussians"]
    rc, out, _ = lsvdb(capsys, "query", root / "run", "cat", "--mode", "relevancy", "--threshold", "0.9", "--json")
    assert rc == 0 and inside(json.loads(out)["objects"][0]["centroid"], cat)


def test_export_writes_3dgs_plys(mapped, capsys):
    truth, root = mapped
    rc, out, _ = lsvdb(capsys, "export", root / "run", "cat", "--out", root / "cat.ply")
    assert rc == 0 and "cat.ply" in out
    g = Gaussians.read_ply(root / "cat.ply")
    cat = truth.objects[truth.instances("cat")[0]]
    assert inside(g.means.mean(0).numpy(), cat) or np.linalg.norm(g.means.mean(0).numpy() - cat.center.numpy()) < 0.15
    rc, out, _ = lsvdb(capsys, "export", root / "run", "cells", "--out", root / "cells.ply", "--each")
    assert rc == 0 and (root / "cells_0.ply").is_file() and (root / "cells_1.ply").is_file()
    rc, _, _ = lsvdb(capsys, "export", root / "run", "cells", "--out", root / "all.ply", "--matches")
    assert rc == 0 and Gaussians.read_ply(root / "all.ply").n >= Gaussians.read_ply(root / "cells_0.ply").n
    rc, _, _ = lsvdb(capsys, "export", root / "run", "cat; moon", "--out", root / "recoloured.ply", "--recoloured")
    assert rc == 0 and Gaussians.read_ply(root / "recoloured.ply").n == truth.gaussians.n


def test_errors_are_one_line_with_what_to_do(mapped, capsys, tmp_path):
    truth, root = mapped
    cases = [
        (["query", tmp_path / "nope", "cat"], "does not exist"),
        (["query", root / "data", "cat"], "lsvdb embed"),  # a dataset, not a run
        (["query", root / "run", ""], "empty"),
        (["query", root / "run", "cat", "--threshold", "3"], "threshold"),
        (["query", root / "run", "cat", "--limit", "0"], "limit"),
        (["export", root / "run", "cat", "--out", tmp_path / "x.ply", "--object", "7"], "objects"),
        (["embed"], "either"),
        (["embed", "--ply", root / "data" / "scene.ply", "--out", tmp_path / "r"], "--data"),
        (["embed", "--ply", root / "data" / "scene.ply", "--data", root / "data", "--out", tmp_path / "r"],
         "--sam-checkpoint"),
        (["embed", "--ply", root / "data" / "scene.ply", "--data", tmp_path, "--out", tmp_path / "r"], "transforms.json"),
        (["export", root / "run", "cat", "--out", tmp_path], "Is a directory"),  # an existing folder
        (["export", root / "run", "cat", "--out", root / "data" / "scene.ply" / "x.ply"], "check the path"),
        (["query", root / "data" / "scene.ply", "cat"], "is a file, not a folder"),
        (["query", tmp_path / "listed", "cat"], "not an object"),
    ]
    (tmp_path / "listed").mkdir()
    (tmp_path / "listed" / "lsvdb_run.json").write_text("[1, 2]")
    for argv, words in cases:
        rc, out, err = lsvdb(capsys, *argv)
        assert rc == 2 and words in err and "Traceback" not in err, (argv, err)
    with pytest.raises(SystemExit) as e:  # argparse's own usage error
        lsvdb(capsys, "serve", root / "run", "--port", "99999")
    assert e.value.code == 2 and "is not a port" in capsys.readouterr().err


def test_demo_and_synth_still_work(tmp_path, capsys):
    # The ci preset is too small for the tiny model's semantics (test_scene checks those on
    # "small"); here: the demo runs end to end, leaves a mapped run, and reports every query.
    rc, out, _ = lsvdb(capsys, "demo", "--out", tmp_path / "demo", "--preset", "ci")
    assert rc == 0 and "queries put their best object inside the right ground-truth box" in out
    assert (tmp_path / "demo" / "run" / "lsvdb_run.json").is_file()
    assert out.count("\n  ") >= 1 + len(synthetic.make_scene("ci", 0).concepts)  # header + a row per concept
    assert "a picture per query" in out
    assert len(list((tmp_path / "demo" / "exports").glob("*.png"))) == len(synthetic.load_scene(tmp_path / "demo" / "data").concepts)


@pytest.fixture(scope="module")
def splatfacto_run(mapped, splatfacto_run_folder):
    """A splatfacto run folder as ns-train lays it out (config.yml, dataparser_transforms.json,
    a checkpoint), holding the synthetic scene's Gaussians in nerfstudio's training frame."""
    from lang_splat_vdb.reconstruct import DataparserTransform

    truth, root = mapped
    data = root / "data"
    _, run, outputs = splatfacto_run_folder(data, root / "outputs")
    ctt = DataparserTransform.from_outputs(outputs).capture_to_training
    g = transform_gaussians(Gaussians.read_ply(data / "scene.ply"), ctt)
    n = g.n
    rest = torch.zeros(n, 15, 3)
    state = {
        "_model.gauss_params.means": g.means,
        "_model.gauss_params.scales": torch.log(g.scales),
        "_model.gauss_params.quats": g.quats,
        "_model.gauss_params.features_dc": g.sh[:, 0],  # sh_degree 3: the DC band itself
        "_model.gauss_params.features_rest": rest,
        "_model.gauss_params.opacities": torch.logit(g.opacities.clamp(1e-6, 1 - 1e-6))[:, None],
    }
    (run / "nerfstudio_models").mkdir()
    torch.save({"step": 29999, "pipeline": state}, run / "nerfstudio_models" / "step-000029999.ckpt")
    return run


@pytest.fixture(scope="module")
def embedded_splatfacto_run(splatfacto_run):
    """`lsvdb embed CONFIG.yml` on it (oracle semantics)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["embed", str(splatfacto_run / "config.yml"), "--semantics", "oracle", "--quiet"]) == 0
    return splatfacto_run


def test_embed_a_nerfstudio_run_and_query_it_in_the_capture_frame(mapped, embedded_splatfacto_run, capsys):
    truth, root = mapped
    splatfacto_run = embedded_splatfacto_run
    info = read_run_info(splatfacto_run)  # by default the run goes into the nerfstudio run's folder
    assert info["scene"]["kind"] == "nerfstudio" and info["frames"]["model"] == "training"
    assert (splatfacto_run / "store" / "manifest.json").is_file()
    moon = truth.objects[truth.instances("moon")[0]]
    with Scene.open(splatfacto_run) as ns, Scene.open(root / "run") as ply:
        np.testing.assert_allclose(ns.xyz, ply.xyz, atol=1e-4)  # capture frame, both
        a, b = ns.query("moon")[0], ply.query("moon")[0]
        assert inside(a.centroid, moon)
        np.testing.assert_allclose(a.centroid, b.centroid, atol=0.01)  # 1 cm; the training views are a subset
        t = ns.query("moon", frame="training")[0]
        assert np.linalg.norm(t.centroid - ns.to_frame(a.centroid[None], "training")[0]) < 0.01 * float(
            np.cbrt(abs(np.linalg.det(ns.capture_to_training[:3, :3]))))
    rc, out, _ = lsvdb(capsys, "query", splatfacto_run, "moon", "--json", "--frame", "training")
    assert rc == 0 and json.loads(out)["objects"][0]["frame"] == "training"


def test_a_langsplat_vdb_run_opens_from_its_own_config(mapped, embedded_splatfacto_run, tmp_path):
    """An `ns-train langsplat-vdb` run (store in RUN/store, no lsvdb_run.json) is a mapped
    run too: its config.yml names the encoder and the store."""
    import shutil

    from lang_splat_vdb.encode import tiny_clip_config
    from lang_splat_vdb.nerfstudio_method import langsplat_vdb_trainer_config

    truth, root = mapped
    config = langsplat_vdb_trainer_config()
    config.pipeline.datamanager.data = root / "data"
    config.pipeline.model.semantics.encoder = tiny_clip_config(device="cpu")  # 64-d, as the oracle store
    config.output_dir = tmp_path / "outputs"
    config.timestamp = "t1"
    config.set_timestamp()
    config.save_config()
    run = config.get_base_dir()
    for name in ("dataparser_transforms.json", "nerfstudio_models", "store"):
        src = embedded_splatfacto_run / name
        (shutil.copytree if src.is_dir() else shutil.copy)(src, run / name)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with Scene.open(run, device="cpu") as ns, Scene.open(root / "run") as ply:
            assert ns.info["scene"]["kind"] == "nerfstudio" and ns.threshold_for("cosine") == 0.26
            np.testing.assert_allclose(ns.xyz, ply.xyz, atol=1e-4)
            assert ns.answer("moon", threshold=-1, limit=10).matches["moon"][0].size == 10


def test_view_binds_the_viewer_to_this_machine_unless_told(monkeypatch, tmp_path, capsys):
    from nerfstudio.scripts.viewer import run_viewer

    started = []
    monkeypatch.setattr(run_viewer.RunViewer, "main", lambda self: started.append(
        (self.load_config, self.viewer.websocket_host, self.viewer.websocket_port)))
    config = tmp_path / "config.yml"
    config.write_text("")
    assert lsvdb(capsys, "view", config)[0] == 0
    assert lsvdb(capsys, "view", config, "--host", "0.0.0.0", "--port", "7010")[0] == 0
    assert started == [(config, "127.0.0.1", 7007), (config, "0.0.0.0", 7010)]
    rc, _, err = lsvdb(capsys, "view", tmp_path / "nope.yml")
    assert rc == 2 and "nope.yml" in err and "config.yml" in err and len(started) == 2
