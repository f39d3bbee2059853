"""Datasets for ``torchvol fit DATA``: multi-view images with their cameras, plus the physics.

A dataset is either a **NeRF-synthetic folder** (the format of Blender's NeRF exports and
of instant-ngp) with an optional ``"torchvol"`` object that says what the images cannot,
or an **.npz of rays** with an optional JSON sidecar holding that object.

Folder layout::

    DATA/transforms_train.json      required
    DATA/transforms_val.json        optional
    DATA/transforms_test.json       optional (the held-out split: test, else val, else none;
                                    when both exist, val is not read)
    DATA/train/r_0.png ...          wherever the frames' file_path say

A transforms file::

    {
      "camera_angle_x": 0.6911,           # or "fl_x", "fl_y", "cx", "cy", "w", "h" (pixels)
      "srgb": false,                      # optional: pixel values are sRGB-encoded
      "torchvol": { ... },                # optional, see below; only train's counts
      "frames": [
        {"file_path": "./train/r_0",      # relative to the json's folder
         "transform_matrix": [[...], [...], [...], [0, 0, 0, 1]]},
        ...
      ]
    }

**Intrinsics** (OpenCV pinhole, pixel (v, u) centred at (u + 0.5, v + 0.5)):

- ``camera_angle_x`` (radians, the horizontal field of view): fx = fy = 0.5 w / tan(0.5
  camera_angle_x); an optional ``camera_angle_y`` gives fy = 0.5 h / tan(0.5 camera_angle_y);
- or ``fl_x`` (``fl_y`` defaults to ``fl_x``), ``cx``, ``cy``, ``w``, ``h`` in pixels (as
  instant-ngp writes them; keys not listed here, such as ``aabb_scale``, are ignored);
- ``cx`` and ``cy`` default to w / 2 and h / 2; ``w`` and ``h`` default to the image's size
  and, when given, must equal it;
- each key may sit at the top level of the file or in a frame; a frame's keys override the
  top level's, and within one level ``fl_x`` overrides ``camera_angle_x``;
- lens distortion (``k1``, ``k2``, ``k3``, ``k4``, ``p1``, ``p2``) must be absent or 0.

**Poses**: ``transform_matrix`` is the camera-to-world of an OpenGL / Blender camera (x
right, y up, looking down −z), 4×4 and rigid (rotation orthonormal to 1e-4 with det +1,
last row [0, 0, 0, 1] to 1e-6). It is converted, by :func:`opengl_to_opencv` alone, to
torchvol's OpenCV convention (x right, y down, z forward): ``cam_to_world @ diag(1, -1, -1,
1)``, i.e. the camera's y and z axes flip and its position stays.

**Images**: ``file_path`` with an extension names the file (``.png``, ``.npy``, ``.exr``;
``.jpg`` too); without one, ``.png`` is tried, then ``.npy``, then ``.exr``.

- PNG: 8- or 16-bit, values / 255 or / 65535 (16-bit colour PNGs are decoded by :mod:`torchvol.fit.png`, since
  Pillow reads them as 8-bit); the PNG's own colour chunks (gAMA, sRGB, iCCP) are ignored;
- ``.npy``: floating point, (H, W) or (H, W, C), taken as they are (HDR values allowed);
- ``.exr``: read through imageio where it has a plugin that reads OpenEXR (else a
  :class:`DatasetError` saying how to get one).

Channels: grey (H, W) or (H, W, 1) gives C = 1; RGB gives C = 3; with alpha (grey + alpha,
RGBA) the colour is composited over the physics background, ``rgb * a + background * (1 -
a)`` (straight, not premultiplied, alpha). Values are linear radiance unless the file says
``"srgb": true`` at its top level (each file's own flag), when colour (not alpha) is decoded
first: ``c <= 0.04045 ? c / 12.92 : ((c + 0.055) / 1.055) ** 2.4``. All frames of a split
share one size and one channel count; the held-out split has train's channel count.

**The "torchvol" object** (all keys optional, unknown keys are an error)::

    "torchvol": {
      "bounds": [[-1.5, -1.5, -1.5], [1.5, 1.5, 1.5]],   # the grid's box (default shown)
      "model": "emission",              # "absorption" | "emission" | "single_scattering"
      "emission_mode": "source",        # "source" (L_e per unit length) | "color" (σ_t·c)
      "background": 0,                  # a number or C numbers; default 1 for absorption, else 0
      "albedo": 0.8,                    # single_scattering: the known albedo, a number or C
                                        #   numbers in [0, 1]; required unless fit_albedo,
                                        #   where it is the starting value
      "fit_albedo": false,              # single_scattering: fit the albedo too
      "phase": {"type": "henyey_greenstein", "g": 0.4},   # single_scattering; default
                                        #   isotropic; "isotropic" | "henyey_greenstein"
                                        #   (g required, |g| < 1) | "rayleigh"
      "lights": [                       # single_scattering: at least one
        {"type": "directional", "direction": [0, 0, -1], "irradiance": 1.0},
        {"type": "point", "position": [0, 0, 3], "intensity": [1, 1, 1]}
      ]
    }

A light's ``direction`` is where the light travels (as :class:`torchvol.DirectionalLight`);
``irradiance`` / ``intensity`` default to 1 and have 1 or C channels, >= 0. ``albedo``,
``fit_albedo: true``, ``phase`` and ``lights`` are an error for the other models.

**An .npz of rays**: ``origins (N, 3)``, ``directions (N, 3)`` (non-zero), ``pixels (N,
C)`` (final linear values: no alpha, no sRGB, any C >= 1), optionally ``test_origins``,
``test_directions`` and ``test_pixels`` (all three; M rays, same C). Its physics is the JSON
sidecar at the same path with ``.json`` for ``.npz``: the "torchvol" object itself, or ``{"torchvol":
{...}}``; without a sidecar the defaults apply.

**Bad data** raises :class:`DatasetError` (a ``ValueError``) naming the file and the field,
before anything is fitted: a missing file or image (with the paths tried), an image whose
size differs from ``w`` / ``h``, a matrix that is not 4×4 or not rigid, unknown models, phase
or light types, emission modes or "torchvol" keys, a zero light direction, background,
albedo or light power with neither 1 nor C channels, non-finite numbers or pixels, alpha
outside [0, 1], bounds with min >= max, frames of different sizes or channel counts, .npz
arrays missing or of the wrong shapes.

:func:`write_dataset` writes this format (used by ``torchvol demo-data DIR``): 16- or 8-bit
PNGs, values clipped to [0, 1]. :func:`load_cameras` reads only the cameras of a transforms
file (for ``torchvol render GRID --cameras transforms.json``), at the file's size or another.
"""
import json
import math
import os
import warnings
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from ..core.io import atomic_open
from ..core.lights import DirectionalLight, Light, PointLight
from ..core.phase import HenyeyGreenstein, Isotropic, PhaseFunction, Rayleigh
from ..core.rays import Rays, rays_from_pinhole
from .png import PNGError, decode_png, encode_png, png_header

