// A march with nothing to differentiate, fused: per ray, the intervals occupied_intervals
// keeps (its walk, intervals.h), their quadrature nodes as interval_nodes places them, the
// trilinear lookup of the fields at the nodes (trilinear.h), the rule's means and the
// compositing of composite_rays (composite.h), one ray at a time with nothing but that
// ray's intervals in memory: no packed intervals, nodes, points or field values.
//
// Each step is the unfused march's arithmetic in the same order (torchvol/march/integrate.py, the
// twin: tests/ops/test_march.py compares them bit for bit):
//   base = origin + t_near direction, start_k = k step, length_k = clamp(L - start_k, 0, step),
//   node_kj = start_k + f_j length_k, point = base + node direction, midpoint_k = (t_near +
//   start_k) + length_k / 2; the rule's mean of the node values: the value (one node), their
//   sum / K (equal weights, as torch's mean) or the sum of value * weight, summed in node
//   order as torch's reductions of up to 4 nodes do; then composite_rays per ray (sums in
//   double, rounded once), or for the optical depth alone the sum of density * length
//   in double (segmented_sum).
// Rays are walked in blocks dealt to the threads in turn (segments.h): a ray's cost shows
// only as it is walked.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <limits>
#include <optional>
#include <tuple>
#include <vector>

#include "clones.h"
#include "composite.h"
#include "intervals.h"
#include "segments.h"
#include "trilinear.h"

namespace torchvol {
namespace {

// A rule's constant over an interval from its K node values v[0], v[stride], ... (the
// per-interval constant of torchvol.ops.rules.QuadratureRule.means).
template <typename scalar_t>
inline scalar_t rule_mean(const scalar_t* v, int64_t stride, int64_t K, const scalar_t* weights, bool uniform) {
  if (K == 1) return v[0];
  scalar_t sum = 0;
  if (uniform) {
    for (int64_t j = 0; j < K; ++j) sum += v[j * stride];
    return sum / static_cast<scalar_t>(K);
  }
  for (int64_t j = 0; j < K; ++j) sum += v[j * stride] * weights[j];
  return sum;
}

// The quadrature nodes of a block of up to kBlock / K intervals of one ray, node-major: node j
// of the block's interval i at j * ni + i (ni intervals), as coordinate arrays (what
// CornerBlock::fill_soa reads).
template <typename scalar_t>
struct NodeBlock {
  int32_t k[kBlock];  // each interval's index along the march
  scalar_t start[kBlock];
  scalar_t x[kBlock], y[kBlock], z[kBlock];

