"""The one choice between a C++ op and its torch twin, which every wrapper in :mod:`torchvol.ops` makes.

The kernels of ``torchvol._C`` are registered for CPU tensors only, and most dispatch on
float32 and float64: a wrapper calls its op where both hold, and its pure-torch twin
(the same semantics) everywhere else: without the extension, on other devices, for
other dtypes.
"""
from typing import Optional, Tuple

import torch
from torch import Tensor

from ._ext import has_extension

#: The dtypes the floating-point kernels dispatch on.
FLOATS = (torch.float32, torch.float64)
#: ... and those of the kernels that also take bool masks (``footprint_bounds``, ``window_reduce``).
FLOATS_AND_BOOL = FLOATS + (torch.bool,)


def use_cpp(*tensors: Tensor, dtypes: Optional[Tuple[torch.dtype, ...]] = FLOATS) -> bool:
    """Whether a wrapper calls its C++ op rather than its torch twin.

    Args:
        tensors: the tensors the op is decided by (each wrapper names its own).
        dtypes: the dtypes the op takes; None: any (the op checks them itself).

    Returns:
        True where the extension is loaded, every one of ``tensors`` is on the CPU and,
        unless ``dtypes`` is None, has a dtype in ``dtypes``.
    """
    if not has_extension():
        return False
    for tensor in tensors:
        if tensor.device.type != "cpu" or (dtypes is not None and tensor.dtype not in dtypes):
            return False
    return True
