// Per-pixel top-K contributors of a Gaussian splat render: ids and weights w = alpha * T.
//
// Written for lang-splat-vdb from the published EWA-splatting maths; it follows the
// conventions of gsplat 1.4.0's forward rasteriser (constants below) so that the weights
// sum to gsplat's rendered alpha and, multiplied by colours, to its rendered RGB.
//
// Layout: one block per 16x16 image tile, one thread per pixel. The tile's depth-sorted
// Gaussian list (isect_offsets / flatten_ids from gsplat's tile intersection) is staged
// through shared memory in batches of one Gaussian per thread. Each thread keeps its K
// largest weights in registers as a list sorted descending (K is a template parameter so
// that every index into the list is a compile-time constant and nothing goes to local
// memory); a requested K is served by the list of the next size in 4, 8, 16, 32, 64 and
// its first K entries written (the top K of the top KMAX are the top K). No global pair
// list is ever formed.
//
// Early exits, all exact (they never change the output):
//  - a pixel is done when the transmittance would fall to <= 1e-4 (gsplat's rule: that
//    Gaussian is not counted);
//  - a pixel is also done once its list is full and T <= the smallest kept weight: every
//    later Gaussian has w = alpha * T' < T' <= T, so none can enter the top K;
//  - the block stops fetching batches once every pixel of the tile is done.

#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/types.h>

#include <cstdint>

