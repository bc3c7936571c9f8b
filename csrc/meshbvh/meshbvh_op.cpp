// Torch glue for the mesh BVH op: schemas, CPU and CUDA registrations.
//
// meshbvh_build(vertices [V,3] f32, faces [F,3] i32, max_leaf) ->
//     (nodes [m,16] i32, tris [F,12] i32, order [F] i32, parents [F+m] i32, children [m,4] i32)
// meshbvh_sah_topology(vertices, faces, max_depth=62) -> (order, parents, children), CPU only: a
//     binned-SAH topology (irgspp/sah_build.h) in the form meshbvh_build's LBVH step produces; meshbvh_refit
//     on any device then fills the nodes (a higher-quality tree for meshes that do not move).
// meshbvh_collapse4(nodes [m,16] i32) -> nodes4 [m4,32] i32, CPU only: the four-wide tree of
//     irgspp/bvh4.h over the same triangles.
// meshbvh_collapse8q(nodes [m,16] i32) -> nodes8 [m8,24] i32, CPU only: the compressed eight-wide tree
//     of irgspp/bvh8q.h over the same triangles.
// meshbvh_intersect / meshbvh_occluded take binary nodes [m,16], four-wide nodes4 [m4,32] or
//     compressed eight-wide nodes8 [m8,24].
// meshbvh_refit(vertices, faces, order, parents, children, max_leaf) -> (nodes, tris)
// meshbvh_intersect(nodes, tris, origins [R,3], dirs [R,3], tmin [R]|[1], tmax [R]|[1])
//     -> (t [R] f32, face [R] i64, bary [R,2] f32)
// meshbvh_occluded(nodes, tris, origins, dirs, tmin, tmax) -> bool [R]
//     both take schedule (0 grid, 1 persistent, 2 batched) and an optional order [R] i64: launch
//     index i traces ray order[i] and writes its result there (the results do not change)
// meshbvh_ray_order(origins, dirs, tmin, tmax, bounds [6]) -> i64 [R]: that order (meshbvh_ray_key)
// nodes / tris hold float and int fields bit-cast in int32 tensors (layout in irgspp/bvh.h), so no
// float operation can touch the int fields. The sort between Morton codes and topology is at::sort
// (a radix sort on CUDA); everything else is a kernel of meshbvh_{cpu,cuda}.
#include <torch/library.h>
#include <ATen/ATen.h>
#ifdef IRGSPP_WITH_CUDA
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#endif

#include <algorithm>
#include <cmath>
#include <tuple>
#include <vector>

#include "irgspp/bvh.h"
#include "irgspp/bvh4.h"
#include "irgspp/bvh8q.h"
#include "irgspp/sah_build.h"
#include "meshbvh.h"