__all__ = [
    "DatasetError",
    "Physics",
    "physics_from_json",
    "Views",
    "Dataset",
    "load_dataset",
    "load_cameras",
    "opengl_to_opencv",
    "write_dataset",
    "MODELS",
    "EMISSION_MODES",
    "PHASES",
    "LIGHTS",
    "DEFAULT_BOUNDS",
]

MODELS = ("absorption", "emission", "single_scattering")
EMISSION_MODES = ("source", "color")
PHASES = ("isotropic", "henyey_greenstein", "rayleigh")
LIGHTS = ("directional", "point")
DEFAULT_BOUNDS = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))

#: Extensions tried, in order, for a file_path without one.
IMAGE_EXTENSIONS = (".png", ".npy", ".exr")
_KNOWN_EXTENSIONS = IMAGE_EXTENSIONS + (".jpg", ".jpeg")
_SPLITS = ("train", "val", "test")
_INTRINSIC_KEYS = ("camera_angle_x", "camera_angle_y", "fl_x", "fl_y", "cx", "cy", "w", "h")
_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
_PHYSICS_KEYS = ("bounds", "model", "emission_mode", "background", "albedo", "fit_albedo", "phase", "lights")
_ORTHONORMAL_TOL = 1e-4
_LAST_ROW_TOL = 1e-6
_EXR_HINT = (
    "reading OpenEXR needs an imageio plugin that supports it: `pip install opencv-python` and set "
    "OPENCV_IO_ENABLE_OPENEXR=1 (imageio's opencv plugin), or run `imageio_download_bin freeimage` (its "
    "freeimage plugin); or save the frames as float .npy (H, W, C) instead"
)


class DatasetError(ValueError):
    """Bad dataset: the message names the file and the field."""


def _fail(where: Any, field_name: Optional[str], message: str) -> DatasetError:
    prefix = f"{where}: " if field_name is None else f"{where}: {field_name}: "
    return DatasetError(prefix + message)


# --------------------------------------------------------------------------- numbers


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _number(value: Any, where: Any, name: str) -> float:
    """A finite JSON number."""
    if not _is_number(value):
        raise _fail(where, name, f"must be a number, got {value!r}")
    if not math.isfinite(value):
        raise _fail(where, name, f"must be finite, got {value!r}")
    return float(value)


def _array(value: Any, where: Any, name: str, what: str) -> np.ndarray:
    """A finite float64 array from a JSON number or (nested) list of numbers."""
    def numbers_only(v):
        if isinstance(v, (list, tuple)):
            return all(numbers_only(x) for x in v)
        return _is_number(v)

    if not numbers_only(value):
        raise _fail(where, name, f"must be {what}, got {value!r}")
    try:
        array = np.asarray(value, dtype=np.float64)
    except ValueError as error:  # ragged lists
        raise _fail(where, name, f"must be {what}, got a ragged list {value!r}") from error
    if not np.isfinite(array).all():
        raise _fail(where, name, f"must be finite, got {value!r}")
    return array


def _channels_value(value: Any, channels: int, where: Any, name: str) -> np.ndarray:
    """A number or a list of 1 or C numbers -> (C,) float64."""
    array = _array(value, where, name, f"a number or a list of {channels} numbers")
    array = array.reshape(1) if array.ndim == 0 else array
    if array.ndim != 1 or array.shape[0] not in (1, channels):
        raise _fail(
            where, name, f"must be a number or a list of 1 or {channels} numbers (the images' channel count C = "
            f"{channels}), got {len(array) if array.ndim == 1 else tuple(array.shape)} values: {value!r}"
        )
    return np.broadcast_to(array, (channels,)).copy()


def _pretty(value: float) -> float:
    """The shortest float64 that rounds to the same float32 (tidy JSON, exact float32 round trip)."""
    return float(str(np.float32(value))) + 0.0  # + 0.0: no -0.0


def _pretty_list(tensor: Tensor) -> list:
    return [_pretty(v) for v in tensor.detach().cpu().reshape(-1).tolist()]


# --------------------------------------------------------------------------- physics


@dataclass(eq=False)
class Physics:
    """What the images cannot tell: the box, the model, the background, albedo, phase and lights.

    Attributes:
        bounds: `(2, 3)` float32 ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]``, min < max.
        model: ``"absorption"`` | ``"emission"`` | ``"single_scattering"``.
        background: `(C,)` float32 radiance from behind, broadcast to the images' channel count.
        albedo: `(C,)` float32 known albedo in [0, 1] (single_scattering; with ``fit_albedo``, the
            starting value), or None.
        fit_albedo: fit the albedo too (single_scattering only).
        phase: the phase function (single_scattering; ``Isotropic()`` when None is given), else None.
        lights: the lights (single_scattering: at least one), else ``()``.
        emission_mode: ``"source"`` (L_e per unit length) or ``"color"`` (σ_t·c).

    Built by :func:`physics_from_json`; constructing one directly checks the same rules
    (raising :class:`DatasetError`) and converts bounds, background and albedo to float32.
    """

    bounds: Tensor
    model: str
    background: Tensor
    albedo: Optional[Tensor] = None
    fit_albedo: bool = False
    phase: Optional[PhaseFunction] = None
    lights: Tuple[Light, ...] = ()
    emission_mode: str = "source"

    def __post_init__(self):
        where = "Physics"
        self.bounds = torch.as_tensor(self.bounds, dtype=torch.float32).detach().clone()
        if self.bounds.shape != (2, 3) or not bool(torch.isfinite(self.bounds).all()):
            raise _fail(where, "bounds", f"must be finite, of shape (2, 3), got {self.bounds.tolist()}")
        if not bool((self.bounds[0] < self.bounds[1]).all()):
            raise _fail(where, "bounds", f"must have min < max on every axis, got {self.bounds.tolist()}")
        if self.model not in MODELS:
            raise _fail(where, "model", f"must be one of {', '.join(MODELS)}; got {self.model!r}")
        if self.emission_mode not in EMISSION_MODES:
            raise _fail(where, "emission_mode",
                        f"must be one of {', '.join(EMISSION_MODES)}; got {self.emission_mode!r}")
        self.background = torch.as_tensor(self.background, dtype=torch.float32).detach().clone().reshape(-1)
        if self.background.numel() == 0 or not bool(torch.isfinite(self.background).all()):
            raise _fail(where, "background", f"must be (C,) finite numbers, got {self.background.tolist()}")
        channels = self.background.shape[0]
        self.lights = tuple(self.lights)
        self.fit_albedo = bool(self.fit_albedo)
        if self.model != "single_scattering":
            extra = [name for name, value in (("albedo", self.albedo), ("phase", self.phase)) if value is not None]
            extra += ["fit_albedo"] if self.fit_albedo else []
            extra += ["lights"] if self.lights else []
            if extra:
                raise _fail(where, extra[0], f"only applies to model single_scattering, not {self.model}")
            return
        if self.phase is None:
            self.phase = Isotropic()
        if not isinstance(self.phase, PhaseFunction):
            raise _fail(where, "phase", f"must be a torchvol PhaseFunction, got {type(self.phase).__name__}")
        if not self.lights:
            raise _fail(where, "lights", "model single_scattering needs at least one light")
        for index, light in enumerate(self.lights):
            if not isinstance(light, Light):
                raise _fail(where, f"lights[{index}]", f"must be a torchvol Light, got {type(light).__name__}")
            if light.channels not in (1, channels):
                raise _fail(where, f"lights[{index}]", f"has {light.channels} channels, not 1 or C = {channels}")
        if self.albedo is None:
            if not self.fit_albedo:
                raise _fail(where, "albedo", "model single_scattering needs a known albedo, or fit_albedo=True")
        else:
            albedo = torch.as_tensor(self.albedo, dtype=torch.float32).detach().clone().reshape(-1)
            if albedo.shape[0] not in (1, channels) or not bool(((albedo >= 0) & (albedo <= 1)).all()):
                raise _fail(where, "albedo", f"must be 1 or C = {channels} numbers in [0, 1], got {albedo.tolist()}")
            self.albedo = albedo.expand(channels).clone()

    @property
    def channels(self) -> int:
        """C, the images' channel count."""
        return self.background.shape[0]

    def to_json(self) -> dict:
        """The "torchvol" object; ``physics_from_json(p.to_json(), p.channels)`` gives ``p`` back."""
        obj: Dict[str, Any] = {
            "bounds": [_pretty_list(self.bounds[0]), _pretty_list(self.bounds[1])],
            "model": self.model,
            "emission_mode": self.emission_mode,
            "background": _pretty_list(self.background),
        }
        if self.model != "single_scattering":
            return obj
        if self.albedo is not None:
            obj["albedo"] = _pretty_list(self.albedo)
        obj["fit_albedo"] = self.fit_albedo
        if isinstance(self.phase, HenyeyGreenstein):
            obj["phase"] = {"type": "henyey_greenstein", "g": _pretty(float(torch.as_tensor(self.phase.g)))}
        elif isinstance(self.phase, Rayleigh):
            obj["phase"] = {"type": "rayleigh"}
        elif isinstance(self.phase, Isotropic):
            obj["phase"] = {"type": "isotropic"}
        else:
            raise ValueError(f"Physics.to_json: cannot write a phase function of type {type(self.phase).__name__}")
        lights = []
        for light in self.lights:
            if isinstance(light, DirectionalLight):
                power = _pretty_list(light.irradiance)
                lights.append({"type": "directional", "direction": _pretty_list(light.direction),
                               "irradiance": power[0] if len(power) == 1 else power})
            elif isinstance(light, PointLight):
                power = _pretty_list(light.intensity)
                lights.append({"type": "point", "position": _pretty_list(light.position),
                               "intensity": power[0] if len(power) == 1 else power})
            else:
                raise ValueError(f"Physics.to_json: cannot write a light of type {type(light).__name__}")
        obj["lights"] = lights
        return obj


