"""Image augmentation applied to sampled batches: DrQ's random shift (Kostrikov et al., 2021, https://arxiv.org/abs/2004.13649)."""

from __future__ import annotations

import numpy as np
import torch as th
from numpy.lib.stride_tricks import sliding_window_view


def random_shift(images: np.ndarray, pad: int = 4, channels_first: bool = True) -> np.ndarray:
    """
    Shift each image of a batch by a random number of pixels in ``[-pad, pad]`` along both axes: pad by edge
    replication, then crop back to the original size at a random offset (DrQ's random shift).

    The offsets come from numpy's global RNG (seeded by SB3's ``set_random_seed``). The padding runs in torch
    (faster than ``np.pad`` on CPU) and the crops are one gather over a sliding-window view.

    :param images: Batch of images (B, C, H, W) or (B, H, W, C), any dtype (uint8 stays uint8)
    :param pad: Largest shift in pixels
    :param channels_first: Whether the images are (B, C, H, W) (else (B, H, W, C))
    :return: The shifted batch, same shape and dtype
    """
    if pad == 0:
        return images.copy()
    batch = images if channels_first else images.transpose(0, 3, 1, 2)
    n, _, height, width = batch.shape
    padded = th.nn.functional.pad(th.from_numpy(np.ascontiguousarray(batch)), (pad, pad, pad, pad), mode="replicate")
    offsets = np.random.randint(0, 2 * pad + 1, size=(2, n))
    windows = sliding_window_view(padded.numpy(), (height, width), axis=(2, 3))
    shifted = windows[np.arange(n), :, offsets[0], offsets[1]]
    return shifted if channels_first else np.ascontiguousarray(shifted.transpose(0, 2, 3, 1))
