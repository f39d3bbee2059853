"""16-bit RGBA PNG decoding: torchvol's reader against the libraries that could replace it.

An 800x800 16-bit RGBA image (smooth, with noise) is written by two other encoders — pypng
(pure Python) and libpng (through OpenCV, adaptive filters) — and read back by torchvol's
reader (numpy + zlib), imageio (Pillow), pypng and OpenCV: exact or not, and the median time
of 5 reads. pypng and OpenCV are not torchvol dependencies: ``pip install pypng
opencv-python-headless`` (or ``pip install --target DIR ...`` and pass ``--extra DIR``).
Writes ``benchmarks/results/png.md``.
"""
import argparse
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("--extra", help="a folder with pypng and OpenCV installed (appended to sys.path)")
args = parser.parse_args()
if args.extra:
    sys.path.append(args.extra)
import cv2  # noqa: E402
import imageio.v2 as imageio  # noqa: E402
import png  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import RESULTS, command_line, machine_info, markdown_header, write_markdown  # noqa: E402
import torch  # noqa: E402

from torchvol.fit.png import decode_png  # noqa: E402  (the reader the loader uses)

folder = Path(tempfile.mkdtemp())
rng = np.random.default_rng(0)
y, x = np.mgrid[0:800, 0:800]
base = np.stack([(np.sin(x / 37.0 + c) * np.cos(y / 23.0 - c) + 1) * 30000 for c in range(4)], -1)
img = (base + rng.integers(0, 512, base.shape)).clip(0, 65535).astype(np.uint16)
files = {}
# another encoder: pypng (filtered rows, its own zlib stream) and OpenCV (libpng)
with open(folder / "rgba16_pypng.png", "wb") as f:
    png.Writer(800, 800, greyscale=False, alpha=True, bitdepth=16).write(f, img.reshape(800, -1))
files["pypng"] = Path(folder / "rgba16_pypng.png")
cv2.imwrite(str(folder / "rgba16_cv2.png"), img[..., [2, 1, 0, 3]])  # OpenCV is BGRA
files["libpng (OpenCV)"] = folder / "rgba16_cv2.png"
def t(fn, n=5):
    fn(); ts = []
    for _ in range(n):
        s = time.perf_counter(); fn(); ts.append(time.perf_counter() - s)
    return 1e3 * statistics.median(ts)
def pypng_read(p):
    w, h, rows, info = png.Reader(filename=str(p)).asDirect()
    return np.vstack([np.asarray(r, np.uint16) for r in rows]).reshape(h, w, info["planes"])
def cv2_read(p):
    a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    return a[..., [2, 1, 0, 3]]
def imageio_read(p):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return np.asarray(imageio.imread(p))
readers = {"torchvol (numpy + zlib)": decode_png, "imageio (Pillow)": imageio_read, "pypng": pypng_read, "OpenCV": cv2_read}
lines = ["| reader | written by | exact | read as | ms (median of 5) |", "|---|---|---|---|---:|"]
for written, p in files.items():
    for name, fn in readers.items():
        try:
            a = fn(p)
            exact = a.shape == img.shape and a.dtype == img.dtype and np.array_equal(a, img)
            lines.append(f"| {name} | {written} | {'yes' if exact else 'no'} | {a.dtype} {a.shape} | "
                         f"{t(lambda: fn(p)):.0f} |")
        except Exception as e:  # a reader that cannot read it: say so in the table
            lines.append(f"| {name} | {written} | error: {type(e).__name__}: {e} | | |")
print("\n".join(lines))
write_markdown(RESULTS / "png.md", markdown_header("16-bit RGBA PNG decoding", machine_info(torch.device("cpu"), 1))
               + [f"- {command_line()}", "- 800x800 16-bit RGBA, one thread", ""] + lines)
