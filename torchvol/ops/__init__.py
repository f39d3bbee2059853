"""Python wrappers of the C++ ops (``torch.ops.torchvol.*``) and their torch twins.

One module per file of ``cpp_ext/``, and in each, every op's wrapper, its pure-torch twin,
its fake kernel (``torch.library.register_fake``, for ``torch.compile``) and its autograd
formula (``register_autograd``) side by side:

- :mod:`~torchvol.ops.ray_box`: ``ray_box_intersect`` (clip rays to the box) and
  ``ray_end_points`` (where they enter and leave it).
- :mod:`~torchvol.ops.ray_order`: ``ray_order_keys`` (sort rays by where they cross the box).
- :mod:`~torchvol.ops.intervals`: ``occupied_intervals`` (empty-space skipping and early
  termination: the kept intervals of each ray).
- :mod:`~torchvol.ops.segmented`: ``segmented_cumsum`` / ``segmented_sum`` /
  ``segment_broadcast`` (scans, sums and broadcasts of packed samples), ``segment_ids``,
  ``ray_points`` (sample positions) and ``interval_nodes`` (geometry of packed intervals).
- :mod:`~torchvol.ops.composite`: ``composite_rays`` (compositing along rays, with its own
  backward op).
- :mod:`~torchvol.ops.trilinear`: ``trilinear`` (the grid lookup, with its own backward op:
  ``grid_sample`` on CPU runs on one thread for a single volume).
- :mod:`~torchvol.ops.footprint`: ``footprint_bounds``, ``occupied_voxels``, ``window_reduce``
  (coarse bounds of a trilinear field, and their pooling).
- :mod:`~torchvol.ops.collisions`: ``sample_collisions`` (tentative collisions for delta /
  ratio / residual ratio tracking).
- :mod:`~torchvol.ops.reach`: ``optical_depth_reaches`` (render's early-termination check).
- :mod:`~torchvol.ops.march`: ``march_rays`` (a march without gradient, fused per ray: walk,
  lookup and compositing in one pass; its twin is the unfused march of
  :func:`torchvol.march.integrate.integrate_rays`, which calls it where nothing needs a gradient).
- :mod:`~torchvol.ops.skipped`: ``skipped_splat`` (the gradient volume of the intervals that
  skipping dropped, one pass: :mod:`torchvol.march.skipped`'s backward on CPU) and
  ``skipped_coefficients`` (its stretches and their coefficients from the kept intervals,
  one pass per ray), with their twins.
- :mod:`~torchvol.ops.light_space`: ``light_coordinates`` (where camera samples look up a light
  volume) and its twin.
- :mod:`~torchvol.ops.stack`: ``stack_channels`` (density and emission as one channels-last
  volume, what one lookup of every field reads) and its twin; ``stack_channels_into`` (the
  same, written into a buffer the caller keeps).
- :mod:`~torchvol.ops.total_variation`: ``total_variation_3d`` (a fit's prior, with its own
  backward op) and its twin.
- :mod:`~torchvol.ops._dispatch`: ``use_cpp``, the one choice every wrapper makes between
  its op and its twin.

Most ops are discrete and non-differentiable (tracking decisions), and values that carry
gradients are computed by torch ops on what they return. Some are fused and carry gradients
through their registered formulas: the scans, sums and broadcasts, ``ray_points``,
``trilinear``, ``stack_channels``, ``total_variation_3d`` and ``composite_rays``. Every op has a pure-torch twin with the same
semantics, used where the extension is not loaded or the tensors live on a device (or have
a dtype) the C++ kernels do not cover, and tested against it (``tests/ops/``).
``interval_nodes`` and ``composite_rays`` are not re-exported here but from
:mod:`torchvol.march.quadrature`, next to the torch maths they fuse (which imports
:mod:`~torchvol.ops.composite`, and so registers its op's fake kernel and autograd formula
whenever torchvol is imported).
"""
from .collisions import Collisions, sample_collisions, sample_collisions_torch
from .footprint import (
    footprint_bounds,
    footprint_bounds_torch,
    occupied_voxels,
    occupied_voxels_torch,
    window_reduce,
    window_reduce_torch,
)
from .intervals import occupied_intervals, occupied_intervals_torch
from .light_space import light_coordinates, light_coordinates_torch
from .march import march_rays
from .ray_box import ray_box_intersect, ray_box_intersect_torch, ray_end_points
from .ray_order import ray_order_keys, ray_order_keys_torch
from .skipped import skipped_coefficients, skipped_coefficients_torch, skipped_splat, skipped_splat_torch
from .stack import stack_channels, stack_channels_into, stack_channels_torch
from .total_variation import total_variation_3d, total_variation_3d_torch
from .reach import optical_depth_reaches, optical_depth_reaches_torch
from .segmented import (
    ray_points,
    ray_points_torch,
    segment_broadcast,
    segment_broadcast_torch,
    segment_ids,
    segmented_cumsum,
    segmented_cumsum_torch,
    segmented_sum,
    segmented_sum_torch,
)
from .trilinear import trilinear, trilinear_torch  # (the function shadows its module's name here)
from . import segmented

#: The accumulator dtype of scans and sums: float64 where the device has it.
accumulation_dtype = segmented.accumulation_dtype

__all__ = [
    "ray_box_intersect",
    "ray_box_intersect_torch",
    "ray_end_points",
    "ray_order_keys",
    "ray_order_keys_torch",
    "occupied_intervals",
    "occupied_intervals_torch",
    "segmented_cumsum",
    "segmented_cumsum_torch",
    "segmented_sum",
    "segment_broadcast",
    "segment_broadcast_torch",
    "segment_ids",
    "ray_points",
    "ray_points_torch",
    "segmented_sum_torch",
    "trilinear",
    "trilinear_torch",
    "footprint_bounds",
    "footprint_bounds_torch",
    "occupied_voxels",
    "occupied_voxels_torch",
    "window_reduce",
    "window_reduce_torch",
    "Collisions",
    "sample_collisions",
    "sample_collisions_torch",
    "optical_depth_reaches",
    "optical_depth_reaches_torch",
    "march_rays",
    "skipped_coefficients",
    "skipped_splat",
    "light_coordinates",
    "light_coordinates_torch",
    "stack_channels",
    "stack_channels_into",
    "stack_channels_torch",
    "total_variation_3d",
    "total_variation_3d_torch",
    "skipped_coefficients_torch",
    "skipped_splat_torch",
]