def _check_keys(obj: dict, allowed: Sequence[str], where: Any, name: str) -> None:
    for key in obj:
        if key not in allowed:
            raise _fail(where, f"{name}.{key}", f"unknown key; known keys: {', '.join(allowed)}")


def _phase_from_json(value: Any, where: Any) -> PhaseFunction:
    if isinstance(value, str):
        value = {"type": value}
    if not isinstance(value, dict):
        raise _fail(where, "torchvol.phase", f'must be an object {{"type": ..., "g": ...}}, got {value!r}')
    _check_keys(value, ("type", "g"), where, "torchvol.phase")
    kind = value.get("type")
    if kind not in PHASES:
        raise _fail(where, "torchvol.phase.type", f"unknown phase type {kind!r}; known: {', '.join(PHASES)}")
    if kind != "henyey_greenstein":
        if "g" in value:
            raise _fail(where, "torchvol.phase.g", f"only applies to henyey_greenstein, not {kind}")
        return Isotropic() if kind == "isotropic" else Rayleigh()
    if "g" not in value:
        raise _fail(where, "torchvol.phase.g", "henyey_greenstein needs g, a number in (-1, 1)")
    g = _number(value["g"], where, "torchvol.phase.g")
    if not -1.0 < g < 1.0:
        raise _fail(where, "torchvol.phase.g", f"must satisfy |g| < 1, got {g}")
    return HenyeyGreenstein(g)


def _light_from_json(value: Any, index: int, channels: int, where: Any) -> Light:
    name = f"torchvol.lights[{index}]"
    if not isinstance(value, dict):
        raise _fail(where, name, f'must be an object {{"type": "directional" | "point", ...}}, got {value!r}')
    kind = value.get("type")
    if kind not in LIGHTS:
        raise _fail(where, f"{name}.type", f"unknown light type {kind!r}; known: {', '.join(LIGHTS)}")
    vector_key, power_key = ("direction", "irradiance") if kind == "directional" else ("position", "intensity")
    _check_keys(value, ("type", vector_key, power_key), where, name)
    if vector_key not in value:
        raise _fail(where, f"{name}.{vector_key}", f"a {kind} light needs a {vector_key} [x, y, z]")
    vector = _array(value[vector_key], where, f"{name}.{vector_key}", "a list of 3 numbers")
    if vector.shape != (3,):
        raise _fail(where, f"{name}.{vector_key}", f"must be a list of 3 numbers, got {value[vector_key]!r}")
    if kind == "directional" and not np.linalg.norm(vector) > 0:
        raise _fail(where, f"{name}.direction", "must be a non-zero vector (where the light travels), got [0, 0, 0]")
    power = _array(value.get(power_key, 1.0), where, f"{name}.{power_key}", "a number or a list of numbers")
    power = power.reshape(1) if power.ndim == 0 else power
    if power.ndim != 1 or power.shape[0] not in (1, channels):
        raise _fail(where, f"{name}.{power_key}",
                    f"must be a number or 1 or C = {channels} numbers, got {value[power_key]!r}")
    if (power < 0).any():
        raise _fail(where, f"{name}.{power_key}", f"must be >= 0, got {value[power_key]!r}")
    vector_t = torch.tensor(vector, dtype=torch.float32)
    power_t = torch.tensor(power, dtype=torch.float32)
    return DirectionalLight(vector_t, power_t) if kind == "directional" else PointLight(vector_t, power_t)


