"""Input checks at the public boundary.

Every check raises ``TypeError`` (wrong kind of object or dtype) or
``ValueError`` (wrong shape or value) with a message that names the argument,
the expected shape and the shape received. Value checks (finite, non-negative)
read the data and so synchronise with the device; public functions that call
them take ``validate=False`` to skip them in hot loops whose inputs are known good.
"""
from typing import Optional, Sequence, Union

import torch
from torch import Tensor


def check_floating_tensor(name: str, value: object) -> Tensor:
    """A floating-point tensor, or TypeError."""
    if not isinstance(value, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    if not value.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor (float32 or float64), got dtype {value.dtype}")
    return value


def as_floating_tensor(
    name: str, value: Union[Tensor, float, Sequence[float]], like: Optional[Tensor] = None
) -> Tensor:
    """Tensor, number or nested sequence of numbers -> floating tensor (dtype/device of ``like``)."""
    if isinstance(value, Tensor):
        return check_floating_tensor(name, value)
    try:
        kwargs = {} if like is None else {"dtype": like.dtype, "device": like.device}
        tensor = torch.as_tensor(value, **kwargs)
    except (TypeError, ValueError, RuntimeError) as error:
        raise TypeError(f"{name} must be a tensor or a sequence of numbers, got {type(value).__name__}") from error
    if not tensor.is_floating_point():
        tensor = tensor.to(torch.get_default_dtype() if like is None else like.dtype)
    return tensor


def check_shape(name: str, value: Tensor, expected: str, ok: bool) -> None:
    """ValueError naming ``expected`` and the shape received unless ``ok``."""
    if not ok:
        raise ValueError(f"{name} must have shape {expected}, got {tuple(value.shape)}")


def check_finite(name: str, value: Tensor) -> None:
    """ValueError if any entry is NaN or infinite (reads the data)."""
    if value.numel() and not bool(torch.isfinite(value).all()):
        bad = int((~torch.isfinite(value)).sum())
        raise ValueError(f"{name} must be finite, got {bad} NaN/inf entries in a tensor of shape {tuple(value.shape)}")


def check_nonnegative(name: str, value: Tensor) -> None:
    """ValueError if any entry is negative or NaN (reads the data)."""
    if value.numel() and not bool((value >= 0).all()):
        bad = int((~(value >= 0)).sum())
        raise ValueError(
            f"{name} must be non-negative and not NaN, got {bad} bad entries in a tensor of shape {tuple(value.shape)}"
        )


def check_positive_number(name: str, value: object) -> float:
    """A finite number > 0, or TypeError/ValueError."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    if not (value > 0 and value < float("inf")):
        raise ValueError(f"{name} must be a finite number > 0, got {value}")
    return float(value)


def check_same_float_dtype(names: Sequence[str], tensors: Sequence[Tensor]) -> None:
    """TypeError if the tensors do not share one dtype and one device."""
    first = tensors[0]
    for name, tensor in zip(names[1:], tensors[1:]):
        if tensor.dtype != first.dtype:
            raise TypeError(f"{name} has dtype {tensor.dtype} but {names[0]} has dtype {first.dtype}; use one dtype")
        if tensor.device != first.device:
            raise ValueError(f"{name} is on {tensor.device} but {names[0]} is on {first.device}; use one device")
