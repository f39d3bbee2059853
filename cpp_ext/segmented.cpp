// Segmented (per-ray) exclusive scans over packed samples (DESIGN.md §6: one
// scan per ray, never one float32 cumsum across rays). Accumulates in double.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <vector>

namespace torchvol {
namespace {

at::Tensor segmented_cumsum_cpu(const at::Tensor& values, const at::Tensor& offsets, bool reverse) {
  TORCH_CHECK(values.dim() == 1, "segmented_cumsum: values must have shape (M,), got ", values.sizes());
  TORCH_CHECK(offsets.dim() == 1 && offsets.size(0) >= 1 && offsets.scalar_type() == at::kLong,
              "segmented_cumsum: offsets must be an int64 tensor (R + 1,), got ", offsets.scalar_type(),
              " ", offsets.sizes());
  const auto v = values.contiguous();
  const auto off = offsets.contiguous();
  const int64_t n_segments = off.size(0) - 1;
  const int64_t* off_ptr = off.const_data_ptr<int64_t>();
  TORCH_CHECK(off_ptr[0] == 0 && off_ptr[n_segments] == v.size(0),
              "segmented_cumsum: offsets must run from 0 to len(values) = ", v.size(0), ", got ",
              off_ptr[0], " to ", off_ptr[n_segments]);
  auto out = at::empty_like(v);
  AT_DISPATCH_FLOATING_TYPES(v.scalar_type(), "segmented_cumsum", [&] {
    const scalar_t* in = v.const_data_ptr<scalar_t>();
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, n_segments, 1024, [&](int64_t begin, int64_t end) {
      for (int64_t s = begin; s < end; ++s) {
        const int64_t first = off_ptr[s], last = off_ptr[s + 1];
        TORCH_CHECK(first <= last, "segmented_cumsum: offsets must be non-decreasing");
        double running = 0.0;
        if (!reverse) {
          for (int64_t i = first; i < last; ++i) {
            o[i] = static_cast<scalar_t>(running);
            running += static_cast<double>(in[i]);
          }
        } else {
          for (int64_t i = last - 1; i >= first; --i) {
            o[i] = static_cast<scalar_t>(running);
            running += static_cast<double>(in[i]);
          }
        }
      }
    });
  });
  return out;
}

at::Tensor segmented_sum_cpu(const at::Tensor& values, const at::Tensor& offsets) {
  TORCH_CHECK(values.dim() == 1 || values.dim() == 2,
              "segmented_sum: values must have shape (M,) or (M, C), got ", values.sizes());
  TORCH_CHECK(offsets.dim() == 1 && offsets.size(0) >= 1 && offsets.scalar_type() == at::kLong,
              "segmented_sum: offsets must be an int64 tensor (R + 1,), got ", offsets.scalar_type(), " ",
              offsets.sizes());
  const auto v = values.dim() == 1 ? values.reshape({-1, 1}).contiguous() : values.contiguous();
  const auto off = offsets.contiguous();
  const int64_t n_segments = off.size(0) - 1, channels = v.size(1);
  const int64_t* off_ptr = off.const_data_ptr<int64_t>();
  TORCH_CHECK(off_ptr[0] == 0 && off_ptr[n_segments] == v.size(0),
              "segmented_sum: offsets must run from 0 to len(values) = ", v.size(0), ", got ", off_ptr[0], " to ",
              off_ptr[n_segments]);
  auto out = at::empty({n_segments, channels}, v.options());
  AT_DISPATCH_FLOATING_TYPES(v.scalar_type(), "segmented_sum", [&] {
    const scalar_t* in = v.const_data_ptr<scalar_t>();
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, n_segments, 1024, [&](int64_t begin, int64_t end) {
      std::vector<double> running(channels);
      for (int64_t s = begin; s < end; ++s) {
        std::fill(running.begin(), running.end(), 0.0);
        for (int64_t i = off_ptr[s]; i < off_ptr[s + 1]; ++i)
          for (int64_t c = 0; c < channels; ++c) running[c] += static_cast<double>(in[i * channels + c]);
        for (int64_t c = 0; c < channels; ++c) o[s * channels + c] = static_cast<scalar_t>(running[c]);
      }
    });
  });
  return values.dim() == 1 ? out.reshape({n_segments}) : out;
}

at::Tensor segment_broadcast_cpu(const at::Tensor& values, const at::Tensor& offsets) {
  TORCH_CHECK(values.dim() == 1 || values.dim() == 2,
              "segment_broadcast: values must have shape (R,) or (R, C), got ", values.sizes());
  TORCH_CHECK(offsets.dim() == 1 && offsets.size(0) == values.size(0) + 1 && offsets.scalar_type() == at::kLong,
              "segment_broadcast: offsets must be an int64 tensor (R + 1,) = (", values.size(0) + 1, ",), got ",
              offsets.scalar_type(), " ", offsets.sizes());
  const auto v = values.dim() == 1 ? values.reshape({-1, 1}).contiguous() : values.contiguous();
  const auto off = offsets.contiguous();
  const int64_t n_segments = v.size(0), channels = v.size(1);
  const int64_t* off_ptr = off.const_data_ptr<int64_t>();
  TORCH_CHECK(off_ptr[0] == 0, "segment_broadcast: offsets must start at 0, got ", off_ptr[0]);
  const int64_t total = off_ptr[n_segments];
  auto out = at::empty({total, channels}, v.options());
  AT_DISPATCH_FLOATING_TYPES(v.scalar_type(), "segment_broadcast", [&] {
    const scalar_t* in = v.const_data_ptr<scalar_t>();
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, n_segments, 1024, [&](int64_t begin, int64_t end) {
      for (int64_t s = begin; s < end; ++s)
        for (int64_t i = off_ptr[s]; i < off_ptr[s + 1]; ++i)
          for (int64_t c = 0; c < channels; ++c) o[i * channels + c] = in[s * channels + c];
    });
  });
  return values.dim() == 1 ? out.reshape({total}) : out;
}

}  // namespace

TORCH_LIBRARY_IMPL(torchvol, CPU, m) {
  m.impl("segmented_cumsum", &segmented_cumsum_cpu);
  m.impl("segmented_sum", &segmented_sum_cpu);
  m.impl("segment_broadcast", &segment_broadcast_cpu);
}

}  // namespace torchvol