def physics_from_json(obj: Optional[dict], channels: int, where: str = "physics") -> Physics:
    """The :class:`Physics` of a "torchvol" object (None: all defaults; see the module docstring).

    Args:
        obj: the "torchvol" object (``{"torchvol": {...}}`` is unwrapped), or None.
        channels: C, the images' channel count (background and albedo broadcast to it).
        where: names the file in error messages.

    Raises:
        DatasetError: naming ``where`` and the field: unknown keys, model, emission_mode, phase or
            light type; non-finite numbers; bounds with min >= max; background, albedo or light
            power with neither 1 nor C channels; a zero light direction; single_scattering with
            no light, or no albedo and no ``fit_albedo``.
    """
    if isinstance(channels, bool) or not isinstance(channels, int) or channels < 1:
        raise ValueError(f"physics_from_json: channels must be an int >= 1, got {channels!r}")
    obj = {} if obj is None else obj
    if not isinstance(obj, dict):
        raise _fail(where, "torchvol", f"must be a JSON object, got {type(obj).__name__}")
    if set(obj) == {"torchvol"}:
        obj = obj["torchvol"]
        if not isinstance(obj, dict):
            raise _fail(where, "torchvol", f"must be a JSON object, got {type(obj).__name__}")
    _check_keys(obj, _PHYSICS_KEYS, where, "torchvol")

    bounds = _array(obj.get("bounds", DEFAULT_BOUNDS), where, "torchvol.bounds",
                    "[[xmin, ymin, zmin], [xmax, ymax, zmax]]")
    if bounds.shape != (2, 3):
        raise _fail(where, "torchvol.bounds",
                    f"must be [[xmin, ymin, zmin], [xmax, ymax, zmax]], got {obj['bounds']!r}")
    if not (bounds[0] < bounds[1]).all():
        raise _fail(where, "torchvol.bounds", f"must have min < max on every axis, got {obj['bounds']!r}")

    model = obj.get("model", "emission")
    if model not in MODELS:
        raise _fail(where, "torchvol.model", f"unknown model {model!r}; known: {', '.join(MODELS)}")
    emission_mode = obj.get("emission_mode", "source")
    if emission_mode not in EMISSION_MODES:
        raise _fail(where, "torchvol.emission_mode",
                    f"unknown emission_mode {emission_mode!r}; known: {', '.join(EMISSION_MODES)}")
    background = _channels_value(obj.get("background", 1.0 if model == "absorption" else 0.0), channels,
                                 where, "torchvol.background")
    if (background < 0).any():
        raise _fail(where, "torchvol.background", f"must be >= 0, got {obj['background']!r}")

    fit_albedo = obj.get("fit_albedo", False)
    if not isinstance(fit_albedo, bool):
        raise _fail(where, "torchvol.fit_albedo", f"must be true or false, got {fit_albedo!r}")
    if model != "single_scattering":
        for key in ("albedo", "phase", "lights") + (("fit_albedo",) if fit_albedo else ()):
            if key in obj:
                raise _fail(where, f"torchvol.{key}", f"only applies to model single_scattering, not {model}")
        return Physics(torch.tensor(bounds, dtype=torch.float32), model, torch.tensor(background, dtype=torch.float32),
                       emission_mode=emission_mode)

    albedo = None
    if "albedo" in obj:
        albedo = _channels_value(obj["albedo"], channels, where, "torchvol.albedo")
        if ((albedo < 0) | (albedo > 1)).any():
            raise _fail(where, "torchvol.albedo", f"must be in [0, 1], got {obj['albedo']!r}")
        albedo = torch.tensor(albedo, dtype=torch.float32)
    elif not fit_albedo:
        raise _fail(where, "torchvol.albedo",
                    'model single_scattering needs the known albedo (a number or C numbers in [0, 1]), '
                    'or "fit_albedo": true to fit it')
    phase = _phase_from_json(obj.get("phase", {"type": "isotropic"}), where)
    lights_json = obj.get("lights", [])
    if not isinstance(lights_json, list):
        raise _fail(where, "torchvol.lights", f"must be a list of light objects, got {lights_json!r}")
    if not lights_json:
        raise _fail(where, "torchvol.lights",
                    'model single_scattering needs at least one light: {"type": "directional", "direction": [...], '
                    '"irradiance": ...} or {"type": "point", "position": [...], "intensity": ...}')
    lights = tuple(_light_from_json(light, i, channels, where) for i, light in enumerate(lights_json))
    return Physics(torch.tensor(bounds, dtype=torch.float32), model, torch.tensor(background, dtype=torch.float32),
                   albedo=albedo, fit_albedo=fit_albedo, phase=phase, lights=lights, emission_mode=emission_mode)


# --------------------------------------------------------------------------- views and datasets


@dataclass(eq=False)
class Views:
    """One split: rays and the pixels they see.

    Attributes:
        rays: :class:`torchvol.Rays` of shape `(V, H, W)` for camera views, `(N,)` for .npz rays.
        pixels: `(V, H, W, C)` / `(N, C)` float32 linear radiance, composited over the background.
        K: `(V, 3, 3)` float32 OpenCV intrinsics, or None (.npz).
        cam_to_world: `(V, 4, 4)` float32 OpenCV camera-to-world, or None (.npz).
        names: the V image paths, or ``["npz:train"]`` / ``["npz:test"]``.
    """

    rays: Rays
    pixels: Tensor
    K: Optional[Tensor]
    cam_to_world: Optional[Tensor]
    names: List[str] = field(default_factory=list)


@dataclass(eq=False)
class Dataset:
    """A loaded dataset.

    Attributes:
        train: the training views.
        heldout: the test split, else the val split, else None.
        heldout_split: ``"test"``, ``"val"`` or ``"none"``.
        physics: from transforms_train.json's "torchvol" object (or the .npz's sidecar).
        channels: C.
        source: the path given to :func:`load_dataset`.
    """

    train: Views
    heldout: Optional[Views]
    heldout_split: str
    physics: Physics
    channels: int
    source: str


def opengl_to_opencv(cam_to_world: Tensor) -> Tensor:
    """OpenGL / Blender camera-to-world (x right, y up, looking down −z) -> OpenCV (x right, y down,
    z forward), and back (it is its own inverse): ``cam_to_world @ diag(1, -1, -1, 1)``.

    Args:
        cam_to_world: `(..., 4, 4)` (or `(..., 3, 4)`) camera-to-world transforms.

    Returns:
        The same shape: the camera's y and z axes (columns 1 and 2) negated, its position kept.

    Example:
        >>> opengl_to_opencv(torch.eye(4)).diagonal()
        tensor([ 1., -1., -1.,  1.])
    """
    if not isinstance(cam_to_world, Tensor):
        raise TypeError(f"cam_to_world must be a torch.Tensor, got {type(cam_to_world).__name__}")
    if cam_to_world.dim() < 2 or cam_to_world.shape[-1] != 4 or cam_to_world.shape[-2] not in (3, 4):
        raise ValueError(f"cam_to_world must have shape (..., 4, 4) or (..., 3, 4), got {tuple(cam_to_world.shape)}")
    flip = torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=cam_to_world.dtype, device=cam_to_world.device)
    return cam_to_world * flip


def _rigid_error(matrix: np.ndarray) -> Optional[str]:
    """Why a float64 (4, 4) is not a rigid transform, or None."""
    if np.abs(matrix[3] - [0.0, 0.0, 0.0, 1.0]).max() > _LAST_ROW_TOL:
        return f"last row must be [0, 0, 0, 1], got {matrix[3].tolist()}"
    rotation = matrix[:3, :3]
    deviation = np.abs(rotation.T @ rotation - np.eye(3)).max()
    if deviation > _ORTHONORMAL_TOL:
        return (f"rotation part must be orthonormal (no scale or shear), but |R^T R - I| reaches {deviation:.3g} "
                f"(tolerance {_ORTHONORMAL_TOL:g})")
    det = np.linalg.det(rotation)
    if det < 0:
        return f"rotation part must have det +1, got {det:.6g} (a reflection)"
    return None


