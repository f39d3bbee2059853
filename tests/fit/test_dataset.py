"""The dataset format of ``torchvol fit DATA`` (torchvol/fit/dataset.py).

Images here are tiny (a few pixels a side) and written by independent means where it
matters: imageio (Pillow) for 8-bit and grey PNGs, ``np.save`` for .npy, and a PNG encoder
in this file, using every PNG row filter, for 16-bit colour.
"""
import json
import math
import os
import re
import struct
import warnings
import zlib

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

import torchvol as tv
from torchvol.fit.png import decode_png
from torchvol.fit.dataset import (
    DatasetError,
    Physics,
    load_cameras,
    load_dataset,
    opengl_to_opencv,
    physics_from_json,
    write_dataset,
)

ANGLE = 0.8  # camera_angle_x of the hand-written folders
SCATTERING = {
    "bounds": [[-1.0, -2.0, -0.5], [1.0, 2.0, 0.5]],
    "model": "single_scattering",
    "emission_mode": "color",
    "background": [0.1, 0.2, 0.3],
    "albedo": 0.75,
    "phase": {"type": "henyey_greenstein", "g": 0.4},
    "lights": [
        {"type": "directional", "direction": [0.3, 0.2, -1.0], "irradiance": [1.0, 0.9, 0.8]},
        {"type": "point", "position": [0.0, 0.0, 3.0], "intensity": 4.0},
    ],
}


# ----------------------------------------------------------------------------- helpers


def png_with_filters(image: np.ndarray) -> bytes:
    """An independent PNG encoder: row r uses filter r % 5 (None, Sub, Up, Average, Paeth)."""
    image = image[..., None] if image.ndim == 2 else image
    height, width, channels = image.shape
    depth = 16 if image.dtype == np.uint16 else 8
    bpp = channels * depth // 8
    x = image.astype(">u2" if depth == 16 else np.uint8).view(np.uint8).reshape(height, width * bpp).astype(np.int32)
    left = np.pad(x, ((0, 0), (bpp, 0)))[:, :-bpp]
    up = np.pad(x, ((1, 0), (0, 0)))[:-1]
    up_left = np.pad(up, ((0, 0), (bpp, 0)))[:, :-bpp]
    p = left + up - up_left
    pa, pb, pc = abs(p - left), abs(p - up), abs(p - up_left)
    paeth = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, up_left))
    predictors = [np.zeros_like(x), left, up, (left + up) // 2, paeth]
    rows = [bytes([r % 5]) + ((x[r] - predictors[r % 5][r]) % 256).astype(np.uint8).tobytes() for r in range(height)]
    ctype = {1: 0, 2: 4, 3: 2, 4: 6}[channels]

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, depth, ctype, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"".join(rows))) + chunk(b"IEND", b""))


def write_image(path, image: np.ndarray) -> None:
    """.npy via np.save; PNG via imageio, or png_with_filters for 16-bit colour."""
    if str(path).endswith(".npy"):
        np.save(path, image)
    elif image.dtype == np.uint16 and image.ndim == 3 and image.shape[2] > 1:
        with open(path, "wb") as handle:
            handle.write(png_with_filters(image))
    else:
        imageio.imwrite(path, image[..., 0] if image.ndim == 3 and image.shape[2] == 1 else image)


def gl_pose(eye) -> np.ndarray:
    """An OpenGL camera-to-world looking at the origin (from torchvol's look_at, flipped)."""
    return opengl_to_opencv(tv.look_at(eye, dtype=torch.float64)).numpy()


POSES = [gl_pose([3.0, 0.5, 0.4]), gl_pose([-0.5, 3.0, -0.3]), gl_pose([0.2, -3.0, 1.0])]


def make_folder(tmp_path, images, ext=".png", top=None, frames=None, physics=None, split="train",
                file_paths=None):
    """A dataset folder: ``images`` written as <split>/r_<i><ext>, transforms_<split>.json beside them."""
    (tmp_path / split).mkdir(exist_ok=True)
    frame_list = []
    for index, image in enumerate(images):
        write_image(tmp_path / split / f"r_{index}{ext}", image)
        frame = {"file_path": f"./{split}/r_{index}" if file_paths is None else file_paths[index],
                 "transform_matrix": POSES[index % len(POSES)].tolist()}
        frame.update((frames or {}).get(index, {}))
        frame_list.append(frame)
    document = {"camera_angle_x": ANGLE} if top is None else dict(top)
    if physics is not None:
        document["torchvol"] = physics
    document["frames"] = frame_list
    path = tmp_path / f"transforms_{split}.json"
    path.write_text(json.dumps(document))
    return path


def rgb8(height=4, width=5, channels=3, seed=0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, width, channels)).astype(np.uint8)


def raises(path, field_name):
    """pytest.raises(DatasetError) whose message names the file and the field."""
    return pytest.raises(DatasetError, match=re.escape(str(path)) + ".*" + re.escape(field_name))


