"""What the GPU micro-benchmarks share: waiting for the device, and summarising timings and errors.

Imported by the scripts in bench/ (run as `python bench/<script>.py`, so this folder is on sys.path).
"""

from __future__ import annotations

import numpy as np
import torch


def sync(device: torch.device) -> None:
    """Wait for the device's queued work, so that a wall-clock interval covers it."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def stats(times) -> dict:
    """Median, 10th and 90th percentile of timings in seconds, and how many there were."""
    t = np.asarray(times)
    return {"median_s": round(float(np.median(t)), 5), "p10_s": round(float(np.percentile(t, 10)), 5),
            "p90_s": round(float(np.percentile(t, 90)), 5), "runs": len(t)}


def relative_error(got: torch.Tensor, want: torch.Tensor) -> float:
    """Largest absolute difference, relative to the largest magnitude of `want`."""
    return float((got.float() - want.float()).abs().max() / want.float().abs().max())
