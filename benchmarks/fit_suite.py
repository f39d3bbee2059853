"""The fit suite: datasets ``torchvol fit`` was not tuned on, generated reproducibly and cached.

Eleven NeRF-layout folders (``torchvol.fit.dataset``'s format) that differ in what a fit's defaults
could silently depend on: the model (absorption over white and grey backgrounds, RGB emission
in both emission modes, single scattering lit by directional and point lights, a fitted albedo),
the density scale (peaks 0.5 to 50 per unit length), the light's power (irradiance 1 to 60, a
point light of intensity 100), albedo 0.5 to 0.99, Henyey–Greenstein g from -0.3 to 0.8, 8 to
100 views of 64 to 256 px, 8- and 16-bit PNG, linear and sRGB, RGB and grey.

Where the images come from:

* **single scattering: Mitsuba 3** (``scalar_rgb``, ``volpath`` with ``max_depth=2``, exactly
  single scattering; ``tests/mitsuba_reference.py`` builds the scene), so the fit's own renderer
  never made its training data. Pixels are Mitsuba's box-filtered pixel integrals with its
  Monte Carlo noise (``spp`` per set below).
* **absorption and emission: torchvol** in float64, half a truth cell per step, 2×2 rays per
  pixel averaged (the pixel integral, as a camera records it, not the centre ray the fit
  renders).

The truth is a procedural field sampled on 128³ cells (``FIELDS``); cameras look at the box's
centre from points spread over a sphere (a Fibonacci spiral, elevations -50° to 70°), every
``test_every``-th on the spiral going to the test split. Nothing here is tuned to the fit: the
sets were fixed before the fit's defaults were judged on them.

Usage::

    python benchmarks/fit_suite.py                 # generate every set (cached; minutes the first time)
    python benchmarks/fit_suite.py --list          # what the sets are
    python benchmarks/fit_suite.py --sets ss_dir_torus abs_white_torus

The folders are written to ``benchmarks/.cache/fit_suite/<name>/`` (not committed); a set is
regenerated when its recipe (``SETS``) changes.
"""
import argparse
import hashlib
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT.parent / "tests"))

import torchvol as tv  # noqa: E402
from torchvol.fit.dataset import physics_from_json, write_dataset  # noqa: E402

CACHE = ROOT / ".cache" / "fit_suite"
BOUNDS = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
TRUTH_RESOLUTION = 128


# --------------------------------------------------------------------------- procedural fields


def _points(size: int) -> torch.Tensor:
    """Cell centres `(size, size, size, 3)` (x, y, z) of the box [-1, 1]³, density[k, j, i] order."""
    c = (torch.arange(size, dtype=torch.float64) + 0.5) / size * 2.0 - 1.0
    z, y, x = torch.meshgrid(c, c, c, indexing="ij")
    return torch.stack([x, y, z], dim=-1)


def _gaussian(points, centre, sigma):
    return torch.exp(-0.5 * (points - torch.tensor(centre, dtype=points.dtype)).square().sum(-1) / sigma**2)


