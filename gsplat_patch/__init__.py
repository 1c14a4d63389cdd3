"""gsplat_patch: per-pixel contributors of Gaussian splats, and a torch rasteriser.

Follows gsplat 1.4.0's conventions (EWA projection, 16-pixel tiles, alpha clamped to
0.999, alpha < 1/255 skipped, a pixel stops once T would fall to 1e-4) so that its
weights reproduce gsplat's renders.

- :func:`contributors`: per pixel, the top-K Gaussian ids and weights w = alpha * T,
  [C, H, W, K]; CUDA kernel for CUDA tensors when built, torch otherwise.
- :func:`contributors_from_meta`: the same from the meta of a forward pass.
- :func:`rasterization`: torch stand-in for ``gsplat.rendering.rasterization`` (CPU).
- Stages: :func:`project_gaussians` -> :func:`intersect_tiles` -> :func:`rasterize_pixels`
  / :func:`rasterize_contributors`; :func:`spherical_harmonics` for SH colours.
"""

from .contributors import Contributors, contributors, contributors_from_meta, cuda_available
from .projection import Projection, project_gaussians
from .rasterize import (
    ALPHA_MAX,
    ALPHA_MIN,
    DEFAULT_CHUNK_ELEMS,
    TRANSMITTANCE_MIN,
    rasterization,
    rasterize_contributors,
    rasterize_pixels,
)
from .sh import spherical_harmonics
from .tiles import intersect_tiles, tile_grid

__all__ = [
    "Contributors",
    "contributors",
    "contributors_from_meta",
    "cuda_available",
    "Projection",
    "project_gaussians",
    "intersect_tiles",
    "tile_grid",
    "spherical_harmonics",
    "rasterize_pixels",
    "rasterize_contributors",
    "rasterization",
    "ALPHA_MAX",
    "ALPHA_MIN",
    "TRANSMITTANCE_MIN",
    "DEFAULT_CHUNK_ELEMS",
]
