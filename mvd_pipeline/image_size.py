"""The image size, written once: the paper's 64x64, the smallest frame the cameras may have, and the
sizes the world model's convolutions take. Datasets record their size; the checkpoint stores it."""

from __future__ import annotations

import numpy as np

from mvd_pipeline.errors import UserError

IMAGE_SIZE = 64  # the paper's: every task renders 64x64 unless a dataset says otherwise
MIN_IMAGE_SIZE = 16  # the encoder's four stride-2 convolutions need at least this much


def model_image_size(size: int) -> bool:
    """Whether the world model's convolutions take `size` as it is (4 * 2^k >= 16: 16, 32, 64, 128, ...)."""
    return size >= MIN_IMAGE_SIZE and size & (size - 1) == 0


def check_image_size(image_size) -> int:
    """The model's image size as one int (square images), or a UserError saying why not."""
    if isinstance(image_size, (tuple, list)):
        if len(image_size) != 2 or image_size[0] != image_size[1]:
            raise UserError(
                f"image size {tuple(image_size)} is not square; the world model needs square "
                "images, pass one number such as 64"
            )
        image_size = image_size[0]
    if isinstance(image_size, bool) or not isinstance(image_size, (int, np.integer)):
        raise UserError(f"image size must be a whole number of pixels, not {image_size!r}; use e.g. 64")
    if image_size < MIN_IMAGE_SIZE:
        raise UserError(f"image size {image_size} is too small (the minimum is {MIN_IMAGE_SIZE} pixels); use e.g. 64")
    return int(image_size)
