// Torch glue of the rasterizer's tile binning (raster_bin): schema, CPU and CUDA registrations.
// raster_bin(rect [C,N,4] int32, depth [C,N] float32, width, height) -> (tile_start [C*TY*TX+1]
// int32, ids [M] int32), identical to irgspp.raster.reference.bin_tiles. One host sync reads M.
// raster_bin_capacity(rect, depth, width, height, capacity) -> (tile_start, ids [capacity], m [1]
// int64): no host sync; the lists hold the first min(M, capacity) pairs (see raster_bin.h), equal to
// raster_bin's when m <= capacity, and ids is -1 past them.
#include <ATen/ATen.h>
#include <torch/library.h>

#include <algorithm>
#include <tuple>
#ifdef IRGSPP_WITH_CUDA
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#endif

#include "raster_bin.h"

namespace irgspp {
namespace {

using at::Tensor;
using Tensor2 = std::tuple<Tensor, Tensor>;
using Tensor3 = std::tuple<Tensor, Tensor, Tensor>;

constexpr int64_t kMaxInt32 = (int64_t(1) << 31) - 1;

BinDims check_inputs(const Tensor& rect, const Tensor& depth, int64_t width, int64_t height) {
  TORCH_CHECK(depth.dim() == 2, "raster_bin: depth must be [C,N], got ", depth.sizes());
  const int64_t C = depth.size(0), N = depth.size(1);
  TORCH_CHECK(depth.scalar_type() == at::kFloat, "raster_bin: depth must be float32, got ", depth.scalar_type());
  TORCH_CHECK(rect.dim() == 3 && rect.size(0) == C && rect.size(1) == N && rect.size(2) == 4,
              "raster_bin: rect must be [C,N,4] = [", C, ",", N, ",4] (from depth), got ", rect.sizes());
  TORCH_CHECK(rect.scalar_type() == at::kInt, "raster_bin: rect must be int32, got ", rect.scalar_type());
  TORCH_CHECK(rect.device() == depth.device(), "raster_bin: rect is on ", rect.device(), ", depth on ",
              depth.device());
  TORCH_CHECK(width > 0 && height > 0 && width <= kMaxInt32 && height <= kMaxInt32,
              "raster_bin: bad image size ", width, "x", height);
  TORCH_CHECK(C * N <= kMaxInt32, "raster_bin: C*N = ", C * N, " splat views exceed the int32 id range");
  const int64_t tx = (width + RASTER_TILE - 1) / RASTER_TILE, ty = (height + RASTER_TILE - 1) / RASTER_TILE;
  TORCH_CHECK(C * tx * ty < kMaxInt32, "raster_bin: C*TY*TX = ", C * tx * ty, " tiles exceed the int32 range");
  return BinDims{C, N, static_cast<int>(width), static_cast<int>(height), static_cast<int>(tx),
                 static_cast<int>(ty)};
}

void check_pairs(int64_t m) {
  TORCH_CHECK(m <= kMaxInt32, "raster_bin: ", m,
              " (tile, splat) pairs exceed the int32 list range (2^31 - 1): render fewer cameras per call, "
              "a smaller image or fewer / smaller splats");
}

void check_capacity(int64_t cap) {
  TORCH_CHECK(cap >= 0 && cap <= kMaxInt32, "raster_bin_capacity: capacity must be in [0, 2^31 - 1], got ", cap);
}

Tensor3 raster_bin_capacity_cpu_impl(const Tensor& rect_in, const Tensor& depth_in, int64_t width, int64_t height,
                                     int64_t capacity) {
  const BinDims d = check_inputs(rect_in, depth_in, width, height);
  check_capacity(capacity);
  const Tensor rect = rect_in.contiguous(), depth = depth_in.contiguous();
  const int64_t n_tiles = d.C * d.tiles_x * d.tiles_y;
  Tensor tile_offsets = at::empty({n_tiles + 1}, depth.options().dtype(at::kLong));
  // M > 2^31 - 1 returns early with the offsets unwritten; it exceeds any capacity.
  const int64_t m = raster_bin_count_cpu(d, rect.data_ptr<int>(), tile_offsets.data_ptr<int64_t>());
  Tensor tile_start = at::empty({n_tiles + 1}, depth.options().dtype(at::kInt));
  Tensor ids = at::empty({capacity}, depth.options().dtype(at::kInt));
  if (m <= capacity) {
    raster_bin_fill_cpu(d, rect.data_ptr<int>(), depth.data_ptr<float>(), tile_offsets.data_ptr<int64_t>(),
                        tile_start.data_ptr<int>(), ids.data_ptr<int>());
    ids.narrow(0, m, capacity - m).fill_(-1);
  } else {
    raster_bin_fill_truncated_cpu(d, rect.data_ptr<int>(), depth.data_ptr<float>(), capacity,
                                  tile_start.data_ptr<int>(), ids.data_ptr<int>());
  }
  return {tile_start, ids, at::full({1}, m, depth.options().dtype(at::kLong))};
}

Tensor2 raster_bin_cpu_impl(const Tensor& rect_in, const Tensor& depth_in, int64_t width, int64_t height) {
  const BinDims d = check_inputs(rect_in, depth_in, width, height);
  const Tensor rect = rect_in.contiguous(), depth = depth_in.contiguous();
  const int64_t n_tiles = d.C * d.tiles_x * d.tiles_y;
  Tensor tile_offsets = at::empty({n_tiles + 1}, depth.options().dtype(at::kLong));
  const int64_t m = raster_bin_count_cpu(d, rect.data_ptr<int>(), tile_offsets.data_ptr<int64_t>());
  check_pairs(m);
  Tensor tile_start = at::empty({n_tiles + 1}, depth.options().dtype(at::kInt));
  Tensor ids = at::empty({m}, depth.options().dtype(at::kInt));
  raster_bin_fill_cpu(d, rect.data_ptr<int>(), depth.data_ptr<float>(), tile_offsets.data_ptr<int64_t>(),
                      tile_start.data_ptr<int>(), ids.data_ptr<int>());
  return {tile_start, ids};
}

#ifdef IRGSPP_WITH_CUDA
void check_cuda(const char* err, const char* what) {
  TORCH_CHECK(err == nullptr, "raster_bin: CUDA error in ", what, ": ", err);
}

// Phase 1 on the device: offsets [2, C*N] (per-splat counts, their inclusive scan; M is the last).
// Scratch sizes are at least 16 bytes: CUB reads a null temp pointer as a size query.
Tensor count_cuda(const BinDims& d, const Tensor& rect, void* stream) {
  const int64_t n = d.C * d.N;
  Tensor offsets = at::empty({2, n}, rect.options().dtype(at::kLong));
  const int64_t scan_bytes = static_cast<int64_t>(std::max<size_t>(raster_bin_scan_bytes_cuda(n), 16));
  Tensor scan_temp = at::empty({scan_bytes}, rect.options().dtype(at::kByte));
  check_cuda(raster_bin_count_cuda(d, rect.data_ptr<int>(), offsets.data_ptr<int64_t>(), scan_temp.data_ptr(),
                                   static_cast<size_t>(scan_bytes), stream),
             "count");
  return offsets;
}

// Phase 2 on the device over `slots` > 0 list slots (M, or a capacity with pad = true).
Tensor2 sort_cuda(const BinDims& d, const Tensor& rect, const Tensor& depth, const Tensor& offsets, int64_t slots,
                  bool pad, void* stream) {
  const auto io = depth.options().dtype(at::kInt);
  Tensor keys = at::empty({2, slots}, depth.options().dtype(at::kLong));
  Tensor vals0 = at::empty({slots}, io), vals1 = at::empty({slots}, io);
  const int64_t sort_bytes = static_cast<int64_t>(std::max<size_t>(raster_bin_sort_bytes_cuda(d, slots), 16));
  Tensor sort_temp = at::empty({sort_bytes}, depth.options().dtype(at::kByte));
  Tensor tile_start = at::empty({d.C * d.tiles_x * d.tiles_y + 1}, io);
  uint64_t* k = reinterpret_cast<uint64_t*>(keys.data_ptr<int64_t>());
  int which = 0;
  check_cuda(raster_bin_sort_cuda(d, rect.data_ptr<int>(), depth.data_ptr<float>(), offsets.data_ptr<int64_t>(),
                                  slots, pad, k, k + slots, vals0.data_ptr<int>(), vals1.data_ptr<int>(),
                                  sort_temp.data_ptr(), static_cast<size_t>(sort_bytes), tile_start.data_ptr<int>(),
                                  &which, stream),
             "sort");
  return {tile_start, which == 1 ? vals1 : vals0};
}

Tensor2 raster_bin_cuda_impl(const Tensor& rect_in, const Tensor& depth_in, int64_t width, int64_t height) {
  const BinDims d = check_inputs(rect_in, depth_in, width, height);
  const c10::cuda::CUDAGuard guard(depth_in.device());
  const Tensor rect = rect_in.contiguous(), depth = depth_in.contiguous();
  const int64_t n = d.C * d.N, n_tiles = d.C * d.tiles_x * d.tiles_y;
  const auto io = depth.options().dtype(at::kInt);
  if (n == 0) return {at::zeros({n_tiles + 1}, io), at::empty({0}, io)};
  void* stream = c10::cuda::getCurrentCUDAStream().stream();
  const Tensor offsets = count_cuda(d, rect, stream);
  const int64_t m = offsets[1][n - 1].item<int64_t>();  // the one host sync: M sizes the lists
  check_pairs(m);
  if (m == 0) return {at::zeros({n_tiles + 1}, io), at::empty({0}, io)};
  return sort_cuda(d, rect, depth, offsets, m, false, stream);
}

Tensor3 raster_bin_capacity_cuda_impl(const Tensor& rect_in, const Tensor& depth_in, int64_t width, int64_t height,
                                      int64_t capacity) {
  const BinDims d = check_inputs(rect_in, depth_in, width, height);
  check_capacity(capacity);
  const c10::cuda::CUDAGuard guard(depth_in.device());
  const Tensor rect = rect_in.contiguous(), depth = depth_in.contiguous();
  const int64_t n = d.C * d.N, n_tiles = d.C * d.tiles_x * d.tiles_y;
  const auto io = depth.options().dtype(at::kInt);
  if (n == 0) {
    return {at::zeros({n_tiles + 1}, io), at::full({capacity}, -1, io), at::zeros({1}, depth.options().dtype(at::kLong))};
  }
  void* stream = c10::cuda::getCurrentCUDAStream().stream();
  const Tensor offsets = count_cuda(d, rect, stream);
  Tensor m = offsets[1].narrow(0, n - 1, 1);  // M stays on the device
  if (capacity == 0) return {at::zeros({n_tiles + 1}, io), at::empty({0}, io), m};
  auto [tile_start, ids] = sort_cuda(d, rect, depth, offsets, capacity, true, stream);
  return {tile_start, ids, m};
}
#endif

}  // namespace

TORCH_LIBRARY_FRAGMENT(irgspp, m) {
  m.def("raster_bin(Tensor rect, Tensor depth, int width, int height) -> (Tensor, Tensor)");
  m.def(
      "raster_bin_capacity(Tensor rect, Tensor depth, int width, int height, int capacity) -> (Tensor, Tensor, "
      "Tensor)");
}
TORCH_LIBRARY_IMPL(irgspp, CPU, m) {
  m.impl("raster_bin", &raster_bin_cpu_impl);
  m.impl("raster_bin_capacity", &raster_bin_capacity_cpu_impl);
}
#ifdef IRGSPP_WITH_CUDA
TORCH_LIBRARY_IMPL(irgspp, CUDA, m) {
  m.impl("raster_bin", &raster_bin_cuda_impl);
  m.impl("raster_bin_capacity", &raster_bin_capacity_cuda_impl);
}
#endif

}  // namespace irgspp
