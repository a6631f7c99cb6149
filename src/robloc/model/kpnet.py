"""kpnet: keypoints found where they are in the image, then lifted to 3D with the camera model.

The paper's network regresses 3D coordinates from fully connected layers, so it has to memorise where its
training cameras were. kpnet instead predicts, per keypoint, a heatmap over the image (where is it?) and a
depth map (how far is it, read at that place), both at a quarter of the input resolution:

- the pixel is the soft-argmax of the heatmap (the expectation under its spatial softmax: sub-pixel, and
  differentiable, so the 3D loss trains it too); the depth is the depth map's expectation under the same weights;
- the 3D point is that pixel and depth lifted through the network camera's intrinsics (``ModelConfig.intrinsics``):
  X = (u - cx) z / fx, Y = (v - cy) z / fy, Z = z. A robot seen elsewhere in the image is the same pattern
  elsewhere (convolutions are translation-equivariant); the camera model, not memory, turns it into metres;
- each keypoint's confidence comes from its heatmap's spread (a sharp peak: sure; a spread-out one: unsure,
  typically a keypoint hidden or outside the image), for the kinematic fit (``robloc.fit``) to weigh them;
- the mask and the robot type come from the same features, as in the paper.

Backbone (``robloc.model.backbone``, one config word: ``widths.backbone``), by default ``plain``, chosen for a
2-core CPU: 3x3 convolutions with batch norm and ReLU, an encoder to 1/16 with dilated convolutions for context,
and a light decoder with skip connections back to 1/4: 0.7 M parameters, about twice the paper network's
multiply-adds (most of them at 1/4 resolution, where the keypoints are found).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from robloc.model.backbone import create_backbone, quarter_grid

CONFIDENCE_SPREAD_PX = 8.0  # a heatmap spread (std. dev., network pixels) of this much gives confidence 1/e
DEPTH_PRIOR_M = 2.5  # the depth maps predict log(z / DEPTH_PRIOR_M)


@dataclass
class KpnetWidths:
    stem: int = 24
    encoder: tuple[int, int, int] = (48, 96, 128)
    decoder: int = 48
    fc: int = 128
    backbone: str = "plain"  # robloc.model.backbone.BACKBONES
    # another backbone's own widths (stem, encoder and decoder above are the plain backbone's)
    backbone_widths: dict | None = None


_BACKBONE_PARTS = ("stem.", "enc1.", "enc2.", "enc3.", "lat2.", "lat1.", "top.", "dec2.", "dec1.")


class KeypointNet(nn.Module):
    """Image (B, 3, H, W) in [0, 1] -> the same outputs as ``mocnn`` (mask logits, base, joints, type logits)
    plus ``keypoints_px`` (B, K, 2) in the network's pixels, ``keypoint_depth`` (B, K) and
    ``keypoint_confidence`` (B, K)."""

    def __init__(
        self,
        widths: KpnetWidths,
        intrinsics: dict,
        input_size: tuple[int, int] = (256, 212),
        n_keypoints: int = 8,
        n_types: int = 3,
    ):
        super().__init__()
        w = widths
        self.n_keypoints = n_keypoints
        plain = {"stem": w.stem, "encoder": w.encoder, "decoder": w.decoder}
        self.backbone = create_backbone(w.backbone, plain if w.backbone == "plain" else dict(w.backbone_widths or {}))
        c, e3 = self.backbone.out_channels, self.backbone.coarse_channels
        self.heatmaps = nn.Conv2d(c, n_keypoints, 1)
        self.depths = nn.Conv2d(c, n_keypoints, 1)
        self.mask_out = nn.Conv2d(c, 1, 1)
        self.type_fc = nn.Sequential(nn.Linear(2 * e3, w.fc), nn.ReLU(inplace=True), nn.Linear(w.fc, n_types))
        nn.init.zeros_(self.depths.weight)
        nn.init.zeros_(self.depths.bias)  # start at the prior depth everywhere
        grid_u, grid_v = quarter_grid(self.backbone, input_size)
        self.register_buffer("grid_u", grid_u, persistent=False)
        self.register_buffer("grid_v", grid_v, persistent=False)
        k = intrinsics
        self.register_buffer(
            "camera", torch.tensor([k["fx"], k["fy"], k["cx"], k["cy"]], dtype=torch.float32), persistent=False
        )
        self._register_load_state_dict_pre_hook(_backbone_keys)

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        d4, x16 = self.backbone(image)
        logits = self.heatmaps(d4).float().flatten(2)  # (B, K, h*w)
        p = torch.softmax(logits, -1)
        h4, w4 = d4.shape[2:]
        gu = self.grid_u.repeat(h4)  # (h*w,) row-major: u varies fastest
        gv = self.grid_v.repeat_interleave(w4)
        u = (p * gu).sum(-1)
        v = (p * gv).sum(-1)
        spread = torch.sqrt(((p * gu**2).sum(-1) - u**2).clamp(min=0) + ((p * gv**2).sum(-1) - v**2).clamp(min=0))
        log_z = self.depths(d4).float().flatten(2)
        z = DEPTH_PRIOR_M * torch.exp((p * log_z).sum(-1).clamp(-4.0, 3.0))
        fx, fy, cx, cy = self.camera[0], self.camera[1], self.camera[2], self.camera[3]
        points = torch.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], -1)  # (B, K, 3)
        pooled = torch.cat([x16.float().mean((2, 3)), x16.float().amax((2, 3))], 1)
        mask_small = self.mask_out(d4)
        out = {
            "mask_logits": F.interpolate(mask_small, size=image.shape[-2:], mode="bilinear", align_corners=False),
            "base": points[:, 0],
            "joints": points[:, 1:],
            "type_logits": self.type_fc(pooled),
            "keypoints_px": torch.stack([u, v], -1),
            "keypoint_depth": z,
            "keypoint_confidence": torch.exp(-spread / CONFIDENCE_SPREAD_PX),
        }
        if self.training:  # for the heatmap loss; not an output of the exported network
            out["heatmap_logits"] = logits.view(logits.shape[0], logits.shape[1], h4, w4)
        return out


def _backbone_keys(state_dict, prefix, *args) -> None:
    """Weights saved before the backbone was a module of its own (the shipped finder among them) name its layers
    at the top level: move them under ``backbone.``."""
    for key in [k for k in state_dict if k.startswith(prefix) and k[len(prefix) :].startswith(_BACKBONE_PARTS)]:
        state_dict[prefix + "backbone." + key[len(prefix) :]] = state_dict.pop(key)
