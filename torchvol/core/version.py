"""The version of torchvol (written into saved grids and fit metrics)."""
__version__ = "0.1.0"
