"""Settings files (configs/*.yaml): what they say is what `lsvdb embed` runs, and a wrong
name or value is refused by name before anything runs."""

from __future__ import annotations

import argparse
import dataclasses
import json
import warnings
from pathlib import Path

import pytest

from lang_splat_vdb.cli import add_embed_arguments, embed_config_from_args, main
from lang_splat_vdb.encode import OpenCLIPEncoderConfig, tiny_clip_config
from lang_splat_vdb.masks import FelzenszwalbMasksConfig, SAMMasksConfig
from lang_splat_vdb.scene import EmbedConfig
from lang_splat_vdb.settings import SettingsError, load_embed_config
from lang_splat_vdb.store import StoreConfig

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def embed_args(*argv) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_embed_arguments(parser)
    return parser.parse_args([str(a) for a in argv])


def test_every_shipped_file_loads():
    files = sorted(CONFIGS.glob("*.yaml"))
    assert {f.name for f in files} >= {"langsplat.yaml", "langsplat_fast_gpu.yaml", "tiny_cpu.yaml", "qdrant_server.yaml"}
    for f in files:
        assert isinstance(load_embed_config(f), EmbedConfig), f


def test_langsplat_yaml_is_the_defaults_written_out():
    cfg = load_embed_config(CONFIGS / "langsplat.yaml")
    assert cfg.masks == SAMMasksConfig(checkpoint=Path("sam_vit_h_4b8939.pth"))
    assert cfg.encoder == OpenCLIPEncoderConfig()
    defaults = EmbedConfig()
    assert (cfg.contributors_k, cfg.min_labelled_share, cfg.level) == (defaults.contributors_k,
                                                                       defaults.min_labelled_share, defaults.level)


def test_fast_gpu_file_differs_from_the_defaults_only_in_its_speed_settings():
    cfg = load_embed_config(CONFIGS / "langsplat_fast_gpu.yaml")
    changed = {f.name for f in dataclasses.fields(SAMMasksConfig)
               if getattr(cfg.masks, f.name) != getattr(SAMMasksConfig(), f.name)}
    assert changed == {"checkpoint", "image_encoder_bf16", "mask_decoder_bf16", "filter_on_low_res", "points_per_batch"}
    # none of the settings that decide which masks SAM proposes moved
    assert cfg.masks.points_per_side == 32 and cfg.masks.crop_n_layers == 1
    assert cfg.encoder.precision == "fp16" and cfg.encoder.model_name == "ViT-B-16"


def test_tiny_and_server_files():
    tiny = load_embed_config(CONFIGS / "tiny_cpu.yaml")
    assert tiny.masks == FelzenszwalbMasksConfig() and tiny.encoder == tiny_clip_config()
    server = load_embed_config(CONFIGS / "qdrant_server.yaml")
    assert server.store == StoreConfig(backend="remote", url="http://localhost:6333", collection="gaussians")
    assert server.masks is None and server.encoder is None  # the defaults, as with no file


def test_flags_change_only_what_they_name():
    fast = CONFIGS / "langsplat_fast_gpu.yaml"
    cfg = embed_config_from_args(embed_args("--settings", fast, "--sam-checkpoint", "/w/sam.pth", "--k", 4),
                                 load_embed_config(fast))
    assert cfg.masks.checkpoint == Path("/w/sam.pth") and cfg.contributors_k == 4
    assert cfg.masks.image_encoder_bf16 and cfg.masks.filter_on_low_res and cfg.masks.points_per_batch == 1024
    assert cfg.encoder.precision == "fp16"
    cfg = embed_config_from_args(embed_args("--mask-levels", "whole,part", "--device", "cpu"), load_embed_config(fast))
    assert cfg.masks.levels == ("whole", "part") and cfg.masks.mask_decoder_bf16
    assert cfg.masks.device == cfg.encoder.device == cfg.device == "cpu"
    # a flag that picks another generator replaces the file's
    cfg = embed_config_from_args(embed_args("--masks", "felzenszwalb"), load_embed_config(fast))
    assert cfg.masks == FelzenszwalbMasksConfig()
    with pytest.raises(ValueError, match="felzenszwalb takes no --sam-checkpoint"):
        embed_config_from_args(embed_args("--masks", "felzenszwalb", "--sam-checkpoint", "s.pth"))
    oracle = EmbedConfig(semantics="oracle", contributors_k=4)
    assert embed_config_from_args(embed_args(), oracle).semantics == "oracle"
    assert embed_config_from_args(embed_args("--semantics", "masks", "--tiny"), oracle).semantics == "masks"
    # no file: the defaults, as before settings files
    cfg = embed_config_from_args(embed_args("--sam-checkpoint", "s.pth"))
    assert cfg.masks == SAMMasksConfig(checkpoint=Path("s.pth")) and cfg.encoder == OpenCLIPEncoderConfig()


