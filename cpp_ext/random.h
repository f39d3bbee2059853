// Counter-based random numbers, identical in C++ and in torch (torchvol/ops/random.py):
// a 32-bit integer hash ("lowbias32", Chris Wellons' hash-prospector) of the
// (seed, ray, draw) triple, so each ray's stream is independent of threads and
// of the other rays.
#pragma once
#include <cstdint>

namespace torchvol {

inline uint32_t lowbias32(uint32_t x) {
  x ^= x >> 16;
  x *= 0x7feb352dU;
  x ^= x >> 15;
  x *= 0x846ca68bU;
  x ^= x >> 16;
  return x;
}

inline uint32_t ray_key(uint32_t seed, uint32_t ray) { return lowbias32(ray ^ lowbias32(seed)); }

// Uniform in [0, 1) with 53 random bits, from two hashes of the draw counter.
inline double uniform53(uint32_t key, uint32_t draw) {
  const uint32_t high = lowbias32(key ^ lowbias32(2 * draw)) >> 5;      // 27 bits
  const uint32_t low = lowbias32(key ^ lowbias32(2 * draw + 1)) >> 6;   // 26 bits
  return (static_cast<double>(high) * 67108864.0 + static_cast<double>(low)) * (1.0 / 9007199254740992.0);
}

}  // namespace torchvol
