// Sort keys that put rays with nearby paths through a box next to each other: the 6-D
// Morton code of each ray's entry and exit points in box units (two segments whose end
// points are close are close everywhere in a convex box), `bits` bits per coordinate;
// rays that miss the box (path length not > 0) get 1 << 6 bits, after every other key.
// The same arithmetic, in the input's precision, as the torch twin
// (torchvol/ops/ray_order.py, ray_order_keys_torch): the keys are equal.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cstdint>

namespace torchvol {
namespace {

at::Tensor ray_order_keys_cpu(const at::Tensor& origins, const at::Tensor& directions, const at::Tensor& t_near,
                              const at::Tensor& path_length, const at::Tensor& bounds, int64_t bits) {
  TORCH_CHECK(origins.dim() == 2 && origins.size(1) == 3, "ray_order_keys: origins must have shape (R, 3), got ",
              origins.sizes());
  const int64_t R = origins.size(0);
  TORCH_CHECK(directions.sizes() == origins.sizes(), "ray_order_keys: directions must have shape ", origins.sizes(),
              ", got ", directions.sizes());
  TORCH_CHECK(t_near.dim() == 1 && t_near.size(0) == R && path_length.sizes() == t_near.sizes(),
              "ray_order_keys: t_near and path_length must have shape (", R, "), got ", t_near.sizes(), " and ",
              path_length.sizes());
  TORCH_CHECK(bounds.dim() == 2 && bounds.size(0) == 2 && bounds.size(1) == 3,
              "ray_order_keys: bounds must have shape (2, 3), got ", bounds.sizes());
  TORCH_CHECK(bits >= 1 && bits <= 10, "ray_order_keys: bits must be in 1 .. 10, got ", bits);
  for (const auto* t : {&directions, &t_near, &path_length, &bounds}) {
    TORCH_CHECK(t->scalar_type() == origins.scalar_type(), "ray_order_keys: all inputs must have dtype ",
                origins.scalar_type(), ", got ", t->scalar_type());
  }
  const auto o = origins.contiguous(), d = directions.contiguous(), tn = t_near.contiguous(),
             len = path_length.contiguous(), b = bounds.contiguous();
  auto keys = at::empty({R}, o.options().dtype(at::kLong));
  const int64_t levels = int64_t(1) << bits, miss = int64_t(1) << (6 * bits);
  AT_DISPATCH_FLOATING_TYPES(o.scalar_type(), "ray_order_keys", [&] {
    const scalar_t* op = o.const_data_ptr<scalar_t>();
    const scalar_t* dp = d.const_data_ptr<scalar_t>();
    const scalar_t* tp = tn.const_data_ptr<scalar_t>();
    const scalar_t* lp = len.const_data_ptr<scalar_t>();
    const scalar_t* bp = b.const_data_ptr<scalar_t>();
    int64_t* kp = keys.mutable_data_ptr<int64_t>();
    scalar_t lo[3], size[3];
    for (int a = 0; a < 3; ++a) {
      lo[a] = bp[a];
      size[a] = bp[3 + a] - bp[a];
    }
    const scalar_t scale = static_cast<scalar_t>(levels);
    // Quantised box coordinate: truncation toward zero, then clamped to [0, levels - 1]
    // (NaN and anything below 0 give 0, as the twin's .long().clamp() does).
    const auto quantise = [&](scalar_t u) -> int64_t {
      const scalar_t v = u * scale;
      if (!(v > 0)) return 0;
      if (v >= static_cast<scalar_t>(levels - 1)) return levels - 1;
      return static_cast<int64_t>(v);
    };
    const auto spread = [bits](int64_t q) {  // bit j of q to bit 6 j
      int64_t out = 0;
      for (int64_t j = 0; j < bits; ++j) out |= ((q >> j) & 1) << (6 * j);
      return out;
    };
    at::parallel_for(0, R, 4096, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        const scalar_t t = tp[r], L = lp[r];
        if (!(L > 0)) {
          kp[r] = miss;
          continue;
        }
        int64_t key = 0;
        for (int a = 0; a < 3; ++a) {
          const scalar_t dir = dp[3 * r + a];
          const scalar_t entry = op[3 * r + a] + t * dir;
          const scalar_t exit = entry + L * dir;
          key |= spread(quantise((entry - lo[a]) / size[a])) << a;
          key |= spread(quantise((exit - lo[a]) / size[a])) << (3 + a);
        }
        kp[r] = key;
      }
    });
  });
  return keys;
}

}  // namespace

TORCH_LIBRARY_IMPL(torchvol, CPU, m) { m.impl("ray_order_keys", &ray_order_keys_cpu); }

}  // namespace torchvol