def twisted_torus(points: torch.Tensor) -> torch.Tensor:
    """A torus of radius 0.55 whose tube thickens and thins as it winds, tilted, and two blobs; max 1."""
    tilt = math.radians(25.0)
    c, s = math.cos(tilt), math.sin(tilt)
    rot = torch.tensor([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=points.dtype)
    local = points @ rot
    angle = torch.atan2(local[..., 1], local[..., 0])
    ring = torch.sqrt((torch.linalg.vector_norm(local[..., :2], dim=-1) - 0.55).square() + local[..., 2].square())
    tube = 0.09 + 0.04 * torch.sin(3.0 * angle)
    d = torch.exp(-0.5 * (ring / tube).square()) * (0.7 + 0.3 * torch.cos(2.0 * angle))
    d = d + 0.9 * _gaussian(points, (0.15, -0.1, 0.2), 0.16) + 0.6 * _gaussian(points, (-0.3, 0.35, -0.3), 0.12)
    return d / d.max()


def lumpy_cloud(points: torch.Tensor, seed: int = 7) -> torch.Tensor:
    """Forty Gaussian lumps of random size inside a soft ball of radius 0.65; max 1."""
    g = torch.Generator().manual_seed(seed)
    d = torch.zeros(points.shape[:-1], dtype=points.dtype)
    for _ in range(40):
        direction = torch.randn(3, generator=g, dtype=torch.float64)
        centre = direction / direction.norm() * 0.55 * torch.rand(1, generator=g, dtype=torch.float64) ** (1 / 3)
        sigma = 0.06 + 0.14 * float(torch.rand(1, generator=g))
        weight = 0.4 + 0.6 * float(torch.rand(1, generator=g))
        d = d + weight * _gaussian(points, centre.tolist(), sigma)
    r = torch.linalg.vector_norm(points, dim=-1)
    d = d * torch.sigmoid((0.75 - r) / 0.05)
    return d / d.max()


def wavy_shell(points: torch.Tensor) -> torch.Tensor:
    """A spherical shell of radius 0.6 modulated by a product of sines; max 1."""
    r = torch.linalg.vector_norm(points, dim=-1)
    x, y, z = points.unbind(-1)
    d = torch.exp(-0.5 * ((r - 0.6) / 0.08).square()) * (0.6 + 0.4 * torch.sin(5 * x) * torch.sin(4 * y + 1) * torch.sin(3 * z + 2))
    return d / d.max()


FIELDS = {"twisted_torus": twisted_torus, "lumpy_cloud": lumpy_cloud, "wavy_shell": wavy_shell}


def emission_colours(points: torch.Tensor) -> torch.Tensor:
    """`(3, D, H, W)` colour in [0.1, 1] varying smoothly across the box (red to blue along x, green along z)."""
    x, y, z = points.unbind(-1)
    return torch.stack([0.55 + 0.45 * torch.tanh(2 * x), 0.55 + 0.45 * torch.sin(2 * z + y), 0.55 - 0.45 * torch.tanh(2 * x)])


# --------------------------------------------------------------------------- the sets


@dataclass(frozen=True)
class SuiteSet:
    """One dataset of the suite: its physics, field, cameras and encoding."""

    name: str
    model: str  #: absorption | emission | single_scattering
    field: str  #: a key of FIELDS
    peak: float  #: the density's maximum, per unit length
    views: int  #: training + test cameras
    pixels: int  #: image height and width
    bits: int = 16  #: PNG bit depth
    srgb: bool = False  #: PNG values are sRGB-encoded
    channels: int = 3  #: 3 RGB, 1 grey
    background: Tuple[float, ...] = (0.0,)
    emission_mode: str = "source"
    emission_scale: float = 0.0  #: emission = scale · colour · density / peak (source), or colour (color mode)
    albedo: Tuple[float, ...] = ()
    fit_albedo: bool = False
    g: float = 0.0
    lights: Tuple[Tuple, ...] = ()  #: ("directional", direction, irradiance) | ("point", position, intensity)
    spp: int = 256  #: Mitsuba samples per pixel (single scattering)
    test_every: int = 9  #: every n-th camera of the spiral is a test view
    seed: int = 0

    @property
    def key(self) -> str:
        """A hash of the recipe: the cached folder is regenerated when it changes."""
        return hashlib.sha1(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:12]

    def physics_json(self) -> dict:
        obj = {"bounds": [list(BOUNDS[0]), list(BOUNDS[1])], "model": self.model,
               "background": list(self.background)}
        if self.model == "emission":
            obj["emission_mode"] = self.emission_mode
        if self.model == "single_scattering":
            if self.fit_albedo:
                obj["fit_albedo"] = True
            else:
                obj["albedo"] = list(self.albedo)
            obj["phase"] = {"type": "isotropic"} if self.g == 0 else {"type": "henyey_greenstein", "g": self.g}
            obj["lights"] = [
                {"type": "directional", "direction": list(a), "irradiance": b} if kind == "directional"
                else {"type": "point", "position": list(a), "intensity": b}
                for kind, a, b in self.lights
            ]
        return obj

    def describe(self) -> str:
        parts = [self.model, self.field, f"peak {self.peak:g}", f"{self.views} views", f"{self.pixels} px",
                 f"{self.bits}-bit", "sRGB" if self.srgb else "linear", "RGB" if self.channels == 3 else "grey"]
        if self.model == "absorption":
            parts.append(f"background {self.background[0]:g}")
        if self.model == "emission":
            parts.append(f"emission {self.emission_mode}")
        if self.model == "single_scattering":
            parts.append("albedo fitted" if self.fit_albedo else f"albedo {self.albedo[0]:g}")
            parts.append(f"g {self.g:g}")
            parts += [f"{kind} {power:g}" for kind, _, power in self.lights]
        return ", ".join(parts)


SUN = (0.4, 0.25, -0.88)  # where a directional light travels (downwards, tilted)
SETS: Dict[str, SuiteSet] = {s.name: s for s in [
    SuiteSet("abs_white_torus", "absorption", "twisted_torus", 8.0, 36, 64, bits=8, background=(1.0,)),
    SuiteSet("abs_grey_cloud", "absorption", "lumpy_cloud", 50.0, 20, 96, bits=16, srgb=True, channels=1,
             background=(0.5,)),
    SuiteSet("abs_thin_shell", "absorption", "wavy_shell", 0.5, 8, 128, bits=16, background=(1.0, 0.85, 0.7)),
    SuiteSet("abs_torus_256", "absorption", "twisted_torus", 3.0, 10, 256, bits=8, srgb=True, background=(0.9,)),
    SuiteSet("emit_rgb_cloud", "emission", "lumpy_cloud", 4.0, 24, 64, bits=8, srgb=True, emission_scale=2.0),
    SuiteSet("emit_color_shell", "emission", "wavy_shell", 20.0, 16, 96, bits=16, emission_mode="color",
             background=(0.2,)),
    SuiteSet("ss_dir_torus", "single_scattering", "twisted_torus", 8.0, 36, 64, bits=8, albedo=(0.9,), g=0.3,
             lights=(("directional", SUN, 20.0),)),
    SuiteSet("ss_point_cloud", "single_scattering", "lumpy_cloud", 25.0, 28, 64, bits=16, channels=1,
             albedo=(0.6,), g=-0.2, lights=(("point", (2.2, -1.6, 1.8), 100.0),)),
    SuiteSet("ss_dir_bright_thin", "single_scattering", "wavy_shell", 2.0, 48, 64, bits=8, srgb=True,
             albedo=(0.99,), g=0.8, lights=(("directional", (-0.6, 0.5, -0.62), 3.0),), spp=128),
    SuiteSet("ss_dir_dim_thick", "single_scattering", "lumpy_cloud", 50.0, 18, 96, bits=16, albedo=(0.5,),
             g=-0.3, lights=(("directional", SUN, 1.0),), spp=256),
    SuiteSet("ss_fit_albedo", "single_scattering", "twisted_torus", 4.0, 100, 64, bits=16,
             albedo=(0.8, 0.7, 0.55), fit_albedo=True, g=0.0, lights=(("directional", (0.1, -0.5, -0.86), 5.0),),
             spp=64, test_every=10),
]}


# --------------------------------------------------------------------------- cameras


def spiral_cameras(count: int, pixels: int, radius: float = 3.2, framed_radius: float = 1.2):
    """K `(V, 3, 3)` and OpenCV camera-to-world `(V, 4, 4)` of cameras on a Fibonacci spiral about the box."""
    golden = math.pi * (3.0 - math.sqrt(5.0))
    low, high = math.sin(math.radians(-50.0)), math.sin(math.radians(70.0))
    poses = []
    for i in range(count):
        z = low + (high - low) * (i + 0.5) / count
        ring = math.sqrt(1.0 - z * z)
        eye = [radius * ring * math.cos(golden * i), radius * ring * math.sin(golden * i), radius * z]
        poses.append(tv.look_at(eye, dtype=torch.float64))
    focal = 0.5 * pixels / math.tan(math.asin(framed_radius / radius))
    K = torch.tensor([[focal, 0.0, 0.5 * pixels], [0.0, focal, 0.5 * pixels], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return K.expand(count, 3, 3).clone(), torch.stack(poses)


def _mitsuba_camera(K: torch.Tensor, pose: torch.Tensor, pixels: int) -> dict:
    """The ``tests/mitsuba_reference`` camera of an OpenCV pinhole (centred principal point)."""
    eye, forward, down = pose[:3, 3], pose[:3, 2], pose[:3, 1]
    fov = math.degrees(2.0 * math.atan(0.5 * pixels / float(K[0, 0])))
    return {"origin": eye.tolist(), "target": (eye + forward).tolist(), "up": (-down).tolist(), "fov": fov,
            "width": pixels, "height": pixels}


# --------------------------------------------------------------------------- rendering


def truth(spec: SuiteSet, resolution: int = TRUTH_RESOLUTION) -> Dict[str, torch.Tensor]:
    """The true fields, float64: density `(D, H, W)`, and emission `(C, D, H, W)` for emission sets."""
    points = _points(resolution)
    density = spec.peak * FIELDS[spec.field](points)
    fields = {"density": density}
    if spec.model == "emission":
        colour = emission_colours(points)[: spec.channels]
        if spec.emission_mode == "color":
            fields["emission"] = colour
        else:
            fields["emission"] = spec.emission_scale * colour * (density / spec.peak)
    return fields


def _torchvol_images(spec: SuiteSet, fields, K, poses, supersample: int = 2) -> torch.Tensor:
    """Pixel integrals `(V, H, W, C)`: ``supersample``² rays per pixel, averaged."""
    grid = tv.DenseGrid(fields["density"], torch.tensor(BOUNDS, dtype=torch.float64), emission=fields.get("emission"),
                        emission_mode=spec.emission_mode)
    fine = K.clone()
    fine[:, :2] *= supersample
    n = spec.pixels * supersample
    step = 0.5 * 2.0 / TRUTH_RESOLUTION
    background = torch.tensor(spec.background, dtype=torch.float64).expand(spec.channels)
    images = []
    for view in range(K.shape[0]):
        rays = tv.rays_from_pinhole(fine[view], poses[view], n, n)
        radiance = tv.render(grid, rays, step, background=background).radiance  # (n, n, C)
        if spec.model == "absorption":
            radiance = radiance[..., : spec.channels]
        images.append(radiance.reshape(spec.pixels, supersample, spec.pixels, supersample, -1).mean(dim=(1, 3)))
    return torch.stack(images)


def _mitsuba_images(spec: SuiteSet, fields, K, poses) -> torch.Tensor:
    import mitsuba_reference as mr

    mi = mr._mitsuba()
    density = fields["density"].numpy()
    images = []
    albedo = list(spec.albedo) if len(spec.albedo) == 3 else [spec.albedo[0]] * 3
    for view in range(K.shape[0]):
        camera = _mitsuba_camera(K[view], poses[view], spec.pixels)
        scene = mr.scene_dict(density, BOUNDS, albedo, _mitsuba_light(spec.lights[0]), spec.g, camera, spec.spp)
        for extra, light in enumerate(spec.lights[1:]):
            scene[f"light{extra + 1}"] = mr.scene_dict(density, BOUNDS, albedo, _mitsuba_light(light), spec.g,
                                                      camera)["light"]
        image = mi.render(mi.load_dict(scene), spp=spec.spp,
                          seed=mr._mitsuba_seed(spec.seed * 1000 + view, spec.pixels, spec.pixels))
        images.append(torch.from_numpy(np.array(image, dtype=np.float64))[..., : spec.channels])
    return torch.stack(images)


def _mitsuba_light(light) -> dict:
    kind, where, power = light
    if kind == "directional":
        return {"type": "directional", "direction": list(where), "irradiance": power}
    return {"type": "point", "position": list(where), "intensity": power}


def _linear_to_srgb(c: torch.Tensor) -> torch.Tensor:
    c = c.clamp(0.0, 1.0)
    return torch.where(c <= 0.0031308, 12.92 * c, 1.055 * c.clamp_min(0.0031308) ** (1 / 2.4) - 0.055)


def generate(spec: SuiteSet, folder: Path) -> dict:
    """Write ``spec`` to ``folder``; returns what it measured (render time, image range)."""
    started = time.perf_counter()
    fields = truth(spec)
    K, poses = spiral_cameras(spec.views, spec.pixels)
    if spec.model == "single_scattering":
        images = _mitsuba_images(spec, fields, K, poses)
    else:
        images = _torchvol_images(spec, fields, K, poses)
    peak = float(images.max())
    clipped = float((images > 1).double().mean())
    stored = _linear_to_srgb(images) if spec.srgb else images.clamp(0.0, 1.0)
    test = torch.arange(spec.views) % spec.test_every == spec.test_every // 2
    physics = physics_from_json(spec.physics_json(), spec.channels, where=spec.name)
    splits = {"train": (K[~test], poses[~test], stored[~test]), "test": (K[test], poses[test], stored[test])}
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # clipping is reported in info.json
        write_dataset(folder, splits, physics, bit_depth=spec.bits)
    if spec.srgb:
        for name in splits:
            path = folder / f"transforms_{name}.json"
            document = json.loads(path.read_text())
            document["srgb"] = True
            path.write_text(json.dumps(document, indent=1) + "\n")
    np.savez_compressed(folder / "truth.npz", **{k: v.float().numpy() for k, v in fields.items()},
                        bounds=np.array(BOUNDS, dtype=np.float32))
    info = {"key": spec.key, "recipe": asdict(spec), "describe": spec.describe(), "seconds": time.perf_counter() - started,
            "image_max": peak, "image_mean": float(images.mean()), "clipped_fraction": clipped,
            "train_views": int((~test).sum()), "test_views": int(test.sum())}
    (folder / "info.json").write_text(json.dumps(info, indent=1) + "\n")
    return info


def dataset_folder(name: str, cache: Path = CACHE, verbose: bool = True) -> Path:
    """The folder of set ``name``, generated first when missing or out of date."""
    spec = SETS[name]
    folder = cache / name
    info_path = folder / "info.json"
    if info_path.exists() and json.loads(info_path.read_text()).get("key") == spec.key:
        return folder
    if verbose:
        print(f"generating {name}: {spec.describe()} ...", flush=True)
    info = generate(spec, folder)
    if verbose:
        print(f"  {info['seconds']:.0f} s, image max {info['image_max']:.3g}, mean {info['image_mean']:.3g}, "
              f"clipped {100 * info['clipped_fraction']:.2f} %", flush=True)
    return folder


def main(argv: Optional[Sequence[str]] = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", nargs="*", default=list(SETS), choices=list(SETS))
    parser.add_argument("--list", action="store_true", help="describe the sets and exit")
    parser.add_argument("--cache", type=Path, default=CACHE)
    args = parser.parse_args(argv)
    torch.set_num_threads(2)
    for name in args.sets:
        if args.list:
            print(f"{name:20s} {SETS[name].describe()}")
        else:
            print(dataset_folder(name, args.cache))


if __name__ == "__main__":
    main()