def _matrix(value: Any, where: Any, name: str) -> np.ndarray:
    matrix = _array(value, where, name, "a 4×4 list of numbers")
    if matrix.shape != (4, 4):
        raise _fail(where, name, f"must be 4×4, got shape {matrix.shape}")
    problem = _rigid_error(matrix)
    if problem:
        raise _fail(where, name, f"not a rigid camera-to-world: {problem}")
    return matrix


# --------------------------------------------------------------------------- transforms files


def _read_json(path: Path) -> Any:
    try:
        with open(path, "r", encoding="utf-8") as handle:
            return json.load(handle)
    except json.JSONDecodeError as error:
        raise _fail(path, None, f"not valid JSON: {error}") from error
    except UnicodeDecodeError as error:
        raise _fail(path, None, f"not a UTF-8 text file: {error}") from error


@dataclass
class _Frame:
    index: int
    file_path: str
    cam_to_world_gl: np.ndarray  # (4, 4) float64
    keys: Dict[str, Tuple[float, str]]  # intrinsic key -> (value, field name for errors)
    focal_from: str  # "fl_x" or "camera_angle_x"


@dataclass
class _Transforms:
    path: Path
    frames: List[_Frame]
    srgb: bool
    physics: Optional[dict]


def _parse_transforms(path: Path) -> _Transforms:
    """Everything of a transforms file that does not need the images, checked."""
    data = _read_json(path)
    if not isinstance(data, dict):
        raise _fail(path, None, f"must hold a JSON object, got {type(data).__name__}")
    srgb = data.get("srgb", False)
    if not isinstance(srgb, bool):
        raise _fail(path, "srgb", f"must be true or false, got {srgb!r}")
    physics = data.get("torchvol")
    if physics is not None and not isinstance(physics, dict):
        raise _fail(path, "torchvol", f"must be a JSON object, got {physics!r}")
    frames_json = data.get("frames")
    if not isinstance(frames_json, list) or not frames_json:
        raise _fail(path, "frames", f"must be a non-empty list of frames, got {frames_json!r}")

    def level_keys(obj: dict, prefix: str) -> Dict[str, Tuple[float, str]]:
        keys = {}
        for key in _INTRINSIC_KEYS:
            if key in obj and obj[key] is not None:
                keys[key] = (_number(obj[key], path, prefix + key), prefix + key)
        for key in _DISTORTION_KEYS:
            if key in obj and _number(obj[key], path, prefix + key) != 0.0:
                raise _fail(path, prefix + key, f"lens distortion is not supported (got {obj[key]!r}); undistort "
                            "the images first")
        for key in ("camera_angle_x", "camera_angle_y"):
            if key in keys and not 0.0 < keys[key][0] < math.pi:
                raise _fail(path, keys[key][1], f"must be in (0, π) radians, got {keys[key][0]}")
        for key in ("fl_x", "fl_y", "w", "h"):
            if key in keys and not keys[key][0] > 0:
                raise _fail(path, keys[key][1], f"must be > 0, got {keys[key][0]}")
        for key in ("w", "h"):
            if key in keys and keys[key][0] != int(keys[key][0]):
                raise _fail(path, keys[key][1], f"must be a whole number of pixels, got {keys[key][0]}")
        return keys

    top = level_keys(data, "")
    frames = []
    for index, frame in enumerate(frames_json):
        name = f"frames[{index}]"
        if not isinstance(frame, dict):
            raise _fail(path, name, f"must be an object with file_path and transform_matrix, got {frame!r}")
        file_path = frame.get("file_path")
        if not isinstance(file_path, str) or not file_path:
            raise _fail(path, f"{name}.file_path", f"must be a non-empty string, got {file_path!r}")
        if "transform_matrix" not in frame:
            raise _fail(path, f"{name}.transform_matrix", "missing")
        matrix = _matrix(frame["transform_matrix"], path, f"{name}.transform_matrix")
        own = level_keys(frame, f"{name}.")
        keys = {**top, **own}
        # A frame's keys beat the top level's; within one level fl_x beats camera_angle_x.
        if "fl_x" in own:
            focal_from = "fl_x"
        elif "camera_angle_x" in own:
            focal_from = "camera_angle_x"
        elif "fl_x" in top:
            focal_from = "fl_x"
        elif "camera_angle_x" in top:
            focal_from = "camera_angle_x"
        else:
            raise _fail(path, "camera_angle_x", f"no intrinsics for {name}: give camera_angle_x (radians) or fl_x "
                        "(pixels), at the top level or in the frame")
        frames.append(_Frame(index, file_path, matrix, keys, focal_from))
    return _Transforms(path, frames, srgb, physics)


def _frame_size(frame: _Frame) -> Optional[Tuple[int, int]]:
    """(h, w) the file gives for a frame, or None."""
    if "w" in frame.keys and "h" in frame.keys:
        return int(frame.keys["h"][0]), int(frame.keys["w"][0])
    return None


def _frame_K(frame: _Frame, height: int, width: int) -> np.ndarray:
    """(3, 3) float64 intrinsics of a frame for an image of height × width pixels.

    Pixel quantities are those of the file's own size (w, h) where it gives one, scaled to
    (width, height) where that differs.
    """
    keys = frame.keys
    ref_w = keys["w"][0] if "w" in keys else float(width)
    ref_h = keys["h"][0] if "h" in keys else float(height)
    if frame.focal_from == "fl_x":
        fx = keys["fl_x"][0]
        fy = keys["fl_y"][0] if "fl_y" in keys else fx
    else:
        fx = 0.5 * ref_w / math.tan(0.5 * keys["camera_angle_x"][0])
        if "camera_angle_y" in keys:
            fy = 0.5 * ref_h / math.tan(0.5 * keys["camera_angle_y"][0])
        else:
            fy = fx
    cx = keys["cx"][0] if "cx" in keys else 0.5 * ref_w
    cy = keys["cy"][0] if "cy" in keys else 0.5 * ref_h
    sx, sy = width / ref_w, height / ref_h
    return np.array([[fx * sx, 0.0, cx * sx], [0.0, fy * sy, cy * sy], [0.0, 0.0, 1.0]])


def _resolve_image(json_path: Path, frame: _Frame) -> Path:
    base = json_path.parent / frame.file_path
    if base.suffix.lower() in _KNOWN_EXTENSIONS:
        candidates = [base]
    else:
        candidates = [base.with_name(base.name + ext) for ext in IMAGE_EXTENSIONS]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise _fail(json_path, f"frames[{frame.index}].file_path",
                f"image {frame.file_path!r} not found; tried {', '.join(str(c) for c in candidates)}")


# --------------------------------------------------------------------------- images


