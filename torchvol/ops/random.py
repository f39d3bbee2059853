"""Counter-based random numbers, the same in torch as in the C++ extension (cpp_ext/random.h).

A 32-bit integer hash ("lowbias32", from Chris Wellons' hash-prospector) of
(seed, ray, draw): ray r's d-th uniform depends on nothing else, so results are
reproducible whatever the thread count or batch split, and the C++ op and its
torch twin draw the same numbers. 32-bit products are formed in int64 and
masked, so every intermediate stays exact.
"""
import torch
from torch import Tensor

__all__ = ["lowbias32", "ray_key", "uniform53", "seed_from"]

_MASK = 0xFFFFFFFF


def lowbias32(x: Tensor) -> Tensor:
    """The hash of uint32 values held in an int64 tensor (values in [0, 2**32))."""
    x = x ^ (x >> 16)
    x = (x * 0x7FEB352D) & _MASK
    x = x ^ (x >> 15)
    x = (x * 0x846CA68B) & _MASK
    return x ^ (x >> 16)


def ray_key(seed: int, ray: Tensor) -> Tensor:
    """Per-ray stream key from a 32-bit seed and int64 ray indices."""
    seed_hash = lowbias32(torch.tensor(seed & _MASK, dtype=torch.int64, device=ray.device))
    return lowbias32((ray & _MASK) ^ seed_hash)


def uniform53(key: Tensor, draw: Tensor) -> Tensor:
    """Uniform float64 in [0, 1) with 53 random bits for stream ``key``, draw number ``draw``."""
    high = lowbias32(key ^ lowbias32((2 * draw) & _MASK)) >> 5
    low = lowbias32(key ^ lowbias32((2 * draw + 1) & _MASK)) >> 6
    return (high.double() * 67108864.0 + low.double()) * (1.0 / 9007199254740992.0)


def seed_from(generator=None, seed=None) -> int:
    """A 32-bit seed: ``seed`` if given, else drawn from ``generator`` (or torch's global one)."""
    if seed is not None:
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise TypeError(f"seed must be an int, got {type(seed).__name__}")
        return seed & _MASK
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator, got {type(generator).__name__}")
    return int(torch.randint(0, 2**32, (), generator=generator, dtype=torch.int64))
