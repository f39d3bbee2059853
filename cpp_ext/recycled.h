// Dense gradient volumes whose memory is recycled: trilinear_backward returns one per chunk of
// a march (the whole grid's gradient, zeroed, then scattered into), autograd adds them up and
// frees them. glibc maps every allocation of 32 MB and more afresh, and faulting a fresh
// tensor's pages in costs several times zeroing warm memory (docs/design.md §6, "Memory"). So
// the memory of large volumes goes back to a small
// pool when the tensor dies (at most kKeepPerSize buffers of each size, kMaxPooledBytes in
// all: it stays held by the process while the pool holds it, as a caching allocator's does),
// and zeros_like / empty hand it out again.
#pragma once

#include <ATen/ATen.h>

#include <cstdlib>
#include <mutex>
#include <vector>

namespace torchvol {
namespace recycled {

constexpr size_t kMinBytes = size_t(4) << 20;         // smaller ones: at::zeros (faults are cheap)
constexpr size_t kMaxPooledBytes = size_t(256) << 20;  // held in all, at most
constexpr int kKeepPerSize = 3;  // a training step's stacked fields, the running sum, one chunk's

struct Pool {
  std::mutex mutex;
  std::vector<std::pair<size_t, void*>> free;  // (bytes, memory)
  size_t held = 0;
};

inline Pool& pool() {
  static Pool* const instance = new Pool();  // (never destroyed: tensors may die at exit)
  return *instance;
}

inline void give_back(size_t bytes, void* memory) {
  Pool& p = pool();
  {
    std::lock_guard<std::mutex> lock(p.mutex);
    int same = 0;
    for (const auto& entry : p.free) same += entry.first == bytes;
    if (same < kKeepPerSize && p.held + bytes <= kMaxPooledBytes) {
      p.free.emplace_back(bytes, memory);
      p.held += bytes;
      return;
    }
  }
  std::free(memory);
}

inline void* take(size_t bytes) {
  Pool& p = pool();
  std::lock_guard<std::mutex> lock(p.mutex);
  for (auto it = p.free.begin(); it != p.free.end(); ++it) {
    if (it->first == bytes) {
      void* memory = it->second;
      p.held -= bytes;
      p.free.erase(it);
      return memory;
    }
  }
  return nullptr;
}

// A tensor of these sizes and strides (dense: a permutation of a contiguous layout) on the CPU,
// its memory from (and back to) the pool; null where it is too small to pool.
inline at::Tensor pooled(at::IntArrayRef sizes, at::IntArrayRef strides, const at::TensorOptions& options,
                         size_t bytes) {
  if (bytes < kMinBytes || !options.device().is_cpu()) return at::Tensor();
  void* memory = take(bytes);
  if (memory == nullptr) {
    constexpr size_t align = 64;
    memory = std::aligned_alloc(align, (bytes + align - 1) / align * align);
    TORCH_CHECK(memory != nullptr, "out of memory allocating a ", bytes, "-byte gradient volume");
  }
  return at::from_blob(memory, sizes, strides, [bytes](void* p) { give_back(bytes, p); }, options);
}

// Uninitialised, contiguous (the caller writes every element).
inline at::Tensor empty(at::IntArrayRef sizes, const at::TensorOptions& options) {
  const size_t bytes = static_cast<size_t>(c10::multiply_integers(sizes)) * options.dtype().itemsize();
  at::Tensor out = pooled(sizes, c10::contiguous_strides(sizes), options, bytes);
  return out.defined() ? out : at::empty(sizes, options);
}

// Zeros with the sizes and strides of `like` (a dense tensor; zero_ fills it on the threads).
inline at::Tensor zeros_like(const at::Tensor& like) {
  const size_t bytes = static_cast<size_t>(like.numel()) * like.element_size();
  at::Tensor out = like.is_non_overlapping_and_dense() ? pooled(like.sizes(), like.strides(), like.options(), bytes)
                                                       : at::Tensor();
  return out.defined() ? out.zero_() : at::zeros_like(like);
}

}  // namespace recycled
}  // namespace torchvol