def _imageio_read(path: Path) -> np.ndarray:
    try:
        import imageio.v2 as imageio
    except ImportError as error:
        raise _fail(path, None, "reading this image needs imageio: `pip install imageio`") from error
    with warnings.catch_warnings():  # imageio warns about its legacy plugins while it looks for one
        warnings.simplefilter("ignore", DeprecationWarning)
        return np.asarray(imageio.imread(path))


def _read_raw_image(path: Path) -> np.ndarray:
    """An image file -> `(H, W, C)` float32 with C in 1..4 (alpha last), values as stored / scaled."""
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            array = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as error:
            raise _fail(path, None, f"not a readable .npy array: {error}") from error
        if not np.issubdtype(array.dtype, np.floating):
            raise _fail(path, None, f".npy images must be floating point (linear values), got dtype {array.dtype}")
        array = array.astype(np.float32)
    elif suffix == ".exr":
        try:
            array = _imageio_read(path)
        except DatasetError:
            raise
        except Exception as error:
            first_line = str(error).splitlines()[0] if str(error) else ""
            raise _fail(path, None,
                        f"cannot read this .exr ({type(error).__name__}: {first_line}); {_EXR_HINT}") from error
        array = array.astype(np.float32)
    else:
        head = path.read_bytes()[:33] if suffix == ".png" else b""
        array = None
        if suffix == ".png":
            try:
                _, _, depth, ctype, _ = png_header(head)
                if depth == 16 and ctype in (2, 4, 6):
                    array = decode_png(path)
            except PNGError as error:
                raise _fail(path, None, str(error)) from error
        if array is None:
            try:
                array = _imageio_read(path)
            except DatasetError:
                raise
            except Exception as error:
                raise _fail(path, None, f"cannot read this image: {type(error).__name__}: {error}") from error
        if array.dtype == np.uint8:
            array = array.astype(np.float32) / 255.0
        elif array.dtype == np.uint16:
            array = array.astype(np.float32) / 65535.0
        elif array.dtype == np.bool_:
            array = array.astype(np.float32)
        else:
            raise _fail(path, None, f"unsupported pixel type {array.dtype} (use 8- or 16-bit PNG or float .npy)")
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim != 3 or not 1 <= array.shape[2] <= 4:
        raise _fail(path, None, f"image must be (H, W) or (H, W, C) with C in 1..4 (grey, grey+alpha, RGB, RGBA), "
                    f"got shape {tuple(array.shape)}")
    if not np.isfinite(array).all():
        raise _fail(path, None, f"{int((~np.isfinite(array)).sum())} pixel values are NaN or infinite")
    return array


def _image_size(path: Path) -> Tuple[int, int]:
    """(H, W) of an image file, from its header where it can."""
    suffix = path.suffix.lower()
    if suffix == ".png":
        with open(path, "rb") as handle:
            try:
                width, height, _, _, _ = png_header(handle.read(33))
            except PNGError as error:
                raise _fail(path, None, str(error)) from error
        return height, width
    if suffix == ".npy":
        try:
            shape = np.load(path, mmap_mode="r", allow_pickle=False).shape
        except (ValueError, OSError) as error:
            raise _fail(path, None, f"not a readable .npy array: {error}") from error
        if len(shape) not in (2, 3):
            raise _fail(path, None, f"image must be (H, W) or (H, W, C), got shape {shape}")
        return shape[0], shape[1]
    array = _read_raw_image(path)
    return array.shape[0], array.shape[1]


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.04045, c / 12.92, ((np.maximum(c, 0.04045) + 0.055) / 1.055) ** 2.4).astype(np.float32)


def _colour_channels(raw_channels: int) -> int:
    return {1: 1, 2: 1, 3: 3, 4: 3}[raw_channels]


def _finish_pixels(raw: np.ndarray, srgb: bool, background: np.ndarray, path: Path) -> np.ndarray:
    """`(H, W, C_raw)` -> `(H, W, C)`: sRGB decode of colour, then straight alpha over the background."""
    has_alpha = raw.shape[2] in (2, 4)
    colour = raw[..., :-1] if has_alpha else raw
    if srgb:
        colour = _srgb_to_linear(colour)
    if not has_alpha:
        return colour
    alpha = raw[..., -1:]
    if alpha.min() < 0 or alpha.max() > 1:
        raise _fail(path, None, f"alpha must be in [0, 1], got values in [{alpha.min():.4g}, {alpha.max():.4g}]")
    return (colour * alpha + background.astype(np.float32) * (1.0 - alpha)).astype(np.float32)


def _load_split(transforms: _Transforms, channels: Optional[int], physics: Optional[Physics],
                physics_where: Optional[Path]) -> Tuple[Views, Physics]:
    """Read a split's images (the first one tells C when ``channels`` is None) and build its views.

    ``physics`` None: it is made from ``transforms.physics`` once C is known.
    """
    path = transforms.path
    frames = transforms.frames
    size: Optional[Tuple[int, int]] = None
    pixels: Optional[Tensor] = None
    Ks, names = [], []
    for frame in frames:
        image_path = _resolve_image(path, frame)
        raw = _read_raw_image(image_path)
        height, width = raw.shape[:2]
        for key, got, want in (("w", width, frame.keys.get("w")), ("h", height, frame.keys.get("h"))):
            if want is not None and got != int(want[0]):
                raise _fail(path, want[1], f"says {int(want[0])} pixels but image {image_path} is "
                            f"{width}×{height} (w×h)")
        frame_channels = _colour_channels(raw.shape[2])
        if pixels is None:
            size = (height, width)
            if channels is None:
                channels = frame_channels
            if physics is None:
                physics = physics_from_json(transforms.physics, channels, str(physics_where or path))
            pixels = torch.empty((len(frames), height, width, channels), dtype=torch.float32)
        if (height, width) != size:
            raise _fail(path, f"frames[{frame.index}].file_path",
                        f"image {image_path} is {width}×{height} (w×h) but {names[0] if names else 'the first'} is "
                        f"{size[1]}×{size[0]}: all frames of a split must have one size")
        if frame_channels != channels:
            raise _fail(path, f"frames[{frame.index}].file_path",
                        f"image {image_path} has {frame_channels} colour channel(s) but the dataset has C = {channels} "
                        f"(from {names[0] if names else 'the train split'}): all frames must have the same "
                        "channel count")
        pixels[frame.index] = torch.from_numpy(_finish_pixels(raw, transforms.srgb, physics.background.numpy(),
                                                              image_path))
        Ks.append(_frame_K(frame, height, width))
        names.append(str(image_path))
    K = torch.tensor(np.stack(Ks), dtype=torch.float32)
    cam_to_world = opengl_to_opencv(torch.tensor(np.stack([f.cam_to_world_gl for f in frames]), dtype=torch.float32))
    rays = rays_from_pinhole(K, cam_to_world, size[0], size[1])
    return Views(rays, pixels, K, cam_to_world, names), physics


# --------------------------------------------------------------------------- .npz