namespace irgspp {
namespace {

using at::Tensor;

void check_mesh(const Tensor& verts, const Tensor& faces, int64_t max_leaf, const char* fn) {
  TORCH_CHECK(verts.dim() == 2 && verts.size(1) == 3, fn, ": vertices must be [V,3], got ", verts.sizes());
  TORCH_CHECK(verts.scalar_type() == at::kFloat, fn, ": vertices must be float32, got ", verts.scalar_type());
  TORCH_CHECK(faces.dim() == 2 && faces.size(1) == 3, fn, ": faces must be [F,3], got ", faces.sizes());
  TORCH_CHECK(faces.scalar_type() == at::kInt, fn, ": faces must be int32, got ", faces.scalar_type());
  TORCH_CHECK(faces.size(0) >= 1, fn, ": faces must not be empty");
  TORCH_CHECK(faces.size(0) < (int64_t{1} << 31) - 1, fn, ": at most 2^31-2 faces, got ", faces.size(0));
  TORCH_CHECK(verts.device() == faces.device(), fn, ": vertices and faces must be on one device");
  TORCH_CHECK(max_leaf >= 1 && max_leaf <= MESHBVH_MAX_LEAF_LIMIT, fn, ": max_leaf must be in [1, ",
              MESHBVH_MAX_LEAF_LIMIT, "], got ", max_leaf);
}

// Rays of a query: origins / dirs float32 [R,3], tmin / tmax float32 [R] or [1], all on o's device.
void check_ray_arrays(const Tensor& o, const Tensor& d, const Tensor& tmin, const Tensor& tmax, const char* fn) {
  TORCH_CHECK(o.dim() == 2 && o.size(1) == 3 && o.scalar_type() == at::kFloat, fn,
              ": origins must be float32 [R,3], got ", o.sizes(), " ", o.scalar_type());
  TORCH_CHECK(d.sizes() == o.sizes() && d.scalar_type() == at::kFloat, fn, ": dirs must be float32 ", o.sizes(),
              ", got ", d.sizes(), " ", d.scalar_type());
  for (const Tensor* t : {&tmin, &tmax}) {
    TORCH_CHECK(t->dim() == 1 && (t->size(0) == o.size(0) || t->size(0) == 1) && t->scalar_type() == at::kFloat,
                fn, ": tmin / tmax must be float32 [R] or [1], got ", t->sizes(), " ", t->scalar_type());
  }
  for (const Tensor* t : {&d, &tmin, &tmax}) {
    TORCH_CHECK(t->device() == o.device(), fn, ": all tensors must be on one device");
  }
}

void check_rays(const Tensor& nodes, const Tensor& tris, const Tensor& o, const Tensor& d, const Tensor& tmin,
                const Tensor& tmax, const char* fn) {
  TORCH_CHECK(nodes.dim() == 2 &&
                  (nodes.size(1) == 16 || nodes.size(1) == 32 || nodes.size(1) == MESHBVH8Q_NODE_WORDS) &&
                  nodes.scalar_type() == at::kInt,
              fn, ": nodes must be int32 [M,16] (binary), [M,32] (four-wide) or [M,24] (compressed eight-wide), got ",
              nodes.sizes(), " ", nodes.scalar_type());
  TORCH_CHECK(tris.dim() == 2 && tris.size(1) == 12 && tris.scalar_type() == at::kInt, fn,
              ": tris must be int32 [F,12], got ", tris.sizes(), " ", tris.scalar_type());
  TORCH_CHECK(nodes.is_contiguous() && tris.is_contiguous(), fn, ": nodes and tris must be contiguous");
  check_ray_arrays(o, d, tmin, tmax, fn);
  for (const Tensor* t : {&tris, &o}) {
    TORCH_CHECK(t->device() == nodes.device(), fn, ": all tensors must be on one device");
  }
}

struct Scratch {
  Tensor nodes, tris, boxes, flags;
};

Scratch make_scratch(int64_t n, const at::TensorOptions& opt) {
  const int64_t m = std::max<int64_t>(n - 1, 1);
  Scratch s;
  s.nodes = at::empty({m, 16}, opt.dtype(at::kInt));
  s.tris = at::empty({n, 12}, opt.dtype(at::kInt));
  s.boxes = at::empty({m, 6}, opt.dtype(at::kFloat));
  s.flags = at::zeros({m}, opt.dtype(at::kInt));
  // With one triangle the root's two children are both that triangle; the single arrival must
  // be the "second" one so the root gets written.
  if (n == 1) s.flags.fill_(1);
  return s;
}

template <bool kCuda>
std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor> build_impl(const Tensor& verts_in, const Tensor& faces_in,
                                                              int64_t max_leaf) {
  check_mesh(verts_in, faces_in, max_leaf, "meshbvh_build");
  const Tensor verts = verts_in.contiguous();
  const Tensor faces = faces_in.contiguous();
  const int64_t n = faces.size(0);
  const int64_t m = std::max<int64_t>(n - 1, 1);
  const auto opt = verts.options();
#ifdef IRGSPP_WITH_CUDA
  void* stream = kCuda ? c10::cuda::getCurrentCUDAStream().stream() : nullptr;
#endif
  // Box of the vertices the faces use (min / max are exact, so CPU and CUDA get the same box).
  const Tensor used = verts.index_select(0, faces.reshape({-1}).to(at::kLong));
  const Tensor bounds = at::cat({std::get<0>(used.min(0)), std::get<0>(used.max(0))}).contiguous();
  Tensor keys = at::empty({n}, opt.dtype(at::kLong));
  if (kCuda) {
#ifdef IRGSPP_WITH_CUDA
    meshbvh_morton_cuda(verts.data_ptr<float>(), faces.data_ptr<int32_t>(), bounds.data_ptr<float>(), n,
                        keys.data_ptr<int64_t>(), stream);
#endif
  } else {
    meshbvh_morton_cpu(verts.data_ptr<float>(), faces.data_ptr<int32_t>(), bounds.data_ptr<float>(), n,
                       keys.data_ptr<int64_t>());
  }
  const Tensor sorted = std::get<0>(at::sort(keys));
  const Tensor order = sorted.bitwise_and(int64_t{0xFFFFFFFF}).to(at::kInt).contiguous();
  Tensor children = at::empty({m, 4}, opt.dtype(at::kInt));
  Tensor parents = at::full({n + m}, -1, opt.dtype(at::kInt));
  if (n == 1) {
    children.copy_(at::tensor({~0, ~0, 0, 0}, at::kInt).view({1, 4}));
    parents.narrow(0, 0, 1).fill_(0);
  } else if (kCuda) {
#ifdef IRGSPP_WITH_CUDA
    meshbvh_topology_cuda(sorted.data_ptr<int64_t>(), n, children.data_ptr<int32_t>(), parents.data_ptr<int32_t>(),
                          stream);
#endif
  } else {
    meshbvh_topology_cpu(sorted.data_ptr<int64_t>(), n, children.data_ptr<int32_t>(), parents.data_ptr<int32_t>());
  }
  Scratch s = make_scratch(n, opt);
  if (kCuda) {
#ifdef IRGSPP_WITH_CUDA
    meshbvh_refit_cuda(verts.data_ptr<float>(), faces.data_ptr<int32_t>(), order.data_ptr<int32_t>(),
                       children.data_ptr<int32_t>(), parents.data_ptr<int32_t>(), n, static_cast<int32_t>(max_leaf),
                       reinterpret_cast<float*>(s.nodes.data_ptr<int32_t>()),
                       reinterpret_cast<float*>(s.tris.data_ptr<int32_t>()), s.boxes.data_ptr<float>(),
                       s.flags.data_ptr<int32_t>(), stream);
#endif
  } else {
    meshbvh_refit_cpu(verts.data_ptr<float>(), faces.data_ptr<int32_t>(), order.data_ptr<int32_t>(),
                      children.data_ptr<int32_t>(), parents.data_ptr<int32_t>(), n, static_cast<int32_t>(max_leaf),
                      reinterpret_cast<float*>(s.nodes.data_ptr<int32_t>()),
                      reinterpret_cast<float*>(s.tris.data_ptr<int32_t>()), s.boxes.data_ptr<float>(),
                      s.flags.data_ptr<int32_t>());
  }
  return {s.nodes, s.tris, order, parents, children};
}

std::tuple<Tensor, Tensor, Tensor> sah_topology_cpu(const Tensor& verts_in, const Tensor& faces_in,
                                                    int64_t max_depth) {
  check_mesh(verts_in, faces_in, 1, "meshbvh_sah_topology");
  TORCH_CHECK(verts_in.device().is_cpu(), "meshbvh_sah_topology: runs on the CPU, got ", verts_in.device());
  const Tensor verts = verts_in.contiguous();
  const Tensor faces = faces_in.contiguous();
  const int64_t n = faces.size(0), V = verts.size(0);
  const int64_t m = std::max<int64_t>(n - 1, 1);
  TORCH_CHECK(faces.min().item<int32_t>() >= 0 && faces.max().item<int32_t>() < V,
              "meshbvh_sah_topology: face indices must lie in [0, ", V, ")");
  TORCH_CHECK(max_depth >= detail::ceil_log2(n) && max_depth <= SAH_MAX_DEPTH,
              "meshbvh_sah_topology: max_depth must be in [ceil(log2 F), ", SAH_MAX_DEPTH, "] = [",
              detail::ceil_log2(n), ", ", SAH_MAX_DEPTH, "], got ", max_depth);
  const auto iopt = verts.options().dtype(at::kInt);
  Tensor order = at::empty({n}, iopt);
  Tensor children = at::empty({m, 4}, iopt);
  Tensor parents = at::full({n + m}, -1, iopt);
  if (n == 1) {
    order.fill_(0);
    children.copy_(at::tensor({~0, ~0, 0, 0}, at::kInt).view({1, 4}));
    parents.narrow(0, 0, 1).fill_(0);
    return {order, parents, children};
  }
  Tensor boxes = at::empty({n, 6}, verts.options());
  Tensor cents = at::empty({n, 3}, verts.options());
  const float* vp = verts.data_ptr<float>();
  const int32_t* fp = faces.data_ptr<int32_t>();
  float* bp = boxes.data_ptr<float>();
  float* cp = cents.data_ptr<float>();
#pragma omp parallel for schedule(static)
  for (int64_t i = 0; i < n; ++i) {
    const Vec3 c = meshbvh_centroid(vp, fp, i);  // the LBVH's centroid: same split positions
    cp[3 * i] = c.x, cp[3 * i + 1] = c.y, cp[3 * i + 2] = c.z;
    for (int a = 0; a < 3; ++a) {
      float lo = INFINITY, hi = -INFINITY;
      for (int k = 0; k < 3; ++k) {
        const float x = vp[3 * static_cast<int64_t>(fp[3 * i + k]) + a];
        lo = std::min(lo, x), hi = std::max(hi, x);
      }
      bp[6 * i + a] = lo, bp[6 * i + 3 + a] = hi;
    }
  }
  int32_t* pp = parents.data_ptr<int32_t>();
  sah_build_topology(SahInput{bp, cp, n, static_cast<int>(max_depth)},
                     SahOutput{order.data_ptr<int32_t>(), children.data_ptr<int32_t>(), pp, pp + n});
  return {order, parents, children};
}

struct Entry4 {
  float lo[3], hi[3];
  int32_t ref, count;
  double half_area() const {
    const double dx = hi[0] - lo[0], dy = hi[1] - lo[1], dz = hi[2] - lo[2];
    return dx * dy + dy * dz + dz * dx;
  }
};

// Child c (0 left, 1 right) of binary node b, in the layout of bvh.h.
Entry4 binary_child(const float* nf, const int32_t* ni, int64_t b, int c) {
  const float* q = nf + 16 * b;
  Entry4 e;
  e.lo[0] = q[4 * c], e.hi[0] = q[4 * c + 1], e.lo[1] = q[4 * c + 2], e.hi[1] = q[4 * c + 3];
  e.lo[2] = q[8 + 2 * c], e.hi[2] = q[9 + 2 * c];
  e.ref = ni[16 * b + 12 + c];
  e.count = ni[16 * b + 14 + c];
  return e;
}

// Up to W entries for binary node b: its two children, then the internal entry of largest surface
// area replaced by its two children until W entries or only leaves remain (bvh4.h, bvh8q.h).
template <int W>
int collapse_entries(const float* nf, const int32_t* ni, int64_t b, Entry4* list) {
  list[0] = binary_child(nf, ni, b, 0);
  list[1] = binary_child(nf, ni, b, 1);
  int size = 2;
  while (size < W) {
    int best = -1;
    double area = -1.0;
    for (int c = 0; c < size; ++c) {
      if (list[c].count == 0 && list[c].half_area() > area) best = c, area = list[c].half_area();
    }
    if (best < 0) break;
    const int64_t child = list[best].ref;
    list[best] = binary_child(nf, ni, child, 0);
    list[size++] = binary_child(nf, ni, child, 1);
  }
  return size;
}

// Four-wide node (bvh4.h layout) of `size` entries at row q.
void write_node4(const Entry4* list, int size, int32_t* q) {
  for (int c = 0; c < 4; ++c) {
    const bool used = c < size;
    for (int a = 0; a < 3; ++a) {
      q[8 * a + c] = bvh_f2i(used ? list[c].lo[a] : 0.0f);
      q[8 * a + 4 + c] = bvh_f2i(used ? list[c].hi[a] : 0.0f);
    }
    q[24 + c] = used ? list[c].ref : 0;
    q[28 + c] = used ? list[c].count : MESHBVH4_EMPTY;
  }
}

// Slots of a node's entries for the octant-ordered traversal (bvh8q.h): entry i goes to slot s
// greedily by the largest dot(centre_i - node centre, u_s), u_s = (s & 4 ? +1 : -1, s & 2 ? +1 :
// -1, s & 1 ? +1 : -1); ties to the lower entry, then the lower slot. slot_of[i] for i < size.
void assign_slots8(const Entry4* list, int size, int* slot_of) {
  double lo[3], hi[3];
  for (int a = 0; a < 3; ++a) {
    lo[a] = list[0].lo[a], hi[a] = list[0].hi[a];
    for (int c = 1; c < size; ++c) lo[a] = std::min<double>(lo[a], list[c].lo[a]), hi[a] = std::max<double>(hi[a], list[c].hi[a]);
  }
  double score[8][8];
  for (int i = 0; i < size; ++i) {
    for (int sl = 0; sl < 8; ++sl) {
      double v = 0.0;
      for (int a = 0; a < 3; ++a) {
        const double rel = 0.5 * (static_cast<double>(list[i].lo[a]) + list[i].hi[a]) - 0.5 * (lo[a] + hi[a]);
        v += ((sl >> (2 - a)) & 1) ? rel : -rel;
      }
      score[i][sl] = v;
    }
  }
  bool entry_done[8] = {}, slot_used[8] = {};
  for (int k = 0; k < size; ++k) {
    int bi = -1, bs = -1;
    for (int i = 0; i < size; ++i) {
      if (entry_done[i]) continue;
      for (int sl = 0; sl < 8; ++sl) {
        if (slot_used[sl]) continue;
        if (bi < 0 || score[i][sl] > score[bi][bs]) bi = i, bs = sl;
      }
    }
    entry_done[bi] = slot_used[bs] = true;
    slot_of[bi] = bs;
  }
}

// Compressed eight-wide node (bvh8q.h layout) at row q: entry i of `size` in slot slot_of[i], the
// other slots empty. Every bound is checked with the traversal's own decode, so the decoded boxes
// contain the entries' boxes exactly.
void write_node8q(const Entry4* entries, int size, const int* slot_of, int32_t* q) {
  std::fill(q, q + MESHBVH8Q_NODE_WORDS, 0);
  Entry4 list[8];
  bool used[8] = {};
  for (int i = 0; i < size; ++i) list[slot_of[i]] = entries[i], used[slot_of[i]] = true;
  const int first = slot_of[0];
  uint32_t ebits = 0;
  for (int a = 0; a < 3; ++a) {
    float lo = list[first].lo[a], hi = list[first].hi[a];
    for (int c = 0; c < 8; ++c)
      if (used[c]) lo = std::min(lo, list[c].lo[a]), hi = std::max(hi, list[c].hi[a]);
    const double ext = static_cast<double>(hi) - static_cast<double>(lo);
    int e = ext > 0.0 ? static_cast<int>(std::ceil(std::log2(ext / 255.0))) : -126;
    e = std::min(std::max(e, -126), 127);
    while (e < 127 && bvh8q_decode(lo, bvh8q_scale(static_cast<uint32_t>(e + 127)), 255u) < hi) ++e;
    TORCH_CHECK(bvh8q_decode(lo, bvh8q_scale(static_cast<uint32_t>(e + 127)), 255u) >= hi,
                "meshbvh_collapse8q: a node box too large to quantise (axis ", a, ": ", lo, " .. ", hi, ")");
    // One step below the bound the ceil / floor estimate could be off by: settle it in float32.
    while (e > -126 && bvh8q_decode(lo, bvh8q_scale(static_cast<uint32_t>(e + 126)), 255u) >= hi) --e;
    const uint32_t eb = static_cast<uint32_t>(e + 127);
    const float sc = bvh8q_scale(eb);
    ebits |= eb << (8 * a);
    q[a] = bvh_f2i(lo);
    for (int c = 0; c < 8; ++c) {
      if (!used[c]) continue;
      const double rl = (static_cast<double>(list[c].lo[a]) - lo) / sc;
      const double rh = (static_cast<double>(list[c].hi[a]) - lo) / sc;
      uint32_t ql = static_cast<uint32_t>(std::min(std::max(std::floor(rl), 0.0), 255.0));
      uint32_t qh = static_cast<uint32_t>(std::min(std::max(std::ceil(rh), 0.0), 255.0));
      while (ql > 0 && bvh8q_decode(lo, sc, ql) > list[c].lo[a]) --ql;
      while (qh < 255 && bvh8q_decode(lo, sc, qh) < list[c].hi[a]) ++qh;
      TORCH_CHECK(bvh8q_decode(lo, sc, ql) <= list[c].lo[a] && bvh8q_decode(lo, sc, qh) >= list[c].hi[a],
                  "meshbvh_collapse8q: quantisation failed (internal error)");
      const int wl = 4 + 4 * a + c / 4, sh = 8 * (c & 3);
      q[wl] = static_cast<int32_t>(static_cast<uint32_t>(q[wl]) | (ql << sh));
      q[wl + 2] = static_cast<int32_t>(static_cast<uint32_t>(q[wl + 2]) | (qh << sh));
    }
  }
  q[3] = static_cast<int32_t>(ebits);
  for (int c = 0; c < 8; ++c) {
    if (!used[c]) {
      q[16 + c] = MESHBVH8Q_EMPTY;
      continue;
    }
    TORCH_CHECK(list[c].ref >= 0 && list[c].ref <= MESHBVH8Q_MAX_REF && list[c].count >= 0 && list[c].count <= 15,
                "meshbvh_collapse8q: node / triangle index ", list[c].ref, " or leaf size ", list[c].count,
                " beyond the format (< 2^27, <= 15)");
    q[16 + c] = (list[c].ref << 4) | list[c].count;
  }
}

// Writes the W-wide node for binary node b at the next free id (preorder); returns that id.
template <int W, int kWords>
int32_t collapse_node(const float* nf, const int32_t* ni, int64_t b, std::vector<int32_t>& out, int32_t& next) {
  Entry4 list[W];
  const int size = collapse_entries<W>(nf, ni, b, list);
  const int32_t id = next++;
  for (int c = 0; c < size; ++c) {
    if (list[c].count == 0) list[c].ref = collapse_node<W, kWords>(nf, ni, list[c].ref, out, next);
  }
  int32_t* q = out.data() + kWords * static_cast<int64_t>(id);
  if constexpr (W == 4) {
    write_node4(list, size, q);
  } else {
    int slot_of[8];
    assign_slots8(list, size, slot_of);
    write_node8q(list, size, slot_of, q);
  }
  return id;
}

template <int W, int kWords>
Tensor collapse_cpu(const Tensor& nodes_in, const char* fn) {
  TORCH_CHECK(nodes_in.dim() == 2 && nodes_in.size(1) == 16 && nodes_in.scalar_type() == at::kInt, fn,
              ": nodes must be int32 [M,16] (binary), got ", nodes_in.sizes(), " ", nodes_in.scalar_type());
  TORCH_CHECK(nodes_in.device().is_cpu(), fn, ": runs on the CPU, got ", nodes_in.device());
  TORCH_CHECK(nodes_in.size(0) >= 1, fn, ": empty tree");
  const Tensor nodes = nodes_in.contiguous();
  const int32_t* ni = nodes.data_ptr<int32_t>();
  const auto* nf = reinterpret_cast<const float*>(ni);
  std::vector<int32_t> out(kWords * static_cast<size_t>(nodes.size(0)));
  int32_t next = 0;
  collapse_node<W, kWords>(nf, ni, 0, out, next);
  Tensor res = at::empty({next, kWords}, nodes.options());
  std::copy(out.begin(), out.begin() + kWords * static_cast<int64_t>(next), res.data_ptr<int32_t>());
  return res;
}

Tensor collapse4_cpu(const Tensor& nodes) { return collapse_cpu<4, 32>(nodes, "meshbvh_collapse4"); }
Tensor collapse8q_cpu(const Tensor& nodes) {
  return collapse_cpu<8, MESHBVH8Q_NODE_WORDS>(nodes, "meshbvh_collapse8q");
}

template <bool kCuda>
std::tuple<Tensor, Tensor> refit_impl(const Tensor& verts_in, const Tensor& faces_in, const Tensor& order_in,
                                      const Tensor& parents_in, const Tensor& children_in, int64_t max_leaf) {
  check_mesh(verts_in, faces_in, max_leaf, "meshbvh_refit");
  const int64_t n = faces_in.size(0);
  const int64_t m = std::max<int64_t>(n - 1, 1);
  TORCH_CHECK(order_in.dim() == 1 && order_in.size(0) == n && order_in.scalar_type() == at::kInt,
              "meshbvh_refit: order must be int32 [F] from meshbvh_build, got ", order_in.sizes());
  TORCH_CHECK(parents_in.dim() == 1 && parents_in.size(0) == n + m && parents_in.scalar_type() == at::kInt,
              "meshbvh_refit: parents must be int32 [F+max(F-1,1)] from meshbvh_build, got ", parents_in.sizes());
  TORCH_CHECK(children_in.dim() == 2 && children_in.size(0) == m && children_in.size(1) == 4 &&
                  children_in.scalar_type() == at::kInt,
              "meshbvh_refit: children must be int32 [max(F-1,1),4] from meshbvh_build, got ", children_in.sizes());
  for (const Tensor* t : {&faces_in, &order_in, &parents_in, &children_in}) {
    TORCH_CHECK(t->device() == verts_in.device(), "meshbvh_refit: all tensors must be on one device");
  }
  const Tensor verts = verts_in.contiguous(), faces = faces_in.contiguous(), order = order_in.contiguous();
  const Tensor parents = parents_in.contiguous(), children = children_in.contiguous();
  Scratch s = make_scratch(n, verts.options());
  if (kCuda) {
#ifdef IRGSPP_WITH_CUDA
    meshbvh_refit_cuda(verts.data_ptr<float>(), faces.data_ptr<int32_t>(), order.data_ptr<int32_t>(),
                       children.data_ptr<int32_t>(), parents.data_ptr<int32_t>(), n, static_cast<int32_t>(max_leaf),
                       reinterpret_cast<float*>(s.nodes.data_ptr<int32_t>()),
                       reinterpret_cast<float*>(s.tris.data_ptr<int32_t>()), s.boxes.data_ptr<float>(),
                       s.flags.data_ptr<int32_t>(), c10::cuda::getCurrentCUDAStream().stream());
#endif
  } else {
    meshbvh_refit_cpu(verts.data_ptr<float>(), faces.data_ptr<int32_t>(), order.data_ptr<int32_t>(),
                      children.data_ptr<int32_t>(), parents.data_ptr<int32_t>(), n, static_cast<int32_t>(max_leaf),
                      reinterpret_cast<float*>(s.nodes.data_ptr<int32_t>()),
                      reinterpret_cast<float*>(s.tris.data_ptr<int32_t>()), s.boxes.data_ptr<float>(),
                      s.flags.data_ptr<int32_t>());
  }
  return {s.nodes, s.tris};
}

// schedule: 0 one thread per ray (grid launch), 1 persistent lanes, 2 persistent lanes starting rays in
// batches (irgspp/bvh_lanes.h; widths 2 and 4).
int check_schedule(int64_t schedule, int width, const char* op) {
  TORCH_CHECK(schedule >= 0 && schedule <= 2, op,
              ": schedule must be 0 (grid), 1 (persistent) or 2 (persistent, batched starts), got ", schedule);
  TORCH_CHECK(schedule == 0 || width != 8, op,
              ": the persistent schedule supports the binary and four-wide trees, not the eight-wide one");
  return static_cast<int>(schedule);
}

// The optional ray order of a query: int64 [R] on the rays' device (a permutation of [0, R) from
// meshbvh_ray_order; its values are not checked, which would need the device's data).
Tensor check_order(const c10::optional<Tensor>& order, const Tensor& o, const char* op) {
  if (!order.has_value()) return Tensor();
  const Tensor& p = *order;
  TORCH_CHECK(p.scalar_type() == at::kLong && p.dim() == 1 && p.size(0) == o.size(0) && p.device() == o.device(),
              op, ": order must be int64 [", o.size(0), "] on ", o.device(), " (meshbvh_ray_order), got ",
              p.scalar_type(), " ", p.sizes(), " on ", p.device());
  return p.contiguous();
}

const int64_t* order_ptr(const Tensor& p) { return p.defined() ? p.data_ptr<int64_t>() : nullptr; }

template <bool kCuda>
std::tuple<Tensor, Tensor, Tensor> intersect_impl(const Tensor& nodes, const Tensor& tris, const Tensor& o_in,
                                                  const Tensor& d_in, const Tensor& tmin_in, const Tensor& tmax_in,
                                                  int64_t schedule, const c10::optional<Tensor>& order_in) {
  check_rays(nodes, tris, o_in, d_in, tmin_in, tmax_in, "meshbvh_intersect");
  const Tensor order = check_order(order_in, o_in, "meshbvh_intersect");
  const Tensor o = o_in.contiguous(), d = d_in.contiguous(), tmin = tmin_in.contiguous(), tmax = tmax_in.contiguous();
  const int64_t R = o.size(0);
  Tensor t = at::empty({R}, o.options());
  Tensor face = at::empty({R}, o.options().dtype(at::kLong));
  Tensor bary = at::empty({R, 2}, o.options());
  const int64_t s0 = tmin.size(0) == 1 ? 0 : 1, s1 = tmax.size(0) == 1 ? 0 : 1;
  const auto* np = reinterpret_cast<const float*>(nodes.data_ptr<int32_t>());
  const auto* tp = reinterpret_cast<const float*>(tris.data_ptr<int32_t>());
  const auto nn = static_cast<int32_t>(nodes.size(0)), nt = static_cast<int32_t>(tris.size(0));
  const int width = nodes.size(1) == 32 ? 4 : nodes.size(1) == MESHBVH8Q_NODE_WORDS ? 8 : 2;
  const int sched = check_schedule(schedule, width, "meshbvh_intersect");
  if (kCuda) {
#ifdef IRGSPP_WITH_CUDA
    meshbvh_intersect_cuda(np, tp, nn, nt, o.data_ptr<float>(), d.data_ptr<float>(), tmin.data_ptr<float>(), s0,
                           tmax.data_ptr<float>(), s1, R, t.data_ptr<float>(), face.data_ptr<int64_t>(),
                           bary.data_ptr<float>(), c10::cuda::getCurrentCUDAStream().stream(), width, sched,
                           order_ptr(order));
#endif
  } else {
    meshbvh_intersect_cpu(np, tp, nn, nt, o.data_ptr<float>(), d.data_ptr<float>(), tmin.data_ptr<float>(), s0,
                          tmax.data_ptr<float>(), s1, R, t.data_ptr<float>(), face.data_ptr<int64_t>(),
                          bary.data_ptr<float>(), width, sched, order_ptr(order));
  }
  return {t, face, bary};
}

template <bool kCuda>
Tensor occluded_impl(const Tensor& nodes, const Tensor& tris, const Tensor& o_in, const Tensor& d_in,
                     const Tensor& tmin_in, const Tensor& tmax_in, int64_t schedule,
                     const c10::optional<Tensor>& order_in) {
  check_rays(nodes, tris, o_in, d_in, tmin_in, tmax_in, "meshbvh_occluded");
  const Tensor order = check_order(order_in, o_in, "meshbvh_occluded");
  const Tensor o = o_in.contiguous(), d = d_in.contiguous(), tmin = tmin_in.contiguous(), tmax = tmax_in.contiguous();
  const int64_t R = o.size(0);
  Tensor out = at::empty({R}, o.options().dtype(at::kBool));
  const int64_t s0 = tmin.size(0) == 1 ? 0 : 1, s1 = tmax.size(0) == 1 ? 0 : 1;
  const auto* np = reinterpret_cast<const float*>(nodes.data_ptr<int32_t>());
  const auto* tp = reinterpret_cast<const float*>(tris.data_ptr<int32_t>());
  const auto nn = static_cast<int32_t>(nodes.size(0)), nt = static_cast<int32_t>(tris.size(0));
  const int width = nodes.size(1) == 32 ? 4 : nodes.size(1) == MESHBVH8Q_NODE_WORDS ? 8 : 2;
  const int sched = check_schedule(schedule, width, "meshbvh_occluded");
  if (kCuda) {
#ifdef IRGSPP_WITH_CUDA
    meshbvh_occluded_cuda(np, tp, nn, nt, o.data_ptr<float>(), d.data_ptr<float>(), tmin.data_ptr<float>(), s0,
                          tmax.data_ptr<float>(), s1, R, out.data_ptr<bool>(),
                          c10::cuda::getCurrentCUDAStream().stream(), width, sched, order_ptr(order));
#endif
  } else {
    meshbvh_occluded_cpu(np, tp, nn, nt, o.data_ptr<float>(), d.data_ptr<float>(), tmin.data_ptr<float>(), s0,
                         tmax.data_ptr<float>(), s1, R, out.data_ptr<bool>(), width, sched, order_ptr(order));
  }
  return out;
}

// A permutation of the rays (int64 [R]) grouping similar ones (meshbvh_ray_key: direction octant,
// then the origin's Morton code in `bounds` [6] = lo.xyz, hi.xyz, rays that trace nothing last),
// stable for equal keys: the keys in one kernel, then at::sort (a radix sort on CUDA).
template <bool kCuda>
Tensor ray_order_impl(const Tensor& o_in, const Tensor& d_in, const Tensor& tmin_in, const Tensor& tmax_in,
                      const Tensor& bounds_in) {
  check_ray_arrays(o_in, d_in, tmin_in, tmax_in, "meshbvh_ray_order");
  const int64_t R = o_in.size(0);
  TORCH_CHECK(bounds_in.numel() == 6 && bounds_in.scalar_type() == at::kFloat && bounds_in.device() == o_in.device(),
              "meshbvh_ray_order: bounds must be float32 [6] (lo.xyz, hi.xyz) on the rays' device");
  const Tensor o = o_in.contiguous(), d = d_in.contiguous(), tmin = tmin_in.contiguous(), tmax = tmax_in.contiguous();
  const Tensor bounds = bounds_in.reshape({6}).contiguous();
  const int64_t s0 = tmin.size(0) == 1 ? 0 : 1, s1 = tmax.size(0) == 1 ? 0 : 1;
  Tensor keys = at::empty({R}, o.options().dtype(at::kInt));
  if (kCuda) {
#ifdef IRGSPP_WITH_CUDA
    const c10::cuda::CUDAGuard guard(o.device());
    meshbvh_ray_keys_cuda(o.data_ptr<float>(), d.data_ptr<float>(), tmin.data_ptr<float>(), s0,
                          tmax.data_ptr<float>(), s1, R, bounds.data_ptr<float>(), keys.data_ptr<int32_t>(),
                          c10::cuda::getCurrentCUDAStream().stream());
#endif
  } else {
    meshbvh_ray_keys_cpu(o.data_ptr<float>(), d.data_ptr<float>(), tmin.data_ptr<float>(), s0,
                         tmax.data_ptr<float>(), s1, R, bounds.data_ptr<float>(), keys.data_ptr<int32_t>());
  }
  return std::get<1>(at::sort(keys, /*stable=*/true, /*dim=*/0, /*descending=*/false));
}

#ifdef IRGSPP_WITH_CUDA
std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor> build_cuda(const Tensor& v, const Tensor& f, int64_t leaf) {
  const c10::cuda::CUDAGuard guard(v.device());
  return build_impl<true>(v, f, leaf);
}
std::tuple<Tensor, Tensor> refit_cuda(const Tensor& v, const Tensor& f, const Tensor& o, const Tensor& p,
                                      const Tensor& c, int64_t leaf) {
  const c10::cuda::CUDAGuard guard(v.device());
  return refit_impl<true>(v, f, o, p, c, leaf);
}
std::tuple<Tensor, Tensor, Tensor> intersect_cuda(const Tensor& n, const Tensor& t, const Tensor& o, const Tensor& d,
                                                  const Tensor& t0, const Tensor& t1, int64_t schedule,
                                                  const c10::optional<Tensor>& order) {
  const c10::cuda::CUDAGuard guard(n.device());
  return intersect_impl<true>(n, t, o, d, t0, t1, schedule, order);
}
Tensor occluded_cuda(const Tensor& n, const Tensor& t, const Tensor& o, const Tensor& d, const Tensor& t0,
                     const Tensor& t1, int64_t schedule, const c10::optional<Tensor>& order) {
  const c10::cuda::CUDAGuard guard(n.device());
  return occluded_impl<true>(n, t, o, d, t0, t1, schedule, order);
}
#endif

}  // namespace

TORCH_LIBRARY_FRAGMENT(irgspp, m) {
  m.def("meshbvh_build(Tensor vertices, Tensor faces, int max_leaf) -> (Tensor, Tensor, Tensor, Tensor, Tensor)");
  m.def("meshbvh_collapse4(Tensor nodes) -> Tensor");
  m.def("meshbvh_collapse8q(Tensor nodes) -> Tensor");
  m.def("meshbvh_sah_topology(Tensor vertices, Tensor faces, int max_depth=62) -> (Tensor, Tensor, Tensor)");
  m.def(
      "meshbvh_refit(Tensor vertices, Tensor faces, Tensor order, Tensor parents, Tensor children, int max_leaf) -> "
      "(Tensor, Tensor)");
  m.def(
      "meshbvh_intersect(Tensor nodes, Tensor tris, Tensor origins, Tensor dirs, Tensor tmin, Tensor tmax, "
      "int schedule=0, Tensor? order=None) -> (Tensor, Tensor, Tensor)");
  m.def(
      "meshbvh_occluded(Tensor nodes, Tensor tris, Tensor origins, Tensor dirs, Tensor tmin, Tensor tmax, "
      "int schedule=0, Tensor? order=None) -> Tensor");
  m.def("meshbvh_ray_order(Tensor origins, Tensor dirs, Tensor tmin, Tensor tmax, Tensor bounds) -> Tensor");
}
TORCH_LIBRARY_IMPL(irgspp, CPU, m) {
  m.impl("meshbvh_build", &build_impl<false>);
  m.impl("meshbvh_sah_topology", &sah_topology_cpu);
  m.impl("meshbvh_collapse4", &collapse4_cpu);
  m.impl("meshbvh_collapse8q", &collapse8q_cpu);
  m.impl("meshbvh_refit", &refit_impl<false>);
  m.impl("meshbvh_intersect", &intersect_impl<false>);
  m.impl("meshbvh_occluded", &occluded_impl<false>);
  m.impl("meshbvh_ray_order", &ray_order_impl<false>);
}
#ifdef IRGSPP_WITH_CUDA
TORCH_LIBRARY_IMPL(irgspp, CUDA, m) {
  m.impl("meshbvh_build", &build_cuda);
  m.impl("meshbvh_refit", &refit_cuda);
  m.impl("meshbvh_intersect", &intersect_cuda);
  m.impl("meshbvh_occluded", &occluded_cuda);
  m.impl("meshbvh_ray_order", &ray_order_impl<true>);
}
#endif

}  // namespace irgspp
