// TORCHVOL_AVX2_CLONES: a function so marked is also compiled for AVX2 and the copy to
// run is picked when the extension loads (GCC/Clang target_clones, which needs glibc's
// ifunc: x86-64 Linux with glibc only; elsewhere it is one ordinary function). The
// extension itself is built for baseline x86-64 (SSE2), so loops the compiler
// vectorises run 4 float lanes wide there and 8 in the AVX2 copy. FMA is deliberately
// not in the target, and setup.py builds with -ffp-contract=off (AVX-512 has FMA): no
// contraction of a * b + c, so every copy gives the same bits.
// TORCHVOL_AVX512_CLONES: also an AVX-512F copy, 16 float lanes, for the loops over arrays
// of the fused march (its exponentials, node placement and corner fill): on the 2-core
// Skylake-SP VM the exponentials' share of a 256² render fell from 18 % to 9 %, the same
// bits (the radiance and transmittance of bench_baseline's render compared bitwise).
#pragma once

#include <cstdlib>  // a libc header: defines __GLIBC__ where glibc is the libc

#if defined(__x86_64__) && defined(__GLIBC__) && (defined(__GNUC__) || defined(__clang__))
#define TORCHVOL_AVX2_CLONES __attribute__((target_clones("avx2", "default")))
#define TORCHVOL_AVX512_CLONES __attribute__((target_clones("avx512f", "avx2", "default")))
#else
#define TORCHVOL_AVX2_CLONES
#define TORCHVOL_AVX512_CLONES
#endif
