"""Loading of the optional C++ extension ``torchvol._C``.

Set ``TORCHVOL_DISABLE_EXTENSION=1`` to force the pure-torch paths (tests use it
to check that the package works without a compiler).
"""
import os
import warnings

import torch  # noqa: F401  (loads libtorch, which _C links against)

_LOADED = False
_ERROR = None

if os.environ.get("TORCHVOL_DISABLE_EXTENSION", "0") == "1":
    _ERROR = "disabled by TORCHVOL_DISABLE_EXTENSION=1"
else:
    try:
        from .. import _C  # noqa: F401  (registers torch.ops.torchvol.*)

        _LOADED = True
    except ImportError as error:  # not built: no compiler, or an install without it
        _ERROR = str(error)

if not _LOADED:
    warnings.warn(
        f"torchvol: C++ extension torchvol._C not loaded ({_ERROR}); using the pure-torch "
        "paths, which give the same results more slowly.",
        RuntimeWarning,
        stacklevel=2,
    )


def has_extension() -> bool:
    """Whether the C++ extension ``torchvol._C`` is loaded.

    Every op has a pure-torch twin, so torchvol works either way; the extension
    only makes tracking faster on CPU tensors.

    Example:
        >>> import torchvol as tv
        >>> isinstance(tv.has_extension(), bool)
        True
    """
    return _LOADED