def assert_physics_close(p: Physics, q: Physics):
    def flat(obj):
        if isinstance(obj, dict):
            return [(k, flat(v)) for k, v in sorted(obj.items())]
        if isinstance(obj, list):
            return [flat(v) for v in obj]
        return obj

    a, b = p.to_json(), q.to_json()
    assert a.keys() == b.keys()
    for key in a:
        if key in ("model", "emission_mode", "fit_albedo"):
            assert a[key] == b[key]
        elif key in ("phase",):
            assert a[key]["type"] == b[key]["type"] and a[key].get("g", 0) == pytest.approx(b[key].get("g", 0))
        elif key == "lights":
            assert len(a[key]) == len(b[key])
            for la, lb in zip(a[key], b[key]):
                assert la.keys() == lb.keys() and la["type"] == lb["type"]
                for k in la:
                    if k != "type":
                        np.testing.assert_allclose(la[k], lb[k], rtol=1e-6, atol=1e-7)
        else:
            np.testing.assert_allclose(a[key], b[key], rtol=1e-6, atol=1e-7)


# ----------------------------------------------------------------------------- conventions


def test_opengl_to_opencv_blender_camera():
    """A Blender camera at (0, -4, 0) looking at the origin with up +z, written by hand in OpenGL
    (columns x right = +x, y up = +z, z backwards = -y). Fails if the conversion flips the wrong
    axes (the centre ray would not point along +y) or flips the image vertically (the top row's
    ray would point down, -z), or if it differs from torchvol's own look_at."""
    blender = torch.tensor([[1.0, 0.0, 0.0, 0.0],
                            [0.0, 0.0, -1.0, -4.0],
                            [0.0, 1.0, 0.0, 0.0],
                            [0.0, 0.0, 0.0, 1.0]])
    opencv = opengl_to_opencv(blender)
    torch.testing.assert_close(opencv, tv.look_at([0.0, -4.0, 0.0]))
    torch.testing.assert_close(opengl_to_opencv(opencv), blender)  # its own inverse
    K = torch.tensor([[10.0, 0.0, 5.0], [0.0, 10.0, 5.0], [0.0, 0.0, 1.0]])
    rays = tv.rays_from_pinhole(K, opencv, 10, 10)
    centre = tv.rays_from_pinhole(K, opencv, 11, 11)[5, 5]  # pixel (5, 5) is centred at (5.5, 5.5)
    K_centre = K.clone()
    K_centre[0, 2] = K_centre[1, 2] = 5.5
    torch.testing.assert_close(tv.rays_from_pinhole(K_centre, opencv, 11, 11).directions[5, 5],
                               torch.tensor([0.0, 1.0, 0.0]))
    assert float(centre.directions[1]) > 0.99
    torch.testing.assert_close(rays.origins[0, 0], torch.tensor([0.0, -4.0, 0.0]))
    top = rays.directions[0]  # the top row: looking forward (+y) and up (+z)
    assert bool((top[:, 2] > 0).all()) and bool((top[:, 1] > 0).all())
    assert bool((rays.directions[-1, :, 2] < 0).all())  # the bottom row looks down
    assert float(rays.directions[5, 0, 0]) < 0 < float(rays.directions[5, -1, 0])  # left column -x, right +x


# ----------------------------------------------------------------------------- round trips


def _round_trip_cameras():
    K_train, poses_train = tv.orbit_cameras(3, 8)
    K_train = K_train.clone()
    K_train[:, 1, 2] = 3.0  # images 6 x 8: cy at the centre of 6 rows
    K_test = torch.tensor([[[9.0, 0.0, 3.7], [0.0, 8.5, 3.2], [0.0, 0.0, 1.0]],
                           [[7.0, 0.0, 4.0], [0.0, 7.0, 3.0], [0.0, 0.0, 1.0]]])
    poses_test = tv.orbit_cameras(2, 8, phase=0.5)[1]
    return (K_train, poses_train), (K_test, poses_test)


