// Python binding of the contributors kernel (contributors.cu). Checks what the kernel
// assumes; gsplat_patch/_cuda.py checks shapes first with messages for users, so these
// only guard against callers that skip it.

#include <torch/extension.h>

#include <tuple>

namespace lsvdb {
std::tuple<torch::Tensor, torch::Tensor> contributors_fwd_cuda(
    const torch::Tensor &means2d,
    const torch::Tensor &conics,
    const torch::Tensor &opacities,
    const torch::Tensor &isect_offsets,
    const torch::Tensor &flatten_ids,
    int64_t width,
    int64_t height,
    int64_t tile_size,
    int64_t K
);
}  // namespace lsvdb

namespace {

void check(const torch::Tensor &t, const char *name, c10::ScalarType dtype) {
    TORCH_CHECK(t.is_cuda(), name, " must be a CUDA tensor");
    TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
    TORCH_CHECK(t.scalar_type() == dtype, name, " has dtype ", t.scalar_type(), ", expected ", dtype);
}

std::tuple<torch::Tensor, torch::Tensor> contributors_fwd(
    const torch::Tensor &means2d,
    const torch::Tensor &conics,
    const torch::Tensor &opacities,
    const torch::Tensor &isect_offsets,
    const torch::Tensor &flatten_ids,
    int64_t width,
    int64_t height,
    int64_t tile_size,
    int64_t K
) {
    check(means2d, "means2d", torch::kFloat32);
    check(conics, "conics", torch::kFloat32);
    check(opacities, "opacities", torch::kFloat32);
    check(isect_offsets, "isect_offsets", torch::kInt32);
    check(flatten_ids, "flatten_ids", torch::kInt32);
    TORCH_CHECK(means2d.dim() == 3 && means2d.size(2) == 2, "means2d must be [C, N, 2]");
    TORCH_CHECK(conics.dim() == 3 && conics.size(2) == 3, "conics must be [C, N, 3]");
    TORCH_CHECK(opacities.dim() == 2, "opacities must be [C, N]");
    TORCH_CHECK(isect_offsets.dim() == 3, "isect_offsets must be [C, tile_h, tile_w]");
    TORCH_CHECK(K >= 1 && K <= 64, "K must be in 1..64, got ", K);
    TORCH_CHECK(tile_size >= 1 && tile_size <= 16, "tile_size must be in 1..16, got ", tile_size);
    TORCH_CHECK(flatten_ids.numel() < (int64_t)INT32_MAX, "too many intersections for int32");
    TORCH_CHECK(
        means2d.size(0) * means2d.size(1) < (int64_t)INT32_MAX, "C * N must fit in int32"
    );
    return lsvdb::contributors_fwd_cuda(
        means2d, conics, opacities, isect_offsets, flatten_ids, width, height, tile_size, K
    );
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
    m.def(
        "contributors_fwd",
        &contributors_fwd,
        "Per-pixel top-K contributor ids [C,H,W,K] int64 and weights [C,H,W,K] float32"
    );
}