@pytest.mark.parametrize("text, words", [
    ("masks:\n  point_per_side: 16\n", "no setting masks.point_per_side (SAMMasksConfig knows:"),
    ("contributors_k: eight\n", "contributors_k='eight': give a whole number"),
    ("contributors_k: true\n", "give a whole number"),
    ("min_labelled_share: '0.5'\n", "min_labelled_share='0.5': give a number"),
    ("masks:\n  generator: sam2\n", "masks.generator='sam2': give one of sam, felzenszwalb"),
    ("masks:\n  model_type: vit_x\n", "masks.model_type='vit_x': give one of 'vit_h', 'vit_l', 'vit_b'"),
    ("masks:\n  points_per_batch: lots\n", "masks.points_per_batch='lots': give a whole number or null"),
    ("masks:\n  levels: default\n", "masks.levels='default': give a list"),
    ("encoder: big\n", "encoder: give a mapping of field names to values or the word tiny"),
    ("encoder:\n  background: [255, 255]\n", "encoder.background=[255, 255]: give a list of 3"),
    ("store:\n  index: faiss\n", "store.index='faiss': give one of"),
    ("- masks\n- encoder\n", "not a list"),
    ("masks: [unclosed\n", "is not valid YAML"),
])
def test_bad_settings_name_the_file_and_the_field(tmp_path, text, words):
    f = tmp_path / "mine.yaml"
    f.write_text(text)
    with pytest.raises(SettingsError) as e:
        load_embed_config(f)
    assert str(f) in str(e.value) and words in str(e.value), str(e.value)


def test_values_are_converted_to_the_fields_types(tmp_path):
    f = tmp_path / "mine.yaml"
    f.write_text("masks:\n  levels: [whole, part]\n  pred_iou_thresh: 1\n  checkpoint: ~/sam.pth\n"
                 "encoder:\n  background: [0, 0, 0]\n  pretrained: null\n")
    cfg = load_embed_config(f)
    assert cfg.masks.levels == ("whole", "part") and cfg.masks.pred_iou_thresh == 1.0
    assert isinstance(cfg.masks.pred_iou_thresh, float) and cfg.masks.checkpoint == Path("~/sam.pth").expanduser()
    assert cfg.encoder.background == (0, 0, 0) and cfg.encoder.pretrained is None
    (tmp_path / "empty.yaml").write_text("# nothing set\n")
    assert load_embed_config(tmp_path / "empty.yaml") == EmbedConfig()


def test_cli_embeds_with_a_settings_file_and_refuses_a_bad_one(tmp_path, capsys):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["synth", str(tmp_path / "data"), "--preset", "ci"]) == 0
        common = ["embed", "--ply", str(tmp_path / "data" / "scene.ply"), "--data", str(tmp_path / "data"), "--quiet"]
        assert main(common + ["--out", str(tmp_path / "run"), "--settings", str(CONFIGS / "tiny_cpu.yaml")]) == 0
        info = json.loads((tmp_path / "run" / "lsvdb_run.json").read_text())
        assert info["mapping"]["masks"]["generator"] == "felzenszwalb"
        assert "LSVDB-Tiny" in info["provenance"]["encoder_name"]
        capsys.readouterr()
        (tmp_path / "bad.yaml").write_text("masks:\n  generator: felzenszwalb\n  scael: 100\n")
        assert main(common + ["--out", str(tmp_path / "run2"), "--settings", str(tmp_path / "bad.yaml")]) == 2
        assert main(common + ["--out", str(tmp_path / "run2"), "--settings", str(tmp_path / "none.yaml")]) == 2
    err = capsys.readouterr().err
    assert "no setting masks.scael" in err and "none.yaml does not exist" in err and "Traceback" not in err
    assert not (tmp_path / "run2").exists()