def test_write_load_round_trip(tmp_path):
    """write_dataset -> load_dataset gives the pixels back to 16-bit quantisation, K and poses to
    1e-6, the physics, and rays equal to rays_from_pinhole. Fails if the writer and the loader
    disagree on the OpenGL flip, the camera_angle_x / fl_x choice (train has centred square pixels,
    test does not), the quantisation or the "torchvol" object; or if a temporary file is left."""
    (K_train, poses_train), (K_test, poses_test) = _round_trip_cameras()
    generator = torch.Generator().manual_seed(0)
    images_train = torch.rand(3, 6, 8, 3, generator=generator)
    images_test = torch.rand(2, 6, 8, 3, generator=generator)
    physics = physics_from_json(SCATTERING, 3, "test")
    write_dataset(tmp_path, {"train": (K_train, poses_train, images_train), "test": (K_test, poses_test, images_test)},
                  physics)
    assert not [name for name in os.listdir(tmp_path) + os.listdir(tmp_path / "train") if "tmp" in name]
    train_json = json.loads((tmp_path / "transforms_train.json").read_text())
    test_json = json.loads((tmp_path / "transforms_test.json").read_text())
    assert "camera_angle_x" in train_json and "fl_x" not in train_json
    assert "fl_x" in test_json["frames"][0] and "camera_angle_x" not in test_json
    assert imageio.imread(tmp_path / "train" / "r_0.png").shape == (6, 8, 3)

    data = load_dataset(tmp_path)
    assert data.heldout_split == "test" and data.channels == 3 and data.source == str(tmp_path)
    for views, K, poses, images in ((data.train, K_train, poses_train, images_train),
                                    (data.heldout, K_test, poses_test, images_test)):
        assert views.pixels.dtype == torch.float32 and views.pixels.shape == images.shape
        assert (views.pixels - images).abs().max() <= 0.5 / 65535 + 1e-7
        torch.testing.assert_close(views.K, K, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(views.cam_to_world, poses, rtol=0, atol=1e-6)
        expected = tv.rays_from_pinhole(K, poses, 6, 8)
        assert views.rays.shape == (len(K), 6, 8)
        torch.testing.assert_close(views.rays.directions, expected.directions, rtol=0, atol=1e-5)
        torch.testing.assert_close(views.rays.origins, expected.origins, rtol=0, atol=1e-6)
    assert data.train.names[0].endswith(os.path.join("train", "r_0.png"))
    assert_physics_close(data.physics, physics)
    assert isinstance(data.physics.phase, tv.HenyeyGreenstein)
    assert isinstance(data.physics.lights[0], tv.DirectionalLight) and isinstance(data.physics.lights[1], tv.PointLight)


def test_write_load_grey_8bit_and_clipping(tmp_path):
    """Grey images are written as 1-channel 8-bit PNGs and come back as C = 1 to 8-bit
    quantisation; values outside [0, 1] are clipped with a warning. Fails if grey is written as
    RGB, the 8-bit scale is wrong, or clipping is silent."""
    K, poses = tv.orbit_cameras(2, 5)
    images = torch.rand(2, 5, 5, 1, generator=torch.Generator().manual_seed(1))
    images[0, 0, 0, 0] = 1.5
    physics = physics_from_json({"model": "absorption"}, 1)
    with pytest.warns(UserWarning, match="clipped"):
        write_dataset(tmp_path, {"train": (K, poses, images)}, physics, bit_depth=8)
    raw = imageio.imread(tmp_path / "train" / "r_1.png")
    assert raw.shape == (5, 5) and raw.dtype == np.uint8
    data = load_dataset(tmp_path)
    assert data.channels == 1 and data.heldout is None and data.heldout_split == "none"
    assert (data.train.pixels - images.clamp(0, 1)).abs().max() <= 0.5 / 255 + 1e-7
    assert data.physics.model == "absorption" and data.physics.background.tolist() == [1.0]


@pytest.mark.parametrize("obj", [
    None,
    {"model": "absorption", "background": 0.5},
    {"model": "emission", "emission_mode": "color", "background": [0.0, 0.5, 1.0]},
    {**SCATTERING, "albedo": [0.1, 0.2, 0.3], "phase": {"type": "rayleigh"}},
    {**SCATTERING, "fit_albedo": True, "phase": {"type": "isotropic"}},
], ids=["defaults", "absorption", "emission", "rayleigh", "fit_albedo"])
def test_physics_json_round_trip(obj):
    """physics_from_json(p.to_json(), C) gives p back, with the documented defaults. Fails if a
    field is not written, written in another convention, or a default changes."""
    physics = physics_from_json(obj, 3, "here")
    again = physics_from_json(physics.to_json(), 3, "again")
    assert_physics_close(again, physics)
    assert physics.bounds.dtype == torch.float32 and physics.bounds.shape == (2, 3)
    assert physics.background.shape == (3,)
    if obj is None:
        assert physics.model == "emission" and physics.emission_mode == "source"
        assert physics.background.tolist() == [0.0, 0.0, 0.0] and physics.bounds.tolist() == [[-1.5] * 3, [1.5] * 3]
        assert physics.phase is None and physics.lights == () and physics.albedo is None
    if obj is not None and obj.get("fit_albedo"):
        assert physics.fit_albedo and physics.albedo.tolist() == [0.75] * 3  # the starting value
    if obj is not None and obj.get("model") == "absorption":
        assert physics.background.tolist() == [0.5] * 3
    assert physics_from_json({"torchvol": obj or {}}, 3).to_json() == physics.to_json()


# ----------------------------------------------------------------------------- intrinsics


def test_camera_angle_x_vs_fl_x(tmp_path):
    """camera_angle_x gives fx = fy = 0.5 w / tan(0.5 angle), cx = w/2, cy = h/2; fl_x/fl_y/cx/cy
    are taken as they are; a frame's keys override the top level's. Fails if the focal length
    uses h or the full angle, or per-frame intrinsics are ignored."""
    images = [rgb8(4, 6, seed=i) for i in range(3)]
    for sub in "abc":
        (tmp_path / sub).mkdir()
    by_angle = make_folder(tmp_path / "a", images)
    focal = 0.5 * 6 / math.tan(0.5 * ANGLE)
    by_focal = make_folder(tmp_path / "b", images, top={"fl_x": focal, "fl_y": focal, "cx": 3.0, "cy": 2.0,
                                                        "w": 6, "h": 4})
    mixed = make_folder(tmp_path / "c", images, frames={1: {"fl_x": 5.0, "fl_y": 6.0, "cx": 2.5, "cy": 1.5}})
    a, b, c = (load_dataset(p.parent) for p in (by_angle, by_focal, mixed))
    expected = torch.tensor([[focal, 0.0, 3.0], [0.0, focal, 2.0], [0.0, 0.0, 1.0]])
    for data in (a, b):
        torch.testing.assert_close(data.train.K, expected.expand(3, 3, 3), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(c.train.K[1], torch.tensor([[5.0, 0.0, 2.5], [0.0, 6.0, 1.5], [0.0, 0.0, 1.0]]))
    torch.testing.assert_close(c.train.K[[0, 2]], expected.expand(2, 3, 3), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(a.train.rays.directions, b.train.rays.directions)


def test_load_cameras_without_images(tmp_path):
    """load_cameras reads no image where w and h are in the file (the images are deleted here),
    scales pixel intrinsics to a requested size, and reads only the image size where w/h are
    missing. Fails if it needs the images, ignores a requested size, or disagrees with load_dataset."""
    images = [rgb8(4, 6, seed=i) for i in range(2)]
    path = make_folder(tmp_path, images, top={"fl_x": 5.0, "cx": 3.5, "cy": 2.0, "w": 6, "h": 4})
    data = load_dataset(tmp_path)
    json_only = tmp_path / "only"
    json_only.mkdir()
    (json_only / "transforms_train.json").write_text(path.read_text())
    K, poses, height, width = load_cameras(json_only / "transforms_train.json")
    assert (height, width) == (4, 6)
    torch.testing.assert_close(K, data.train.K)
    torch.testing.assert_close(poses, data.train.cam_to_world)
    K2, _, height2, width2 = load_cameras(json_only / "transforms_train.json", height=8, width=12)
    assert (height2, width2) == (8, 12)
    torch.testing.assert_close(K2[0], torch.tensor([[10.0, 0.0, 7.0], [0.0, 10.0, 4.0], [0.0, 0.0, 1.0]]))
    # camera_angle_x and no w/h: the size comes from the first image's header
    (tmp_path / "angle").mkdir()
    angle = make_folder(tmp_path / "angle", images)
    K3, _, height3, width3 = load_cameras(angle)
    assert (height3, width3) == (4, 6)
    assert float(K3[0, 0, 0]) == pytest.approx(3.0 / math.tan(0.5 * ANGLE), rel=1e-6)
    (tmp_path / "angle" / "train" / "r_0.png").unlink()
    with raises(angle, "w"):
        load_cameras(angle)
    K4, _, _, _ = load_cameras(angle, height=4, width=6)
    torch.testing.assert_close(K4, K3)


# ----------------------------------------------------------------------------- images


def test_extensionless_file_path(tmp_path):
    """A file_path without extension tries .png, then .npy, then .exr (Blender writes "./train/r_0");
    one with an extension names the file. Fails if the order is not png-first or an explicit
    extension is not used."""
    image = rgb8(3, 4)
    make_folder(tmp_path, [image, image])
    np.save(tmp_path / "train" / "r_0.npy", np.zeros((3, 4, 3), np.float32))  # png wins
    (tmp_path / "train" / "r_1.png").unlink()
    np.save(tmp_path / "train" / "r_1.npy", np.full((3, 4, 3), 0.25, np.float32))  # only npy
    data = load_dataset(tmp_path)
    assert data.train.names[0].endswith("r_0.png") and data.train.names[1].endswith("r_1.npy")
    torch.testing.assert_close(data.train.pixels[0], torch.from_numpy(image / np.float32(255)))
    assert bool((data.train.pixels[1] == 0.25).all())
    (tmp_path / "x").mkdir()
    make_folder(tmp_path / "x", [image], file_paths=["train/r_0.png"])
    assert load_dataset(tmp_path / "x").train.names[0].endswith("r_0.png")


def test_rgba_composited_over_rgb_background(tmp_path):
    """RGBA pixels become rgb * a + background * (1 - a) with the physics background (straight
    alpha), for 8-bit PNG and for 16-bit PNG (decoded here: Pillow truncates it to 8 bits), and
    for grey + alpha. Fails if alpha is premultiplied, ignored, taken from the wrong channel,
    or a 16-bit colour PNG loses its low byte."""
    background = np.array([0.2, 0.4, 0.6], np.float32)
    physics = {"background": background.tolist()}
    rgba8 = rgb8(4, 5, channels=4, seed=3)
    rgba16 = np.random.default_rng(4).integers(0, 65536, (4, 5, 4)).astype(np.uint16)
    for sub, image, scale in (("a", rgba8, 255.0), ("b", rgba16, 65535.0)):
        (tmp_path / sub).mkdir()
        make_folder(tmp_path / sub, [image], physics=physics)
        data = load_dataset(tmp_path / sub)
        assert data.channels == 3
        values = image.astype(np.float64) / scale
        expected = values[..., :3] * values[..., 3:] + background * (1 - values[..., 3:])
        np.testing.assert_allclose(data.train.pixels[0].numpy(), expected, rtol=0, atol=2e-7)
    grey_alpha = np.random.default_rng(5).random((4, 5, 2)).astype(np.float32)
    (tmp_path / "c").mkdir()
    make_folder(tmp_path / "c", [grey_alpha], ext=".npy", physics={"background": 0.5})
    data = load_dataset(tmp_path / "c")
    assert data.channels == 1
    expected = grey_alpha[..., :1] * grey_alpha[..., 1:] + 0.5 * (1 - grey_alpha[..., 1:])
    np.testing.assert_allclose(data.train.pixels[0].numpy(), expected, rtol=0, atol=1e-7)


def test_srgb_decoded_before_compositing(tmp_path):
    """"srgb": true decodes colour with the sRGB curve (linear below 0.04045), alpha untouched,
    before compositing. Fails if the curve is wrong, skipped, applied to alpha, or applied after
    compositing (the background would be re-encoded)."""
    image = rgb8(4, 5, channels=4, seed=6)
    image[0, 0] = [10, 200, 255, 128]  # 10/255 = 0.039 lies on the linear part
    make_folder(tmp_path, [image], top={"camera_angle_x": ANGLE, "srgb": True}, physics={"background": 0.3})
    data = load_dataset(tmp_path)
    c = image[..., :3] / 255.0
    a = image[..., 3:] / 255.0
    linear = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    np.testing.assert_allclose(data.train.pixels[0].numpy(), linear * a + 0.3 * (1 - a), rtol=0, atol=1e-6)
    assert float(data.train.pixels[0, 0, 0, 0]) == pytest.approx(10 / 255 / 12.92 * 128 / 255 + 0.3 * 127 / 255,
                                                                 abs=1e-6)


def test_grey_images_have_one_channel(tmp_path):
    """Grey (H, W) PNGs (8- and 16-bit) and (H, W) / (H, W, 1) .npy give C = 1. Fails if grey is
    expanded to RGB or a trailing 1-channel axis is mistaken for something else."""
    grey8 = np.random.default_rng(7).integers(0, 256, (4, 5)).astype(np.uint8)
    grey16 = np.random.default_rng(8).integers(0, 65536, (4, 5)).astype(np.uint16)
    for sub, images, ext, scale in (("a", [grey8], ".png", 255.0), ("b", [grey16], ".png", 65535.0),
                                    ("c", [grey8 / np.float32(255), (grey8 / np.float32(255))[..., None]], ".npy", 1)):
        (tmp_path / sub).mkdir()
        make_folder(tmp_path / sub, images, ext=ext)
        data = load_dataset(tmp_path / sub)
        assert data.channels == 1 and data.train.pixels.shape == (len(images), 4, 5, 1)
        expected = torch.from_numpy((images[0] if ext == ".png" else grey8 / np.float32(255)) / np.float32(scale))
        torch.testing.assert_close(data.train.pixels[0, ..., 0], expected.float())
        assert data.physics.background.shape == (1,)


def test_8bit_png(tmp_path):
    """8-bit RGB PNG values are divided by 255 (no gamma, no 16-bit scale). Fails if an 8-bit
    image is taken as 16-bit or decoded with a gamma."""
    image = rgb8(4, 5, seed=9)
    image[0, 0] = [0, 128, 255]
    make_folder(tmp_path, [image, rgb8(4, 5, seed=10)])
    data = load_dataset(tmp_path)
    assert data.train.pixels[0, 0, 0].tolist() == pytest.approx([0.0, 128 / 255, 1.0])
    torch.testing.assert_close(data.train.pixels[0], torch.from_numpy(image / np.float32(255)))


def test_npy_float_images(tmp_path):
    """Float .npy images are linear values taken as they are, HDR above 1 included, float64
    accepted. Fails if .npy values are clipped, rescaled or the dtype is not float32."""
    images = [np.random.default_rng(11).random((3, 4, 3)) * 4.0, np.random.default_rng(12).random((3, 4, 3))]
    make_folder(tmp_path, [images[0], images[1].astype(np.float32)], ext=".npy")
    data = load_dataset(tmp_path)
    assert data.train.pixels.dtype == torch.float32 and float(data.train.pixels.max()) > 1
    np.testing.assert_allclose(data.train.pixels.numpy(), np.stack(images), rtol=1e-6)


def test_png_decoder_all_filters(tmp_path):
    """The 16-bit colour PNG decoder undoes every row filter (None, Sub, Up, Average, Paeth) for
    1-4 channels, 8 and 16 bits, and agrees with Pillow on an image Pillow wrote. Fails on any
    off-by-one in the left / up / upper-left neighbours or the Paeth tie order."""
    rng = np.random.default_rng(13)
    for channels in (1, 2, 3, 4):
        for dtype, top in ((np.uint8, 256), (np.uint16, 65536)):
            for height, width in ((7, 9), (1, 6), (6, 1)):
                image = rng.integers(0, top, (height, width, channels)).astype(dtype)
                image[: height // 2] //= 3  # some smooth structure so the predictors differ
                path = tmp_path / f"x{channels}_{height}_{width}_{image.itemsize}.png"
                path.write_bytes(png_with_filters(image))
                np.testing.assert_array_equal(decode_png(path), image)
    ties = rng.integers(0, 4, (25, 25, 3)).astype(np.uint8)  # few values: many Paeth ties between distinct ones
    (tmp_path / "ties.png").write_bytes(png_with_filters(ties))
    np.testing.assert_array_equal(decode_png(tmp_path / "ties.png"), ties)


def test_png_decoder_matches_pillow(tmp_path):
    """Pillow's own (filtered) 8-bit RGBA PNG decodes identically here. Fails if the decoder and
    an independent encoder share a mistake that the test encoder above repeats."""
    yy, xx = np.mgrid[0:20, 0:30]
    image = np.stack([xx * 8, yy * 12, (xx * yy) % 256, 255 - xx], -1).astype(np.uint8)
    imageio.imwrite(tmp_path / "p.png", image)
    np.testing.assert_array_equal(decode_png(tmp_path / "p.png"), image)


# ----------------------------------------------------------------------------- .npz


def _npz_arrays(n=6, m=3, channels=3, seed=14):
    rng = np.random.default_rng(seed)
    return {"origins": rng.normal(size=(n, 3)), "directions": rng.normal(size=(n, 3)),
            "pixels": rng.random((n, channels)), "test_origins": rng.normal(size=(m, 3)),
            "test_directions": rng.normal(size=(m, 3)), "test_pixels": rng.random((m, channels))}


def test_npz_without_sidecar(tmp_path):
    """An .npz of rays without a sidecar: rays (N,), pixels (N, C), default physics, no heldout.
    Fails if directions are not normalised, K is invented, or defaults differ from a folder's."""
    arrays = _npz_arrays()
    train_only = {k: v for k, v in arrays.items() if not k.startswith("test_")}
    np.savez(tmp_path / "rays.npz", **train_only)
    data = load_dataset(tmp_path / "rays.npz")
    assert data.train.rays.shape == (6,) and data.train.pixels.shape == (6, 3) and data.channels == 3
    assert data.train.K is None and data.train.cam_to_world is None and data.train.names == ["npz:train"]
    np.testing.assert_allclose(data.train.rays.directions.numpy(),
                               arrays["directions"] / np.linalg.norm(arrays["directions"], axis=1, keepdims=True),
                               rtol=1e-6)
    assert data.heldout is None and data.heldout_split == "none"
    assert data.physics.model == "emission" and data.physics.background.tolist() == [0.0] * 3


@pytest.mark.parametrize("wrapped", [False, True], ids=["object", "wrapped"])
def test_npz_with_sidecar(tmp_path, wrapped):
    """The sidecar (same path, .json) holds the "torchvol" object itself or {"torchvol": {...}};
    test_* arrays give the heldout split. Fails if the sidecar is not found, one of its two forms
    is refused, or the test arrays are ignored."""
    np.savez(tmp_path / "rays.npz", **_npz_arrays())
    (tmp_path / "rays.json").write_text(json.dumps({"torchvol": SCATTERING} if wrapped else SCATTERING))
    data = load_dataset(tmp_path / "rays.npz")
    assert data.heldout_split == "test" and data.heldout.rays.shape == (3,) and data.heldout.names == ["npz:test"]
    assert_physics_close(data.physics, physics_from_json(SCATTERING, 3))
    assert data.physics.model == "single_scattering" and len(data.physics.lights) == 2


# ----------------------------------------------------------------------------- bad data


def test_missing_transforms_train(tmp_path):
    """A folder without transforms_train.json is refused by name. Fails if a val/test-only folder
    loads silently or the message does not say which file is missing."""
    make_folder(tmp_path, [rgb8()], split="test")
    with raises(tmp_path / "transforms_train.json", "missing"):
        load_dataset(tmp_path)


def test_missing_image_lists_tried_paths(tmp_path):
    """A missing image names the frame's file_path and every path tried (.png, .npy, .exr).
    Fails if the error is a bare FileNotFoundError or hides the candidates."""
    path = make_folder(tmp_path, [rgb8(), rgb8()])
    (tmp_path / "train" / "r_1.png").unlink()
    with raises(path, "frames[1].file_path") as info:
        load_dataset(tmp_path)
    for ext in (".png", ".npy", ".exr"):
        assert str(tmp_path / "train" / f"r_1{ext}") in str(info.value)


def test_image_size_differs_from_intrinsics(tmp_path):
    """An image whose size differs from the file's w / h is refused, naming w or h and the image.
    Fails if a wrong-size image would silently get wrong intrinsics."""
    path = make_folder(tmp_path, [rgb8(4, 5)], top={"fl_x": 5.0, "w": 6, "h": 4})
    with raises(path, "w") as info:
        load_dataset(tmp_path)
    assert "r_0.png" in str(info.value)


def test_frames_of_different_sizes(tmp_path):
    """Frames of one split must share one image size. Fails if (V, H, W) stacking would crash
    with a bare torch error instead."""
    path = make_folder(tmp_path, [rgb8(4, 5), rgb8(4, 6)])
    with raises(path, "frames[1].file_path"):
        load_dataset(tmp_path)


@pytest.mark.parametrize("matrix, reason", [
    (np.eye(4)[:3].tolist(), "4×4"),
    ((np.diag([2.0, 2.0, 2.0, 1.0])).tolist(), "orthonormal"),
    ((np.diag([1.0, 1.0, -1.0, 1.0])).tolist(), "det"),
    ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0.5, 1]], "last row"),
], ids=["not-4x4", "scaled", "reflection", "last-row"])
def test_bad_transform_matrix(tmp_path, matrix, reason):
    """transform_matrix must be 4×4 and rigid (orthonormal rotation with det +1, last row
    [0, 0, 0, 1]). Fails if a scaled, mirrored or projective matrix would give skewed rays."""
    path = make_folder(tmp_path, [rgb8(), rgb8()], frames={1: {"transform_matrix": matrix}})
    with raises(path, "frames[1].transform_matrix") as info:
        load_dataset(tmp_path)
    assert reason in str(info.value)


@pytest.mark.parametrize("physics, field_name", [
    ({"model": "volumetric"}, "torchvol.model"),
    ({**SCATTERING, "phase": {"type": "mie"}}, "torchvol.phase.type"),
    ({**SCATTERING, "lights": [{"type": "area", "position": [0, 0, 1]}]}, "torchvol.lights[0].type"),
    ({"emission_mode": "radiance"}, "torchvol.emission_mode"),
    ({**SCATTERING, "lights": [{"type": "directional", "direction": [0, 0, 0]}]}, "torchvol.lights[0].direction"),
    ({"background": [0.1, 0.2]}, "torchvol.background"),
    ({**SCATTERING, "albedo": [0.5, 0.5]}, "torchvol.albedo"),
    ({"bounds": [[0, 0, 0], [1, 0, 1]]}, "torchvol.bounds"),
    ({"bounds": [[0, 0, 0], [1, 1]]}, "torchvol.bounds"),
    ({**SCATTERING, "lights": []}, "torchvol.lights"),
    ({"albdo": 0.5}, "torchvol.albdo"),
    ({"model": "emission", "lights": SCATTERING["lights"]}, "torchvol.lights"),
    ({**SCATTERING, "phase": {"type": "henyey_greenstein", "g": 1.0}}, "torchvol.phase.g"),
], ids=["model", "phase", "light-type", "emission-mode", "zero-direction", "background-channels",
        "albedo-channels", "bounds-min-max", "bounds-shape", "no-lights", "unknown-key", "lights-not-scattering",
        "g"])
def test_bad_physics(tmp_path, physics, field_name):
    """Each malformed "torchvol" field is refused naming transforms_train.json and the field:
    unknown model / phase / light type / emission_mode, a zero light direction, background or
    albedo with neither 1 nor C = 3 channels, bounds with min >= max or of the wrong shape, no
    light for single scattering, an unknown key (a typo), lights for a model without
    scattering, |g| >= 1. Fails if any would load and be fitted with a silent default."""
    path = make_folder(tmp_path, [rgb8()], physics=physics)
    with raises(path, field_name):
        load_dataset(tmp_path)


def test_single_scattering_needs_albedo_or_fit_albedo(tmp_path):
    """single_scattering without albedo is refused, and the message says fit_albedo is the way to
    fit it. Fails if an albedo were silently defaulted."""
    path = make_folder(tmp_path, [rgb8()], physics={k: v for k, v in SCATTERING.items() if k != "albedo"})
    with raises(path, "torchvol.albedo") as info:
        load_dataset(tmp_path)
    assert "fit_albedo" in str(info.value)


@pytest.mark.parametrize("where", ["bounds", "transform_matrix", "camera_angle_x", "irradiance"])
def test_non_finite_numbers(tmp_path, where):
    """NaN / Infinity (which Python's json reads) in bounds, a matrix, the intrinsics or a light are
    refused by field. Fails if a NaN reaches the fit."""
    physics = {**SCATTERING}
    top = {"camera_angle_x": ANGLE}
    frames = {}
    if where == "bounds":
        physics["bounds"] = [[float("nan"), 0, 0], [1, 1, 1]]
        field_name = "torchvol.bounds"
    elif where == "transform_matrix":
        matrix = POSES[0].tolist()
        matrix[0][3] = float("inf")
        frames = {0: {"transform_matrix": matrix}}
        field_name = "frames[0].transform_matrix"
    elif where == "camera_angle_x":
        top = {"camera_angle_x": float("nan")}
        field_name = "camera_angle_x"
    else:
        physics["lights"] = [{"type": "directional", "direction": [0, 0, -1], "irradiance": [1, float("inf"), 1]}]
        field_name = "torchvol.lights[0].irradiance"
    path = make_folder(tmp_path, [rgb8()], top=top, frames=frames, physics=physics)
    assert "NaN" in path.read_text() or "Infinity" in path.read_text()
    with raises(path, field_name) as info:
        load_dataset(tmp_path)
    assert "finite" in str(info.value)


def test_frames_with_different_channel_counts(tmp_path):
    """An RGB frame and a grey frame in one split are refused, naming the odd frame. Fails if C
    were taken from the first frame and the second broadcast or crashed in torch."""
    path = make_folder(tmp_path, [rgb8(4, 5), rgb8(4, 5, channels=1)])
    with raises(path, "frames[1].file_path") as info:
        load_dataset(tmp_path)
    assert "channel" in str(info.value)
    (tmp_path / "h").mkdir()  # the held-out split must have train's C
    make_folder(tmp_path / "h", [rgb8(4, 5)])
    test_json = make_folder(tmp_path / "h", [rgb8(4, 5, channels=1)], split="test")
    with raises(test_json, "frames[0].file_path"):
        load_dataset(tmp_path / "h")


@pytest.mark.parametrize("change, field_name", [
    ({"directions": np.ones((5, 3))}, "directions"),
    ({"pixels": np.ones(6)}, "pixels"),
    ({"origins": np.ones((6, 2))}, "origins"),
    ({"test_pixels": np.ones((3, 2))}, "test_pixels"),
    ({"directions": np.zeros((6, 3))}, "directions"),
], ids=["directions-rows", "pixels-1d", "origins-columns", "test-channels", "zero-directions"])
def test_npz_wrong_shapes(tmp_path, change, field_name):
    """npz arrays of wrong shapes (or zero directions) are refused naming the .npz and the array.
    Fails if mismatched rays and pixels would be paired up."""
    np.savez(tmp_path / "rays.npz", **{**_npz_arrays(), **change})
    with raises(tmp_path / "rays.npz", field_name):
        load_dataset(tmp_path / "rays.npz")


@pytest.mark.parametrize("missing", ["pixels", "test_directions"])
def test_npz_missing_arrays(tmp_path, missing):
    """A missing required array, or one of the three test arrays alone missing, is refused by
    name. Fails if a partial test split were dropped silently."""
    np.savez(tmp_path / "rays.npz", **{k: v for k, v in _npz_arrays().items() if k != missing})
    with raises(tmp_path / "rays.npz", missing):
        load_dataset(tmp_path / "rays.npz")


def test_npz_bad_sidecar(tmp_path):
    """A sidecar's bad field names the sidecar file. Fails if errors point at the .npz instead."""
    np.savez(tmp_path / "rays.npz", **_npz_arrays())
    (tmp_path / "rays.json").write_text(json.dumps({"torchvol": {"model": "nerf"}}))
    with raises(tmp_path / "rays.json", "torchvol.model"):
        load_dataset(tmp_path / "rays.npz")


def test_exr_without_reader_says_how(tmp_path):
    """An .exr that imageio cannot read gives a DatasetError naming the file and how to get a
    reader (or to use .npy). Fails if a bare imageio error escapes, or the file is not named."""
    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "r_0.exr").write_bytes(b"v/1\x01not really an exr")
    (tmp_path / "transforms_train.json").write_text(json.dumps({
        "camera_angle_x": ANGLE, "frames": [{"file_path": "./train/r_0", "transform_matrix": POSES[0].tolist()}]}))
    with pytest.raises(DatasetError, match=re.escape(str(tmp_path / "train" / "r_0.exr"))) as info:
        load_dataset(tmp_path)
    assert "OpenEXR" in str(info.value) and ".npy" in str(info.value)