namespace lsvdb {

// Constants of gsplat 1.4.0's rasterize_to_pixels forward pass (checked against its source).
constexpr float kAlphaMax = 0.999f;         // alpha = min(0.999, opacity * exp(-sigma))
constexpr float kAlphaMin = 1.0f / 255.0f;  // alpha < 1/255: skipped
constexpr float kTransmittanceMin = 1e-4f;  // next_T <= 1e-4: pixel done, Gaussian not counted

constexpr int kMaxBlock = 256;  // 16 x 16 pixels; bounds registers for K = 64

// One Gaussian as staged in shared memory: two 16-byte words so that a thread reads each
// with one vector load (every thread reads the same element: a broadcast, no conflicts).
struct __align__(16) StagedGaussian {
    float4 xy_opacity_id;  // mean x, mean y, opacity, Gaussian id (int bits)
    float4 conic;          // a, b, c of the inverse 2D covariance, unused
};

template <int KMAX>
__global__ void __launch_bounds__(kMaxBlock) contributors_fwd_kernel(
    const int n_cameras,
    const int n_gaussians,       // N: flatten_ids index camera * N + gaussian
    const int n_isects,
    const float2 *__restrict__ means2d,    // [C, N, 2]
    const float *__restrict__ conics,      // [C, N, 3]
    const float *__restrict__ opacities,   // [C, N]
    const int32_t *__restrict__ tile_offsets,  // [C, tile_h, tile_w]
    const int32_t *__restrict__ flatten_ids,   // [n_isects]
    const int width,
    const int height,
    const int tile_size,
    const int tile_w,
    const int tile_h,
    const int K,                 // 1 <= K <= KMAX: how many to write
    int64_t *__restrict__ out_ids,  // [C, H, W, K]
    float *__restrict__ out_w       // [C, H, W, K]
) {
    extern __shared__ StagedGaussian staged[];  // [block size]

    const int tiles_per_camera = tile_w * tile_h;
    const int block_id = blockIdx.x;  // camera * tiles_per_camera + tile
    const int camera = block_id / tiles_per_camera;
    const int tile = block_id - camera * tiles_per_camera;
    const int tile_y = tile / tile_w;
    const int tile_x = tile - tile_y * tile_w;

    const int block_size = blockDim.x;  // tile_size * tile_size
    const int tid = threadIdx.x;
    const int row = tile_y * tile_size + tid / tile_size;
    const int col = tile_x * tile_size + tid % tile_size;
    const bool inside = row < height && col < width;
    const float px = (float)col + 0.5f;
    const float py = (float)row + 0.5f;

    const int range_start = tile_offsets[block_id];
    const int range_end =
        block_id == n_cameras * tiles_per_camera - 1 ? n_isects : tile_offsets[block_id + 1];
    const int camera_base = camera * n_gaussians;

    float w[KMAX];
    int32_t ids[KMAX];
#pragma unroll
    for (int k = 0; k < KMAX; ++k) {
        w[k] = 0.0f;
        ids[k] = -1;
    }
    float T = 1.0f;
    // Threads outside the image still help stage Gaussians, so they stay until the end.
    bool done = !inside;

    for (int batch_start = range_start; batch_start < range_end; batch_start += block_size) {
        // Also the barrier that keeps the previous batch alive until everyone has read it.
        if (__syncthreads_count(done) == block_size) {
            break;
        }
        const int idx = batch_start + tid;
        if (idx < range_end) {
            const int g = flatten_ids[idx];
            const float2 xy = means2d[g];
            const float *c = conics + 3 * (int64_t)g;
            StagedGaussian s;
            s.xy_opacity_id =
                make_float4(xy.x, xy.y, opacities[g], __int_as_float(g - camera_base));
            s.conic = make_float4(c[0], c[1], c[2], 0.0f);
            staged[tid] = s;
        }
        __syncthreads();

        const int batch_size = min(block_size, range_end - batch_start);
        for (int t = 0; t < batch_size && !done; ++t) {
            const float4 a = staged[t].xy_opacity_id;
            const float4 q = staged[t].conic;
            const float dx = a.x - px;
            const float dy = a.y - py;
#ifndef LSVDB_FAST_MATH
            // Rounded op by op in the rule's order, never fused into FMAs: the torch path
            // computes exactly this, so the 1/255 and 1e-4 cut-offs fall the same way.
            const float sigma = __fadd_rn(
                __fmul_rn(0.5f, __fadd_rn(__fmul_rn(__fmul_rn(q.x, dx), dx),
                                          __fmul_rn(__fmul_rn(q.z, dy), dy))),
                __fmul_rn(__fmul_rn(q.y, dx), dy));
            if (sigma < 0.0f) {
                continue;
            }
            // expf, not __expf (gsplat builds with --use_fast_math): as accurate as torch.exp.
            const float alpha = fminf(kAlphaMax, a.z * expf(-sigma));
#else
            // Benchmark-only variant (bench_contributors_gpu.py): FMAs and __expf, as gsplat
            // builds; measures what the exactness above costs. Not equal to the torch path.
            const float sigma = 0.5f * (q.x * dx * dx + q.z * dy * dy) + q.y * dx * dy;
            if (sigma < 0.0f) {
                continue;
            }
            const float alpha = fminf(kAlphaMax, a.z * __expf(-sigma));
#endif
            if (alpha < kAlphaMin) {
                continue;
            }
            const float next_T = T * (1.0f - alpha);
            if (next_T <= kTransmittanceMin) {
                done = true;
                break;
            }
            float wn = alpha * T;
            if (wn > w[KMAX - 1]) {
                // Sorted insertion, one bubble pass; strict '>' keeps the earlier (nearer)
                // Gaussian first among equal weights.
                int32_t gn = __float_as_int(a.w);
#pragma unroll
                for (int k = 0; k < KMAX; ++k) {
                    const bool take = wn > w[k];
                    const float tw = w[k];
                    const int32_t ti = ids[k];
                    w[k] = take ? wn : tw;
                    ids[k] = take ? gn : ti;
                    wn = take ? tw : wn;
                    gn = take ? ti : gn;
                }
            }
            T = next_T;
            if (T <= w[KMAX - 1]) {
                // List full and no later Gaussian can outweigh its last entry.
                done = true;
                break;
            }
        }
    }

    if (!inside) {
        return;
    }
    const int64_t pix = ((int64_t)camera * height + row) * width + col;
    int64_t *ids_out = out_ids + pix * K;
    float *w_out = out_w + pix * K;
    if (K == KMAX && (KMAX % 4) == 0) {
        // Full 16-byte stores: the rows of K ids / weights are 16-byte aligned here.
#pragma unroll
        for (int k = 0; k < KMAX; k += 2) {
            reinterpret_cast<longlong2 *>(ids_out)[k / 2] =
                make_longlong2((long long)ids[k], (long long)ids[k + 1]);
        }
#pragma unroll
        for (int k = 0; k < KMAX; k += 4) {
            reinterpret_cast<float4 *>(w_out)[k / 4] =
                make_float4(w[k], w[k + 1], w[k + 2], w[k + 3]);
        }
    } else {
#pragma unroll
        for (int k = 0; k < KMAX; ++k) {
            if (k < K) {
                ids_out[k] = (int64_t)ids[k];
                w_out[k] = w[k];
            }
        }
    }
}

template <int KMAX>
static void launch(
    const torch::Tensor &means2d,
    const torch::Tensor &conics,
    const torch::Tensor &opacities,
    const torch::Tensor &isect_offsets,
    const torch::Tensor &flatten_ids,
    int width,
    int height,
    int tile_size,
    int K,
    torch::Tensor &out_ids,
    torch::Tensor &out_w
) {
    const int C = (int)isect_offsets.size(0);
    const int tile_h = (int)isect_offsets.size(1);
    const int tile_w = (int)isect_offsets.size(2);
    const int N = (int)means2d.size(1);
    const int n_isects = (int)flatten_ids.numel();
    const int block = tile_size * tile_size;
    const int64_t grid = (int64_t)C * tile_h * tile_w;
    if (grid == 0) {
        return;
    }
    const size_t shmem = (size_t)block * sizeof(StagedGaussian);
    cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
    contributors_fwd_kernel<KMAX><<<(unsigned)grid, block, shmem, stream>>>(
        C,
        N,
        n_isects,
        reinterpret_cast<const float2 *>(means2d.data_ptr<float>()),
        conics.data_ptr<float>(),
        opacities.data_ptr<float>(),
        isect_offsets.data_ptr<int32_t>(),
        n_isects > 0 ? flatten_ids.data_ptr<int32_t>() : nullptr,
        width,
        height,
        tile_size,
        tile_w,
        tile_h,
        K,
        out_ids.data_ptr<int64_t>(),
        out_w.data_ptr<float>()
    );
    C10_CUDA_KERNEL_LAUNCH_CHECK();
}

std::tuple<torch::Tensor, torch::Tensor> contributors_fwd_cuda(
    const torch::Tensor &means2d,        // [C, N, 2] float32
    const torch::Tensor &conics,         // [C, N, 3] float32
    const torch::Tensor &opacities,      // [C, N] float32
    const torch::Tensor &isect_offsets,  // [C, tile_h, tile_w] int32
    const torch::Tensor &flatten_ids,    // [M] int32
    int64_t width,
    int64_t height,
    int64_t tile_size,
    int64_t K
) {
    const c10::cuda::CUDAGuard guard(means2d.device());
    const int64_t C = isect_offsets.size(0);
    auto opts = means2d.options();
    // Pixels outside the image are never written; every pixel inside is, so empty is safe.
    torch::Tensor out_ids = torch::empty({C, height, width, K}, opts.dtype(torch::kInt64));
    torch::Tensor out_w = torch::empty({C, height, width, K}, opts.dtype(torch::kFloat32));
    if (out_ids.numel() == 0) {
        return {out_ids, out_w};
    }
    const int w = (int)width, h = (int)height, ts = (int)tile_size, k = (int)K;
    if (K <= 4) {
        launch<4>(means2d, conics, opacities, isect_offsets, flatten_ids, w, h, ts, k, out_ids, out_w);
    } else if (K <= 8) {
        launch<8>(means2d, conics, opacities, isect_offsets, flatten_ids, w, h, ts, k, out_ids, out_w);
    } else if (K <= 16) {
        launch<16>(means2d, conics, opacities, isect_offsets, flatten_ids, w, h, ts, k, out_ids, out_w);
    } else if (K <= 32) {
        launch<32>(means2d, conics, opacities, isect_offsets, flatten_ids, w, h, ts, k, out_ids, out_w);
    } else {
        launch<64>(means2d, conics, opacities, isect_offsets, flatten_ids, w, h, ts, k, out_ids, out_w);
    }
    return {out_ids, out_w};
}

}  // namespace lsvdb