def _npz_views(arrays: Dict[str, np.ndarray], prefix: str, channels: Optional[int], path: Path) -> Views:
    names = [prefix + key for key in ("origins", "directions", "pixels")]
    tensors = []
    for name in names:
        array = arrays[name]
        if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
            raise _fail(path, name, f"must be a numeric array, got dtype {array.dtype}")
        tensors.append(array.astype(np.float32))
    origins, directions, pixels = tensors
    n = origins.shape[0] if origins.ndim == 2 else -1
    if origins.ndim != 2 or origins.shape[1] != 3 or n < 1:
        raise _fail(path, names[0], f"must have shape (N, 3) with N >= 1, got {origins.shape}")
    if directions.shape != (n, 3):
        raise _fail(path, names[1], f"must have shape ({n}, 3) like {names[0]}, got {directions.shape}")
    if pixels.ndim != 2 or pixels.shape[0] != n or pixels.shape[1] < 1:
        raise _fail(path, names[2], f"must have shape ({n}, C) like {names[0]}, got {pixels.shape}")
    if channels is not None and pixels.shape[1] != channels:
        raise _fail(path, names[2], f"has C = {pixels.shape[1]} channels but pixels has {channels}")
    for name, array in zip(names, tensors):
        if not np.isfinite(array).all():
            raise _fail(path, name, f"{int((~np.isfinite(array)).sum())} entries are NaN or infinite")
    zero = np.linalg.norm(directions, axis=1) == 0
    if zero.any():
        raise _fail(path, names[1],
                    f"{int(zero.sum())} directions are zero vectors (first at row {int(np.argmax(zero))})")
    rays = Rays(torch.from_numpy(origins), torch.from_numpy(directions))
    return Views(rays, torch.from_numpy(pixels), None, None, [f"npz:{prefix.rstrip('_') or 'train'}"])


def _load_npz(path: Path, source: str) -> Dataset:
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in npz.files}
    except (ValueError, OSError, EOFError, zlib.error, zipfile.BadZipFile) as error:
        raise _fail(path, None, f"not a readable .npz: {error}") from error
    for key in ("origins", "directions", "pixels"):
        if key not in arrays:
            raise _fail(path, key, f"missing array; an .npz dataset holds origins (N, 3), directions (N, 3) and "
                        f"pixels (N, C), got arrays {sorted(arrays)}")
    train = _npz_views(arrays, "", None, path)
    channels = train.pixels.shape[1]
    test_keys = [key for key in ("test_origins", "test_directions", "test_pixels") if key in arrays]
    heldout = None
    if test_keys:
        if len(test_keys) != 3:
            missing = sorted({"test_origins", "test_directions", "test_pixels"} - set(test_keys))
            raise _fail(path, missing[0], f"missing array: a test split needs test_origins, test_directions and "
                        f"test_pixels, got {test_keys}")
        heldout = _npz_views(arrays, "test_", channels, path)
    sidecar = path.with_suffix(".json")
    obj = _read_json(sidecar) if sidecar.is_file() else None
    physics = physics_from_json(obj, channels, str(sidecar))
    return Dataset(train, heldout, "test" if heldout is not None else "none", physics, channels, source)


# --------------------------------------------------------------------------- public loaders


def load_dataset(path: Union[str, os.PathLike]) -> Dataset:
    """Load a dataset (the format is in this module's docstring).

    Args:
        path: a NeRF-synthetic folder (holding transforms_train.json; a path to that file works
            too) or an .npz of rays.

    Returns:
        A :class:`Dataset`: train views `(V, H, W)` with pixels `(V, H, W, C)` (or `(N,)` rays with
        `(N, C)` for an .npz), the held-out split (test, else val, else None), the physics and C.

    Raises:
        DatasetError: naming the file and the field, for anything missing or malformed.
    """
    source = os.fspath(path)
    root = Path(source)
    if root.suffix.lower() == ".npz":
        if not root.is_file():
            raise _fail(root, None, "no such .npz file")
        return _load_npz(root, source)
    if root.is_file() and root.name.startswith("transforms_") and root.suffix == ".json":
        root = root.parent
    if not root.is_dir():
        raise _fail(root, None, "no such dataset: give a folder holding transforms_train.json, or an .npz of rays")
    train_json = root / "transforms_train.json"
    if not train_json.is_file():
        present = sorted(p.name for p in root.glob("transforms*.json"))
        raise _fail(train_json, None, "missing: a dataset folder needs transforms_train.json"
                    + (f" (found {', '.join(present)})" if present else ""))
    train_transforms = _parse_transforms(train_json)
    heldout_split = "none"
    heldout_transforms = None
    for split in ("test", "val"):
        candidate = root / f"transforms_{split}.json"
        if candidate.is_file():
            heldout_transforms, heldout_split = _parse_transforms(candidate), split
            break
    train, physics = _load_split(train_transforms, None, None, train_json)
    heldout = None
    if heldout_transforms is not None:
        heldout, _ = _load_split(heldout_transforms, physics.channels, physics, train_json)
    return Dataset(train, heldout, heldout_split, physics, physics.channels, source)


