"""The 2D stage's GPU benchmarks run here in their CPU modes, so that a GPU call (minutes of a
short lease: bench/device/semantics2d_runs.sh) never dies of a Python error, and they report
the fields bench/NOTES_gpu.md tells the next call to read."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_bench(script: str, *args: str, timeout: float = 300) -> None:
    out = subprocess.run([sys.executable, str(ROOT / "bench" / script), *args], capture_output=True, text=True,
                         cwd=ROOT, timeout=timeout)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-4000:]


def test_sam_encoder_bench_compares_ours_with_stock(tmp_path):
    run_bench("bench_sam_encoder.py", "--device", "cpu", "--model", "vit_b", "--depth", "1", "--size", "256",
              "--batch", "1", "--repeats", "1", "--out", str(tmp_path / "encoder.json"))
    result = json.loads((tmp_path / "encoder.json").read_text())
    (case,) = result["results"]
    assert case["ours_max_rel_diff_to_stock_float32"] < 1e-4
    assert case["ours"]["seconds_per_image"] > 0 and case["speedup"] > 0


def test_per_mask_work_and_files_without_models(tmp_path):
    run_bench("bench_semantics2d_gpu.py", "--per-mask-only", "--device", "cpu", "--height", "84", "--width", "130",
              "--masks-per-image", "12", "--out", str(tmp_path / "per_mask.json"))
    result = json.loads((tmp_path / "per_mask.json").read_text())
    work = result["sam_per_mask_work"]
    assert work["masks_per_image"] == 12 and work["label_map_rank_over_paint"] > 0
    assert work["seconds_per_image"] == pytest.approx(work["small_region_clean_up_s"] + work["label_maps_s"], abs=2e-4)
    assert result["files"]["write_entry_s"] > 0


@pytest.mark.slow
def test_semantics2d_bench_quick_run_reports_the_total_and_the_stage(tmp_path):
    run_bench("bench_semantics2d_gpu.py", "--quick", "--out", str(tmp_path / "quick.json"))
    result = json.loads((tmp_path / "quick.json").read_text())
    assert result["stage_run"]["computed"] == result["stage_run"]["images"] == 1
    parts = result["sam"]["seconds_per_image"] + result["sam_per_mask_work"]["seconds_per_image"] \
        + result["files"]["seconds_per_image"] + result["clip"]["seconds_per_image"]
    assert result["total"]["seconds"] == pytest.approx(parts, rel=0.01)
    assert result["total"]["seconds_for_180_images"] == pytest.approx(180 * parts, rel=0.01)
