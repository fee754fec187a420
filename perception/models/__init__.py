"""Torch networks of the builtin perception backends.

Importing this package imports torch: only the builtin backends (on first use) and the training
code import it, never ``perception`` itself (loading a tree must not pull torch in).
"""

from perception.models.unet import CompactUNet, SeparableBlock, count_parameters, fuse_batchnorm

__all__ = ["CompactUNet", "SeparableBlock", "count_parameters", "fuse_batchnorm"]
