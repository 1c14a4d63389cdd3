// Forward-only binding of gsplat 1.4.0's installed CUDA sources, for GPU benchmark runs:
// building all 24 of gsplat's kernels takes minutes of a short GPU lease, and the
// benchmarks and tests/gpu only need its forward render. Built by
// bench/bench_contributors_gpu.py --build-gsplat-fwd together with gsplat's own
// fully_fused_projection_fwd.cu, isect_tiles.cu, rasterize_to_pixels_fwd.cu and
// compute_sh_fwd.cu; loaded in place of `gsplat.csrc` (see GSPLAT_PREBUILT_SO).
#include "bindings.h"

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
    py::enum_<gsplat::CameraModelType>(m, "CameraModelType")
        .value("PINHOLE", gsplat::CameraModelType::PINHOLE)
        .value("ORTHO", gsplat::CameraModelType::ORTHO)
        .value("FISHEYE", gsplat::CameraModelType::FISHEYE)
        .export_values();
    m.def("fully_fused_projection_fwd", &gsplat::fully_fused_projection_fwd_tensor);
    m.def("isect_tiles", &gsplat::isect_tiles_tensor);
    m.def("isect_offset_encode", &gsplat::isect_offset_encode_tensor);
    m.def("rasterize_to_pixels_fwd", &gsplat::rasterize_to_pixels_fwd_tensor);
    m.def("compute_sh_fwd", &gsplat::compute_sh_fwd_tensor);
}
