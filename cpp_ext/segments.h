// Parallel loops over rays whose work differs a lot from ray to ray, balanced.
//
// Rays in image order differ a lot in length (the box's edge against its middle, rays
// that miss it), and a batch sorted by where rays cross the box (render's reordering)
// has every miss at the end, so at::parallel_for's contiguous, equal ranges leave one
// thread with most of the work (measured 1.35x instead of 2x on two threads for a chunk
// of an image; 2x slower placement for a sorted batch). Two remedies:
// * parallel_for_segments, where the work is known (packed samples with offsets): tasks
//   of about equal work, counting each interval and each ray as one unit;
// * parallel_for_dealt_blocks, where it is not (walks whose length shows as they go):
//   blocks of rays dealt to tasks in turn.
#pragma once

#include <ATen/Parallel.h>

#include <algorithm>
#include <cstdint>
#include <vector>

namespace torchvol {

// Work units (intervals + rays) a task takes at least: below this, threads cost more than they save.
constexpr int64_t kSegmentGrain = 16384;

// Calls f(begin, end) for consecutive ranges of segments covering [0, n_segments) once,
// in parallel; segment s holds items offsets[s] .. offsets[s + 1]. Ranges have at least
// about `grain` units of work. Offsets that decrease (which f should report) still give a
// valid cover, just not a balanced one.
template <typename F>
void parallel_for_segments(const int64_t* offsets, int64_t n_segments, int64_t grain, const F& f) {
  if (n_segments <= 0) return;
  const auto work = [&](int64_t s) { return (offsets[s] - offsets[0]) + s; };  // of segments [0, s)
  const int64_t total = std::max<int64_t>(work(n_segments), n_segments);
  const int64_t n_tasks =
      std::max<int64_t>(1, std::min<int64_t>(4 * at::get_num_threads(), total / std::max<int64_t>(grain, 1)));
  if (n_tasks == 1) {
    f(int64_t{0}, n_segments);
    return;
  }
  std::vector<int64_t> cuts(n_tasks + 1, n_segments);
  cuts[0] = 0;
  for (int64_t t = 1; t < n_tasks; ++t) {
    const int64_t target = total * t / n_tasks;
    int64_t lo = cuts[t - 1], hi = n_segments;  // first s in [lo, hi] with work(s) >= target
    while (lo < hi) {
      const int64_t mid = lo + (hi - lo) / 2;
      if (work(mid) < target) lo = mid + 1; else hi = mid;
    }
    cuts[t] = lo;
  }
  at::parallel_for(0, n_tasks, 1, [&](int64_t begin, int64_t end) {
    for (int64_t t = begin; t < end; ++t) {
      if (cuts[t] < cuts[t + 1]) f(cuts[t], cuts[t + 1]);
    }
  });
}

// Calls f(b0, b1) for consecutive ranges of the segments begin .. end - 1 that hold about
// `items` items each (whole segments: one longer than that alone), in order.
template <typename F>
void for_segment_blocks(const int64_t* offsets, int64_t begin, int64_t end, int64_t items, const F& f) {
  int64_t b0 = begin;
  while (b0 < end) {
    int64_t b1 = b0 + 1;
    while (b1 < end && offsets[b1 + 1] - offsets[b0] <= items) ++b1;
    f(b0, b1);
    b0 = b1;
  }
}

// Calls f(b) once for every block b in [0, n_blocks), in parallel: a few tasks per thread,
// task t taking blocks t, t + T, t + 2T, ... (not a contiguous range), so that a run of
// costly or of empty blocks is shared out.
template <typename F>
void parallel_for_dealt_blocks(int64_t n_blocks, const F& f) {
  if (n_blocks <= 0) return;
  const int64_t n_tasks = std::max<int64_t>(1, std::min<int64_t>(n_blocks, 4 * at::get_num_threads()));
  at::parallel_for(0, n_tasks, 1, [&](int64_t begin, int64_t end) {
    for (int64_t task = begin; task < end; ++task) {
      for (int64_t b = task; b < n_blocks; b += n_tasks) f(b);
    }
  });
}

}  // namespace torchvol