def test_invalid_json_and_missing_intrinsics(tmp_path):
    """Invalid JSON, and a file with neither camera_angle_x nor fl_x, are refused naming the file.
    Fails if a JSONDecodeError escapes or a focal length is guessed."""
    (tmp_path / "transforms_train.json").write_text('{"frames": [')
    with raises(tmp_path / "transforms_train.json", "not valid JSON"):
        load_dataset(tmp_path)
    path = make_folder(tmp_path, [rgb8()], top={})
    with raises(path, "camera_angle_x"):
        load_dataset(tmp_path)


def test_physics_constructor_checks():
    """Building Physics directly applies the same rules (the CLI builds one for demo-data).
    Fails if an inconsistent Physics could be written and then refused by load_dataset."""
    with pytest.raises(DatasetError, match="lights"):
        Physics(torch.tensor([[-1.0] * 3, [1.0] * 3]), "single_scattering", torch.zeros(3), albedo=torch.ones(3))
    with pytest.raises(DatasetError, match="bounds"):
        Physics(torch.tensor([[1.0] * 3, [1.0] * 3]), "emission", torch.zeros(3))
    physics = Physics([[-1.0] * 3, [1.0] * 3], "single_scattering", [0.0, 0.0, 0.0], albedo=0.5,
                      lights=(tv.DirectionalLight([0.0, 0.0, -1.0]),))
    assert isinstance(physics.phase, tv.Isotropic) and physics.albedo.tolist() == [0.5] * 3
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert_physics_close(physics_from_json(physics.to_json(), 3), physics)


