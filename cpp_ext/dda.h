// Amanatides–Woo DDA over a coarse grid (x -> W, y -> H, z -> D): the cells a ray
// segment crosses, in order, with the distance at which it leaves each one. Shared
// by the collision walk (collisions.cpp) and the optical-depth bound (reach.cpp).
#pragma once
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>

namespace torchvol {

template <typename scalar_t>
struct CellWalk {
  scalar_t s_next[3];   // distance from the entry to the next face crossing, per axis
  scalar_t s_delta[3];  // distance between crossings, per axis
  int64_t idx[3], step[3], dims[3];

  // The cell holding entry (clamped to the grid) and the first crossings, for a grid
  // with corner lo, cell size cell and dims (x, y, z) cells.
  CellWalk(const scalar_t entry[3], const scalar_t dir[3], const scalar_t lo[3], const scalar_t cell[3],
           const int64_t grid_dims[3]) {
    constexpr scalar_t inf = std::numeric_limits<scalar_t>::infinity();
    for (int a = 0; a < 3; ++a) {
      dims[a] = grid_dims[a];
      const scalar_t u = std::floor((entry[a] - lo[a]) / cell[a]);
      idx[a] = static_cast<int64_t>(std::min(std::max(u, scalar_t(0)), scalar_t(dims[a] - 1)));
      if (dir[a] > scalar_t(0)) {
        s_next[a] = (lo[a] + scalar_t(idx[a] + 1) * cell[a] - entry[a]) / dir[a];
        s_delta[a] = cell[a] / dir[a];
        step[a] = 1;
      } else if (dir[a] < scalar_t(0)) {
        s_next[a] = (lo[a] + scalar_t(idx[a]) * cell[a] - entry[a]) / dir[a];
        s_delta[a] = -cell[a] / dir[a];
        step[a] = -1;
      } else {
        s_next[a] = inf;
        s_delta[a] = inf;
        step[a] = 0;
      }
    }
  }

  // The axis whose face the ray crosses next (the first minimum, x before y before z).
  int axis() const {
    int a = 0;
    if (s_next[1] < s_next[a]) a = 1;
    if (s_next[2] < s_next[a]) a = 2;
    return a;
  }

  int64_t flat() const { return (idx[2] * dims[1] + idx[1]) * dims[0] + idx[0]; }

  // Cross into the next cell along axis a; false once that leaves the grid.
  bool advance(int a) {
    idx[a] += step[a];
    s_next[a] += s_delta[a];
    return idx[a] >= 0 && idx[a] < dims[a];
  }
};

}  // namespace torchvol
