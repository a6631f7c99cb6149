"""Backbones: an image in, feature maps out, chosen by one config word (``BACKBONES``).

A backbone returns the features the heads read: a map at a quarter of the input resolution (where keypoints,
depths and the mask are found) and the coarsest map (for what concerns the whole image, such as the robot type).
Heads live with the networks that use them (``robloc.model.cropnet``).

``plain``: 3x3 convolutions with batch norm and ReLU, an encoder to 1/16 with dilated convolutions for context,
and a light decoder with skip connections back to 1/4 (the topology kpnet uses inline). Plain convolutions run
fastest on this project's 2-core CPUs in channels-last, fp32 and bf16 alike; depthwise ones did not pay.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from robloc.errors import InputError
from robloc.model.mocnn import _conv


@dataclass
class PlainWidths:
    stem: int = 24
    encoder: tuple[int, int, int] = (48, 96, 128)
    decoder: int = 48


class PlainBackbone(nn.Module):
    """Image (B, 3, H, W) -> (features at 1/4 (B, decoder, H/4, W/4), features at 1/16 (B, encoder[2], ...))."""

    def __init__(self, widths: PlainWidths):
        super().__init__()
        w = widths
        e1, e2, e3 = w.encoder
        self.out_channels = w.decoder
        self.coarse_channels = e3
        self.stem = _conv(3, w.stem, stride=2)  # 1/2
        self.enc1 = nn.Sequential(_conv(w.stem, e1, stride=2), _conv(e1, e1))  # 1/4
        self.enc2 = nn.Sequential(_conv(e1, e2, stride=2), _conv(e2, e2))  # 1/8
        self.enc3 = nn.Sequential(_conv(e2, e3, stride=2), _conv(e3, e3, dilation=2), _conv(e3, e3, dilation=4))
        self.lat2 = nn.Conv2d(e2, w.decoder, 1)
        self.lat1 = nn.Conv2d(e1, w.decoder, 1)
        self.top = nn.Conv2d(e3, w.decoder, 1)
        self.dec2 = _conv(w.decoder, w.decoder)
        self.dec1 = _conv(w.decoder, w.decoder)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x4 = self.enc1(self.stem(image))
        x8 = self.enc2(x4)
        x16 = self.enc3(x8)
        d8 = self.dec2(self.lat2(x8) + F.interpolate(self.top(x16), size=x8.shape[2:], mode="bilinear"))
        d4 = self.dec1(self.lat1(x4) + F.interpolate(d8, size=x4.shape[2:], mode="bilinear"))
        return d4, x16


def quarter_grid(backbone: nn.Module, input_size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """The pixel centres (u, v) of ``backbone``'s quarter-resolution cells, in input pixels, for an input of
    ``input_size`` (width, height): where a heatmap's soft-argmax puts each cell."""
    with torch.no_grad():
        probe = backbone(torch.zeros(1, 3, input_size[1], input_size[0]))[0]
    h4, w4 = probe.shape[2:]
    W, H = input_size
    sx, sy = W / w4, H / h4  # cell size in input pixels
    return (torch.arange(w4) + 0.5) * sx - 0.5, (torch.arange(h4) + 0.5) * sy - 0.5


def _plain(widths: dict) -> nn.Module:
    return PlainBackbone(PlainWidths(**{k: tuple(v) if isinstance(v, list) else v for k, v in widths.items()}))


BACKBONES: dict[str, Callable[[dict], nn.Module]] = {"plain": _plain}


def create_backbone(name: str, widths: dict) -> nn.Module:
    """The backbone called ``name`` with architecture-specific ``widths`` (fields of its widths dataclass)."""
    if name not in BACKBONES:
        raise InputError(f"unknown backbone {name!r}: choose one of {', '.join(BACKBONES)}")
    try:
        return BACKBONES[name](widths)
    except TypeError as e:
        raise InputError(f"backbone {name!r}: bad widths {widths} ({e})") from None
