"""The paper's multi-objective CNN (Miseikis et al., Section III and Fig. 5), as faithfully as its text allows.

Structure (the paper's words in quotes):

- "a number of convolutional layers, which are common for the whole system": two 3x3 convolutions with
  stride 2, to a quarter of the input resolution (53x64 for the 256x212 input).
- The mask branch, "mainly consisting of dilated convolutional layers": four 3x3 convolutions with dilation
  1, 2, 4, 8 at quarter resolution (their receptive field grows to cover a whole arm without pooling away the
  detail a mask needs), a 1x1 convolution to one logit, upsampled bilinearly to the input resolution: the
  per-pixel robot probability.
- The regression branch, "a number of max pooling and dilated convolutional layers with fully connected layers
  at the end": three stages of 2x2 max pooling and a 3x3 convolution (dilation 2, 2, 1) down to 1/32 of the
  input (a 6x8 grid for 256x212), flattened (keeping where in the image things are, which 3D position
  needs), then two fully connected layers and three linear heads: base position (3), the 7 keypoints after
  the base (7x3, camera frame, metres) and the robot type (3 logits).
- "a branch starting from the 4th convolutional layer of robot mask task to the end of the blue branch using
  summing of fully connected layers": the mask branch's 4th convolution, average-pooled by 8 to the same grid,
  through a fully connected layer whose output is added to the regression branch's first fully connected
  layer. (Fixed pooling, not adaptive: it exports to ONNX.)

Choices the paper leaves open, and why: widths 32 (shared), 32 (mask), 64-128 (regression) and fully connected
layers of 256 keep the network small enough to train at tens of images per second on a 2-core CPU and to ship
under 20 MB (2.3 M parameters, 9.3 MB in float32); ReLU after every convolution with batch norm, which
trains stably at the paper's learning rate of 1e-3; no activation on the regression heads (metres are signed).
The depth head predicts metres directly, as the paper does; no camera model enters the network.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass
class MocnnWidths:
    shared: tuple[int, int] = (32, 32)
    mask: int = 32
    regression: tuple[int, int, int] = (64, 128, 128)
    fc: int = 256


def _conv(c_in: int, c_out: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=dilation, dilation=dilation, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class MultiObjectiveCNN(nn.Module):
    """Image (B, 3, H, W) in [0, 1] -> mask logits (B, 1, H, W), base (B, 3), joints (B, J, 3), type (B, T)."""

    def __init__(
        self, widths: MocnnWidths, input_size: tuple[int, int] = (256, 212), n_joints: int = 7, n_types: int = 3
    ):
        super().__init__()
        w = widths
        self.n_joints = n_joints
        self.shared = nn.Sequential(_conv(3, w.shared[0], stride=2), _conv(w.shared[0], w.shared[1], stride=2))
        c = w.shared[1]
        self.mask_convs = nn.ModuleList(
            [_conv(c if i == 0 else w.mask, w.mask, dilation=d) for i, d in enumerate((1, 2, 4, 8))]
        )
        self.mask_out = nn.Conv2d(w.mask, 1, 1)
        r = w.regression
        self.regression = nn.Sequential(
            nn.MaxPool2d(2), _conv(c, r[0], dilation=2),
            nn.MaxPool2d(2), _conv(r[0], r[1], dilation=2),
            nn.MaxPool2d(2), _conv(r[1], r[2]),
        )  # fmt: skip
        with torch.no_grad():  # the grid the regression branch ends in, for this input size
            probe = self.regression(self.shared(torch.zeros(1, 3, input_size[1], input_size[0])))
        cells = probe.shape[2] * probe.shape[3]
        self.fc1 = nn.Linear(r[2] * cells, w.fc)
        self.fc_from_mask = nn.Linear(w.mask * cells, w.fc)  # the paper's green branch
        self.fc2 = nn.Linear(w.fc, w.fc)
        self.base_head = nn.Linear(w.fc, 3)
        self.joints_head = nn.Linear(w.fc, n_joints * 3)
        self.type_head = nn.Linear(w.fc, n_types)

    def forward_features(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(mask logits at quarter resolution, regression features, the mask branch's 4th convolution)."""
        x = self.shared(image)
        m = x
        for conv in self.mask_convs:
            m = conv(m)
        return self.mask_out(m), self.regression(x), m

    def forward_head(
        self, mask_small: torch.Tensor, reg: torch.Tensor, mask4: torch.Tensor, size: tuple[int, int]
    ) -> dict[str, torch.Tensor]:
        pooled = reg.flatten(1)
        pooled_mask = F.avg_pool2d(mask4, 8).flatten(1)  # the regression branch's 3 poolings of 2
        h = F.relu(self.fc1(pooled) + self.fc_from_mask(pooled_mask))
        h = F.relu(self.fc2(h))
        return {
            "mask_logits": F.interpolate(mask_small, size=size, mode="bilinear", align_corners=False),
            "base": self.base_head(h),
            "joints": self.joints_head(h).view(-1, self.n_joints, 3),
            "type_logits": self.type_head(h),
        }

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        mask_small, reg, mask4 = self.forward_features(image)
        return self.forward_head(mask_small, reg, mask4, image.shape[-2:])