def load_cameras(
    transforms_json: Union[str, os.PathLike], height: Optional[int] = None, width: Optional[int] = None
) -> Tuple[Tensor, Tensor, int, int]:
    """The cameras of a transforms file, for rendering.

    Images are not read where the file gives ``w`` and ``h`` (or ``height`` and ``width`` are
    given); otherwise the first frame's image size is read from its header.

    Args:
        transforms_json: a transforms_*.json (format in this module's docstring).
        height, width: the image size to render at (both or neither). Where the file gives
            ``w``/``h`` of another size, its pixel intrinsics are scaled to this one.

    Returns:
        ``(K (V, 3, 3), cam_to_world (V, 4, 4) OpenCV, H, W)``, float32, for
        :func:`torchvol.rays_from_pinhole`.

    Raises:
        DatasetError: naming the file and the field.
    """
    path = Path(os.fspath(transforms_json))
    if (height is None) != (width is None):
        raise ValueError(f"load_cameras: give both height and width or neither, got height={height}, width={width}")
    for name, value in (("height", height), ("width", width)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise ValueError(f"load_cameras: {name} must be an int >= 1, got {value!r}")
    if not path.is_file():
        raise _fail(path, None, "no such transforms file")
    transforms = _parse_transforms(path)
    Ks = []
    size = None if height is None else (height, width)
    first_name = None
    for frame in transforms.frames:
        if height is not None:
            frame_size = (height, width)
        else:
            frame_size = _frame_size(frame)
            if frame_size is None:
                try:
                    frame_size = _image_size(_resolve_image(path, frame))
                except DatasetError as error:
                    raise _fail(path, "w", f"gives no image size (w, h) and the image cannot be read ({error}); "
                                "pass height and width") from error
            if size is None:
                size, first_name = frame_size, f"frames[{frame.index}]"
            elif frame_size != size:
                raise _fail(path, f"frames[{frame.index}]", f"image size {frame_size[1]}×{frame_size[0]} (w×h) "
                            f"differs from {first_name}'s {size[1]}×{size[0]}: give height and width")
        Ks.append(_frame_K(frame, *frame_size))
    K = torch.tensor(np.stack(Ks), dtype=torch.float32)
    cam_to_world = opengl_to_opencv(torch.tensor(np.stack([f.cam_to_world_gl for f in transforms.frames]),
                                                 dtype=torch.float32))
    return K, cam_to_world, size[0], size[1]


# --------------------------------------------------------------------------- writer


def _dumps(value: Any, indent: str = "") -> str:
    """JSON with objects indented and lists of numbers (matrix rows, vectors) on one line."""
    inner = indent + "  "
    if isinstance(value, dict):
        if not value:
            return "{}"
        items = [f"{inner}{json.dumps(key)}: {_dumps(item, inner)}" for key, item in value.items()]
        return "{\n" + ",\n".join(items) + "\n" + indent + "}"
    if isinstance(value, list) and value and not all(_is_number(v) for v in value):
        if all(isinstance(v, list) and all(_is_number(x) for x in v) for v in value) and len(value) <= 2:
            return "[" + ", ".join(json.dumps(v) for v in value) + "]"  # bounds
        return "[\n" + ",\n".join(inner + _dumps(v, inner) for v in value) + "\n" + indent + "]"
    return json.dumps(value)


def _write_atomic(path: Path, data: bytes) -> None:
    with atomic_open(path) as handle:
        handle.write(data)


def _intrinsics_json(K: np.ndarray, height: int, width: int) -> Dict[str, float]:
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    tol = 1e-7
    centred = abs(cx - 0.5 * width) <= tol * width and abs(cy - 0.5 * height) <= tol * height
    if abs(fx - fy) <= tol * abs(fx) and centred:
        return {"camera_angle_x": 2.0 * math.atan(0.5 * width / fx), "w": width, "h": height}
    return {"fl_x": _pretty(fx), "fl_y": _pretty(fy), "cx": _pretty(cx), "cy": _pretty(cy), "w": width, "h": height}


def write_dataset(
    folder: Union[str, os.PathLike],
    splits: Dict[str, Tuple[Tensor, Tensor, Tensor]],
    physics: Physics,
    bit_depth: int = 16,
) -> None:
    """Write a NeRF-synthetic folder that :func:`load_dataset` reads back.

    Writes ``<split>/r_<i>.png`` (``bit_depth`` 16 or 8; grey images as 1-channel PNGs) and
    ``transforms_<split>.json``: ``camera_angle_x`` (with ``w``, ``h``) where fx == fy and
    (cx, cy) is the image centre, else ``fl_x``, ``fl_y``, ``cx``, ``cy``, ``w``, ``h`` (at the top
    level when all views share them, else per frame); OpenGL camera-to-world matrices; and the
    "torchvol" object of ``physics`` in every file. Each file is written atomically (a
    temporary file, then ``os.replace``). Pixel values are clipped to [0, 1] before quantising
    (a warning says when any were outside).

    Args:
        folder: created if missing.
        splits: ``"train"`` (required), ``"val"``, ``"test"`` -> ``(K (V, 3, 3), cam_to_world
            (V, 4, 4) OpenCV, images (V, H, W, C) linear)``, C = ``physics.channels`` (1 or 3).
        physics: written as each file's "torchvol" object.
        bit_depth: 16 or 8.
    """
    if bit_depth not in (8, 16):
        raise ValueError(f"write_dataset: bit_depth must be 8 or 16, got {bit_depth!r}")
    if "train" not in splits:
        raise ValueError(f"write_dataset: splits must include 'train', got {sorted(splits)}")
    for name in splits:
        if name not in _SPLITS:
            raise ValueError(f"write_dataset: split names are train, val and test, got {name!r}")
    physics_json = physics.to_json()
    folder = Path(os.fspath(folder))
    folder.mkdir(parents=True, exist_ok=True)
    scale, dtype = (65535.0, np.uint16) if bit_depth == 16 else (255.0, np.uint8)
    clipped = 0
    for name, (K, cam_to_world, images) in splits.items():
        images = torch.as_tensor(images).detach().cpu()
        if images.dim() != 4 or images.shape[-1] not in (1, 3) or images.shape[0] < 1:
            raise ValueError(f"write_dataset: {name} images must have shape (V, H, W, C) with C 1 or 3, "
                             f"got {tuple(images.shape)}")
        views, height, width, channels = images.shape
        if channels != physics.channels:
            raise ValueError(f"write_dataset: {name} images have C = {channels} but physics.background has "
                             f"{physics.channels} channels")
        K = torch.as_tensor(K).detach().cpu().double()
        K = K.expand(views, 3, 3) if K.shape == (3, 3) else K
        cam_to_world = torch.as_tensor(cam_to_world).detach().cpu().double()
        cam_to_world = cam_to_world.expand(views, 4, 4) if cam_to_world.shape == (4, 4) else cam_to_world
        if K.shape != (views, 3, 3):
            raise ValueError(f"write_dataset: {name} K must have shape ({views}, 3, 3), got {tuple(K.shape)}")
        if cam_to_world.shape != (views, 4, 4):
            raise ValueError(f"write_dataset: {name} cam_to_world must have shape ({views}, 4, 4), "
                             f"got {tuple(cam_to_world.shape)}")
        values = images.numpy().astype(np.float64)
        if not np.isfinite(values).all() or not torch.isfinite(K).all() or not torch.isfinite(cam_to_world).all():
            raise ValueError(f"write_dataset: {name} images, K and cam_to_world must be finite")
        gl = opengl_to_opencv(cam_to_world).numpy()
        for view in range(views):
            problem = _rigid_error(gl[view])
            if problem:
                raise ValueError(f"write_dataset: {name} cam_to_world[{view}] is not rigid: {problem}")
        clipped += int(((values < 0) | (values > 1)).sum())
        quantised = np.round(np.clip(values, 0.0, 1.0) * scale).astype(dtype)
        (folder / name).mkdir(exist_ok=True)
        intrinsics = [_intrinsics_json(K[view].numpy(), height, width) for view in range(views)]
        shared = all(entry == intrinsics[0] for entry in intrinsics)
        frames = []
        for view in range(views):
            _write_atomic(folder / name / f"r_{view}.png", encode_png(quantised[view]))
            frame: Dict[str, Any] = {"file_path": f"./{name}/r_{view}",
                                     "transform_matrix": [[_pretty(v) for v in row] for row in gl[view].tolist()]}
            if not shared:
                frame.update(intrinsics[view])
            frames.append(frame)
        document: Dict[str, Any] = dict(intrinsics[0]) if shared else {}
        document["torchvol"] = physics_json
        document["frames"] = frames
        _write_atomic(folder / f"transforms_{name}.json", (_dumps(document) + "\n").encode("utf-8"))
    if clipped:
        warnings.warn(f"write_dataset: {clipped} pixel values outside [0, 1] were clipped in the {bit_depth}-bit PNGs",
                      stacklevel=2)