  // From k[0 .. ni): start = k step, length = clamp(L - start, 0, step), midpoint = (entry +
  // start) + length / 2 (into length and midpoint), node t_j = start + f_j length and its point
  // base + t_j direction; loops over arrays, vectorised (also compiled for AVX2 and AVX-512, clones.h).
  TORCHVOL_AVX512_CLONES void place(int ni, int K, const scalar_t* f, scalar_t h, scalar_t L, scalar_t entry,
                                  const scalar_t* base, const scalar_t* d, scalar_t* __restrict__ length,
                                  scalar_t* __restrict__ midpoint) {
    const scalar_t half = static_cast<scalar_t>(0.5);
    for (int i = 0; i < ni; ++i) {
      const scalar_t s = static_cast<scalar_t>(k[i]) * h;  // (as from int64: k < 2^31 is exact or rounds the same)
      const scalar_t rest = L - s;
      const scalar_t dl = rest < scalar_t(0) ? scalar_t(0) : (rest > h ? h : rest);
      start[i] = s;
      length[i] = dl;
      midpoint[i] = (entry + s) + half * dl;
    }
    const scalar_t bx = base[0], by = base[1], bz = base[2], dx = d[0], dy = d[1], dz = d[2];
    for (int j = 0; j < K; ++j) {
      const scalar_t fj = f[j];
      scalar_t* __restrict__ px = x + j * ni;
      scalar_t* __restrict__ py = y + j * ni;
      scalar_t* __restrict__ pz = z + j * ni;
      for (int i = 0; i < ni; ++i) {
        const scalar_t t = start[i] + fj * length[i];
        px[i] = bx + t * dx;
        py[i] = by + t * dy;
        pz[i] = bz + t * dz;
      }
    }
  }
};

// One ray's kept intervals and their constants, reused from ray to ray.
template <typename scalar_t>
struct RayScratch {
  std::vector<int32_t> kept;  // k of each kept interval (walks that skip)
  std::vector<scalar_t> length, midpoint;  // per kept interval
  std::vector<scalar_t> values;  // per kept interval, nc side by side: density, then the C emission channels
  RayTerms<scalar_t> terms;
};

std::tuple<at::Tensor, at::Tensor, at::Tensor> march_rays_cpu(
    const at::Tensor& origins, const at::Tensor& directions, const at::Tensor& t_near,
    const at::Tensor& path_length, const at::Tensor& occupancy, const at::Tensor& minorant,
    const at::Tensor& grid_lo, const at::Tensor& inv_cell, double step, double margin, double stop_optical_depth,
    int64_t lookup_every, const std::optional<at::Tensor>& group_occupancy, const at::Tensor& volume,
    const at::Tensor& volume_origin, const at::Tensor& volume_scale, c10::ArrayRef<double> fractions,
    c10::ArrayRef<double> weights, bool emission, bool color, bool optical_depth_only) {
  const WalkTensors in = check_walk_inputs("march_rays", origins, directions, t_near, path_length, occupancy, minorant,
                                          grid_lo, inv_cell, step, lookup_every, group_occupancy);
  TORCH_CHECK(volume.dim() == 4 && volume.size(0) > 0 && volume.size(1) > 0 && volume.size(2) > 0 &&
                  volume.size(3) >= 1,
              "march_rays: volume must have shape (D, H, W, 1 + C), not empty, got ", volume.sizes());
  TORCH_CHECK(volume_origin.numel() == 3 && volume_scale.numel() == 3,
              "march_rays: volume_origin and volume_scale must have 3 entries");
  const auto dtype = in.origins.scalar_type();
  for (const auto* t : {&volume, &volume_origin, &volume_scale}) {
    TORCH_CHECK(t->scalar_type() == dtype, "march_rays: the volume, its origin and scale must have dtype ", dtype,
                ", got ", t->scalar_type());
  }
  const int64_t K = static_cast<int64_t>(fractions.size());
  TORCH_CHECK(K >= 1 && K <= kBlock && static_cast<int64_t>(weights.size()) == K,
              "march_rays: a rule needs 1 to ", kBlock, " nodes and a weight for each, got ", K, " nodes and ",
              weights.size(), " weights");
  for (const double f : fractions) {
    TORCH_CHECK(f >= 0.0 && f <= 1.0, "march_rays: node fractions must lie in [0, 1], got ", f);
  }
  const auto v = usable_layout(volume), vo = volume_origin.contiguous(), vs = volume_scale.contiguous();
  const int64_t D = v.size(0), H = v.size(1), W = v.size(2);
  const int64_t C = emission && !optical_depth_only ? v.size(3) - 1 : 0;  // emission channels composited
  const int64_t n_values = 1 + C;                                        // channels looked up
  const Strides st = strides_of(v);
  const int64_t R = in.rays;
  auto emitted = at::empty({R, C}, in.origins.options());
  auto optical_depth = at::empty({R}, in.origins.options());
  auto depth = at::empty({optical_depth_only ? 0 : R}, in.origins.options());
  AT_DISPATCH_FLOATING_TYPES(dtype, "march_rays", [&] {
    const KeptIntervals<scalar_t> walks("march_rays", in, step, margin, stop_optical_depth, lookup_every, false);
    const scalar_t* o = in.origins.const_data_ptr<scalar_t>();
    const scalar_t* dir = in.directions.const_data_ptr<scalar_t>();
    const scalar_t* tn = in.t_near.const_data_ptr<scalar_t>();
    const scalar_t* len = in.path_length.const_data_ptr<scalar_t>();
    const scalar_t* vp = v.const_data_ptr<scalar_t>();
    const scalar_t* op = vo.const_data_ptr<scalar_t>();
    const scalar_t* sp = vs.const_data_ptr<scalar_t>();
    scalar_t* out_e = emitted.mutable_data_ptr<scalar_t>();
    scalar_t* out_tau = optical_depth.mutable_data_ptr<scalar_t>();
    scalar_t* out_depth = optical_depth_only ? nullptr : depth.mutable_data_ptr<scalar_t>();
    const scalar_t h = static_cast<scalar_t>(step);
    const std::vector<scalar_t> f(fractions.begin(), fractions.end()), w(weights.begin(), weights.end());
    const bool uniform = std::all_of(weights.begin(), weights.end(), [&](double x) { return x == weights[0]; });
    // Interval indices are 32-bit inside (NodeBlock): checked for every ray before any is walked.
    for (int64_t r = 0; r < R; ++r) {
      TORCH_CHECK(walks.walk.n_intervals(r) <= std::numeric_limits<int32_t>::max(), "march_rays: ray ", r,
                  " has more than 2^31 - 1 intervals (path length ", len[r], ", step ", step, ")");
    }
    const int64_t per_block = kBlock / K;  // intervals whose nodes fill one block of lookups
    dispatch_layout(v, n_values, [&](auto index, auto channels) {
      using index_t = decltype(index);
      constexpr int NC = decltype(channels)::value;
      const int64_t nc = NC > 0 ? NC : n_values;
      const bool lanes = NC == 4 && kHaveLanes4 && st.c == 1;
      constexpr int64_t rays_per_block = 64;
      parallel_for_dealt_blocks((R + rays_per_block - 1) / rays_per_block, [&](int64_t block) {
        RayScratch<scalar_t> ray;
        CornerBlock<scalar_t, index_t> corners;
        NodeBlock<scalar_t> block_nodes;
        std::vector<scalar_t> nodes(K > 1 ? kBlock * nc : 0);  // the node values of a block (rules of K > 1 nodes)
        std::vector<double> acc(std::max<int64_t>(C, 1));
        for (int64_t r = block * rays_per_block; r < std::min(R, (block + 1) * rays_per_block); ++r) {
          // The kept intervals: each ray's first ones where every cell is occupied, else the walk's.
          int64_t n;
          if (walks.walk.dense) {
            n = walks.prefix_count(r);
          } else {
            ray.kept.clear();
            n = walks.walk.walk(r, [&](int64_t k, int64_t) { ray.kept.push_back(static_cast<int32_t>(k)); });
          }
          ray.length.resize(n);
          ray.midpoint.resize(n);
          ray.values.resize(n * nc + 1);  // (+ 1: ForwardInputs::padded)
          const scalar_t L = len[r], entry = tn[r];
          scalar_t base[3], d[3];
          for (int a = 0; a < 3; ++a) {
            d[a] = dir[3 * r + a];
            base[a] = o[3 * r + a] + entry * d[a];
          }
          for (int64_t i0 = 0; i0 < n; i0 += per_block) {
            const int ni = static_cast<int>(std::min(n, i0 + per_block) - i0);
            for (int i = 0; i < ni; ++i)
              block_nodes.k[i] = walks.walk.dense ? static_cast<int32_t>(i0 + i) : ray.kept[i0 + i];
            block_nodes.place(ni, static_cast<int>(K), f.data(), h, L, entry, base, d, ray.length.data() + i0,
                              ray.midpoint.data() + i0);
            const int count = ni * static_cast<int>(K);
            corners.fill_soa(block_nodes.x, block_nodes.y, block_nodes.z, count, op, sp, D, H, W, st);
            if (K == 1) {  // the node's values are the interval's constants: blended in place
              corners.blend_all(count, vp, st, nc, lanes, ray.values.data() + i0 * nc, nc);
              continue;
            }
            corners.blend_all(count, vp, st, nc, lanes, nodes.data(), nc);
            for (int i = 0; i < ni; ++i) {
              for (int64_t c = 0; c < nc; ++c)
                ray.values[(i0 + i) * nc + c] = rule_mean(nodes.data() + i * nc + c, ni * nc, K, w.data(), uniform);
            }
          }
          if (optical_depth_only) {  // as segmented_sum(density * length): the products summed in double
            double running = 0.0;
            for (int64_t i = 0; i < n; ++i) running += static_cast<double>(ray.values[i * nc] * ray.length[i]);
            out_tau[r] = static_cast<scalar_t>(running);
            continue;
          }
          const ForwardInputs<scalar_t> args{ray.length.data(), ray.midpoint.data(), ray.values.data() + (C > 0 ? 1 : 0), nc, 1, C,
                                             color, true};
          double depth_sum;
          out_tau[r] = static_cast<scalar_t>(
              composite_ray(ray.terms, ray.values.data(), nc, args, 0, n, acc.data(), &depth_sum));
          out_depth[r] = static_cast<scalar_t>(depth_sum);
          for (int64_t c = 0; c < C; ++c) out_e[r * C + c] = static_cast<scalar_t>(acc[c]);
        }
      });
    });
  });
  return {emitted, optical_depth, depth};
}

}  // namespace

TORCH_LIBRARY_IMPL(torchvol, CPU, m) { m.impl("march_rays", &march_rays_cpu); }

}  // namespace torchvol