def test_heldout_split_choice(tmp_path):
    """The held-out split is test, else val, else none; a path to transforms_train.json loads the
    folder too. Fails if val is preferred over test or is never used."""
    make_folder(tmp_path, [rgb8()])
    make_folder(tmp_path, [rgb8(seed=1)], split="val")
    data = load_dataset(tmp_path / "transforms_train.json")
    assert data.heldout_split == "val" and data.heldout.names[0].endswith(os.path.join("val", "r_0.png"))
    make_folder(tmp_path, [rgb8(seed=2), rgb8(seed=3)], split="test")
    data = load_dataset(tmp_path)
    assert data.heldout_split == "test" and data.heldout.pixels.shape == (2, 4, 5, 3)


def test_corrupt_pngs_fail_with_a_message_naming_the_file(tmp_path):
    """A file that is no PNG, a flipped byte in a 16-bit colour PNG's data (its CRC), a truncated one,
    image data shorter than the header says, and a truncated 8-bit PNG (imageio's reader): each a
    DatasetError naming the file, none a crash or a silently wrong image."""
    from torchvol.fit.dataset import _read_raw_image

    image = (np.arange(4 * 5 * 3, dtype=np.uint16).reshape(4, 5, 3) * 997)
    good = png_with_filters(image)
    idat = good.index(b"IDAT")
    cases = {
        "text.png": b"this is not a PNG file at all, only text",
        "flipped.png": good[: idat + 6] + bytes([good[idat + 6] ^ 0xFF]) + good[idat + 7:],
        "truncated.png": good[: idat + 10],
    }
    short = png_with_filters(image[:2])  # 2 rows of data under a header (valid CRC) that says 4
    header = short[16:20] + struct.pack(">I", 4) + short[24:29]
    cases["short.png"] = short[:16] + header + struct.pack(">I", zlib.crc32(b"IHDR" + header) & 0xFFFFFFFF) + short[33:]
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
    imageio.imwrite(tmp_path / "eight.png", (image // 257).astype(np.uint8))
    (tmp_path / "eight_truncated.png").write_bytes((tmp_path / "eight.png").read_bytes()[:60])
    expected = {"text.png": "not a PNG file", "flipped.png": "corrupt PNG", "truncated.png": "corrupt PNG",
                "short.png": "image data shorter than its header says", "eight_truncated.png": "cannot read this image"}
    for name, message in expected.items():
        with pytest.raises(DatasetError, match=re.escape(str(tmp_path / name)) + ".*" + message):
            _read_raw_image(tmp_path / name)
    np.testing.assert_array_equal(_read_raw_image(tmp_path / "eight.png"), (image // 257).astype(np.float32) / 255)
