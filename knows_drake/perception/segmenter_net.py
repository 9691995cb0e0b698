"""The learned segmenter's network: a small U-Net over the segmenter's object classes.

Fully convolutional (any image whose sides divide by 8), RGB in, one logit per class and pixel
out, at the input's resolution. Kept small so that it trains on a CPU for a first model and
infers in milliseconds on a GPU; `widths` sets the channels of its four stages.

Imports torch (seconds): `knows_drake.perception.learned` imports this module only when a
segmenter is built.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

DEFAULT_WIDTHS = (8, 24, 48, 64)
# ImageNet statistics are not used: weights start from scratch here; these are the mean and
# spread of LIBERO frames (about), so inputs start near zero mean and unit scale.
RGB_MEAN = (0.45, 0.42, 0.40)
RGB_STD = (0.25, 0.25, 0.25)


def _block(inputs: int, outputs: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(inputs, outputs, 3, padding=1, bias=False),
        nn.BatchNorm2d(outputs),
        nn.ReLU(inplace=True),
        nn.Conv2d(outputs, outputs, 3, padding=1, bias=False),
        nn.BatchNorm2d(outputs),
        nn.ReLU(inplace=True),
    )


class SegmenterNet(nn.Module):
    """U-Net: 4 stages (full, 1/2, 1/4, 1/8 resolution), bilinear up-sampling, skip joins."""

    def __init__(self, num_classes: int, widths: tuple[int, ...] = DEFAULT_WIDTHS):
        super().__init__()
        widths = tuple(int(w) for w in widths)
        if len(widths) != 4 or min(widths) < 1 or num_classes < 2:
            raise ValueError(
                f"need 4 positive widths and >= 2 classes, got {widths}, {num_classes}"
            )
        self.num_classes = int(num_classes)
        self.widths = widths
        self.encoder = nn.ModuleList(
            [_block(3, widths[0])] + [_block(widths[k], widths[k + 1]) for k in range(3)]
        )
        self.decoder = nn.ModuleList(
            [_block(widths[k + 1] + widths[k], widths[k]) for k in range(3)]
        )
        self.head = nn.Conv2d(widths[0], num_classes, 1)
        self.register_buffer("mean", torch.tensor(RGB_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(RGB_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, H, W) float in [0, 1] -> logits (B, classes, H, W)."""
        if images.shape[-1] % 8 or images.shape[-2] % 8:
            raise ValueError(f"image sides must divide by 8, got {tuple(images.shape[-2:])}")
        x = (images - self.mean) / self.std
        skips = []
        for stage, block in enumerate(self.encoder):
            if stage:
                x = F.max_pool2d(x, 2)
            x = block(x)
            skips.append(x)
        for stage in (2, 1, 0):
            x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
            x = self.decoder[stage](torch.cat([x, skips[stage]], dim=1))
        return self.head(x)


def rgb_to_tensor(rgb, device="cpu") -> torch.Tensor:
    """(H, W, 3) or (B, H, W, 3) uint8 array(s) -> (B, 3, H, W) float32 in [0, 1]."""
    rgb = np.asarray(rgb)
    if not rgb.flags.writeable:  # torch wants writable memory (it will not write to it)
        rgb = rgb.copy()
    tensor = torch.as_tensor(rgb, device=device)
    if tensor.ndim == 3:
        tensor = tensor[None]
    return tensor.permute(0, 3, 1, 2).float().div_(255.0)


def load_saved_network(weights, device="cpu") -> tuple[SegmenterNet, dict]:
    """(network in eval mode, its saved config) from a weights file segmenter_training
    exported, offline, with torch alone."""
    saved = torch.load(weights, map_location=device, weights_only=True)
    config = dict(saved["config"])
    network = SegmenterNet(len(config["classes"]), tuple(config["widths"]))
    network.load_state_dict(saved["state_dict"])
    return network.to(device).eval(), config


def parameter_count(network: nn.Module) -> int:
    return sum(p.numel() for p in network.parameters())
