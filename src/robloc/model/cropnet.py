"""cropnet: the close look of the two-stage localiser, on a square crop around the robot at a useful resolution.

The crop comes with its own camera (``Intrinsics.crop``: the user's camera zoomed onto the robot's box), given to
the network as ``camera`` (B, 4) = fx, fy, cx, cy in crop pixels. Per keypoint it predicts, at a quarter of the
crop's resolution:

- a heatmap, decoded by a soft-argmax restricted to a small window around its peak (sub-pixel, and a second
  blob elsewhere, such as the other wrist, cannot pull the answer to the middle);
- a depth, read at the same weights, as ``log(z * W / fx)``: the width the crop spans at the keypoint's depth,
  in metres. The crop took away the apparent size that says how far the robot is; the zoom it was given puts it
  back (z = span * fx / W), so the network never has to guess a scale it cannot see. Differences between
  keypoints are the depth cues 2D alone lacks (which way a link points). A UR10 twice as far looks like a UR5
  (they are nearly scaled copies), so the metres a crop shows depend on a type the network may get wrong; two
  other readings (``ModelConfig.depth_units``) tie the depth to the type instead. ``"robot"`` (``type_sizes``,
  a size per type) reads the span in units of the robot's own size, which the image shows whatever the type;
  ``"type"`` (``per_type_depths``) reads one span in metres per type, each learned from its own type's images
  ("if this is a UR10, it is this far"). Either way ``keypoint_depth_by_type`` (B, T, K) gives every type's
  metres, and the outputs in metres take the network's own type guess; ``robloc.infer`` takes the type predict
  settles on (or the user's ``robot=``), the losses the true one;
- a confidence, trained to say whether this keypoint's pixel is right (within ``CONFIDENT_SHARE`` of the
  crop's side), so that it means the same on any image: the kinematic fit weighs keypoints by it.

The mask (inside the crop) and the robot type come from the same features. Outputs use the names kpnet's do,
in the crop camera's frame, which is the user's camera frame (same centre, same orientation).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from robloc.model.backbone import create_backbone, quarter_grid

SPAN_PRIOR_M = 1.2  # the depth maps predict log(span / SPAN_PRIOR_M), span = z * W / fx
SPAN_PRIOR_SIZES = 1.0  # with type sizes: log(span / (SPAN_PRIOR_SIZES * size)); a crop spans about one reach
PEAK_WINDOW = 2  # heatmap cells either side of the peak that the sub-pixel decoding averages over
TYPE_BRANCH_LAYERS = ("type_blocks.", "type_branch_fc.")  # the type branch's parameters (CropHeadWidths.type_branch)
CONFIDENT_SHARE = 0.03  # the confidence's target: the keypoint within this share of the crop's side


@dataclass
class CropHeadWidths:
    fc: int = 128
    # a depth scale for the whole crop, read from the pooled coarse features (as the type is) and added to every
    # keypoint's log span: the robot's distance is one number its whole outline tells, not a keypoint's own pixels
    global_depth: bool = False
    # the type also from the features where the keypoints are (a quarter of the crop's resolution, weighed by
    # each keypoint's decoding window), added to the pooled features' logits: a UR5 and a UR10 are nearly scaled
    # copies, and what tells them apart is how thick the wrists and links are for their length, which the coarse
    # pooled features blur
    keypoint_type: bool = False
    # the type from a branch of its own: the backbone's blocks after its 1/16 stage copied (they start as the
    # trunk's, so the network starts as it was) and read by a copy of the type head, on the trunk's 1/16 features
    # (detached). Trained alone, the type learns features of its own while the keypoints, depths, mask and
    # confidences, which read the trunk, stay as they were bit for bit (an ``efflite0`` backbone)
    type_branch: bool = False


class CropNet(nn.Module):
    """Crop (B, 3, S, S) in [0, 1] and its camera (B, 4) -> mask logits (B, 1, S, S), ``keypoints_px`` (B, K, 2)
    in crop pixels, ``keypoint_depth`` (B, K) metres, ``keypoint_confidence`` (B, K), ``base`` (B, 3) and
    ``joints`` (B, K-1, 3) in the camera frame, ``type_logits`` (B, T); with ``type_sizes`` (T,) metres also
    ``keypoint_depth_by_type`` (B, T, K), and the metres of the others are those of the argmax type."""

    takes_camera = True

    def __init__(
        self,
        backbone: str,
        backbone_widths: dict,
        heads: CropHeadWidths,
        input_size: tuple[int, int] = (160, 160),
        n_keypoints: int = 8,
        n_types: int = 3,
        type_sizes: tuple[float, ...] | None = None,
        per_type_depths: bool = False,
    ):
        super().__init__()
        if type_sizes is not None and len(type_sizes) != n_types:
            raise ValueError(f"{len(type_sizes)} type sizes for {n_types} types")
        if type_sizes is not None and per_type_depths:
            raise ValueError("depths either per type or in type sizes, not both")
        self.n_keypoints = n_keypoints
        self.backbone = create_backbone(backbone, backbone_widths)
        c, c16 = self.backbone.out_channels, self.backbone.coarse_channels
        self.heatmaps = nn.Conv2d(c, n_keypoints, 1)
        self.n_types = n_types
        self.per_type = per_type_depths
        self.depths = nn.Conv2d(c, n_keypoints * (n_types if per_type_depths else 1), 1)  # type-major channels
        self.confidence = nn.Conv2d(c, n_keypoints, 1)
        self.mask_out = nn.Conv2d(c, 1, 1)
        self.type_fc = nn.Sequential(nn.Linear(2 * c16, heads.fc), nn.ReLU(inplace=True), nn.Linear(heads.fc, n_types))
        self.type_at_keypoints = None
        if heads.keypoint_type:
            self.type_at_keypoints = nn.Sequential(
                nn.Linear(n_keypoints * c, heads.fc), nn.ReLU(inplace=True), nn.Linear(heads.fc, n_types)
            )
            nn.init.zeros_(self.type_at_keypoints[2].weight)
            nn.init.zeros_(self.type_at_keypoints[2].bias)  # starts as the pooled features' type
        self.type_blocks = self.type_branch_fc = None
        if heads.type_branch:
            if not hasattr(self.backbone, "late_blocks"):
                raise ValueError("a type branch copies the late blocks of an efflite0 backbone")
            self.type_blocks = copy.deepcopy(self.backbone.late_blocks)
            self.type_branch_fc = copy.deepcopy(self.type_fc)
        self.depth_global = None
        if heads.global_depth:
            rows = n_types if per_type_depths else 1
            self.depth_global = nn.Sequential(
                nn.Linear(2 * c16, heads.fc), nn.ReLU(inplace=True), nn.Linear(heads.fc, rows)
            )
            nn.init.zeros_(self.depth_global[2].weight)
            nn.init.zeros_(self.depth_global[2].bias)  # starts as the keypoints' own readings
        nn.init.zeros_(self.depths.weight)
        nn.init.zeros_(self.depths.bias)  # start at the prior span everywhere
        self.width = float(input_size[0])
        self.by_type = type_sizes is not None or per_type_depths
        sizes = torch.tensor(type_sizes or [SPAN_PRIOR_M / SPAN_PRIOR_SIZES], dtype=torch.float32)
        self.register_buffer("span_unit", sizes * SPAN_PRIOR_SIZES, persistent=False)  # metres per exp(log_span)
        grid_u, grid_v = quarter_grid(self.backbone, input_size)
        self.register_buffer("grid_u", grid_u, persistent=False)
        self.register_buffer("grid_v", grid_v, persistent=False)

    def start_new_layers(self, new: list[str]) -> None:
        """After an ``--init`` from a network without them: the type branch starts as a copy of the trunk's late
        blocks and type head (the other new layers start as their constructors made them)."""
        if self.type_blocks is not None and any(n.startswith(TYPE_BRANCH_LAYERS) for n in new):
            self.type_blocks.load_state_dict(self.backbone.late_blocks.state_dict())
            self.type_branch_fc.load_state_dict(self.type_fc.state_dict())

    def type_logits(self, image: torch.Tensor) -> torch.Tensor:
        """The type branch's logits (B, T) alone, as ``forward`` gives them (``type_at_keypoints`` unset): the
        trunk to its 1/16 stage, then the branch; for looks whose type alone is read (the type vote's views)."""
        if self.type_blocks is None or self.type_at_keypoints is not None:
            raise ValueError("the type alone needs a type branch and no keypoint type head")
        return self._branch_type(self.backbone.to_16(image))

    def _branch_type(self, mid: torch.Tensor) -> torch.Tensor:
        t = mid.detach()
        for block in self.type_blocks:
            t = block(t)
        return self.type_branch_fc(torch.cat([t.float().mean((2, 3)), t.float().amax((2, 3))], 1))

    def forward(self, image: torch.Tensor, camera: torch.Tensor, type_needed: bool = True) -> dict[str, torch.Tensor]:
        """``type_needed=False``: a look whose type nobody reads (a first pass, the search's looks) skips the type
        branch and takes the trunk's type head, which the branch started from (an exported graph always runs it)."""
        branch = self.type_blocks is not None and type_needed
        if branch:
            d4, x16, mid = self.backbone.features(image)
        else:
            d4, x16 = self.backbone(image)
        b = image.shape[0]
        h4, w4 = d4.shape[2:]
        logits = self.heatmaps(d4).float().flatten(2)  # (B, K, h*w)
        cell_u = torch.arange(w4, device=image.device).repeat(h4)  # (h*w,) row-major: u varies fastest
        cell_v = torch.arange(h4, device=image.device).repeat_interleave(w4)
        peak = logits.argmax(-1, keepdim=True)  # (B, K, 1)
        peak_v = torch.div(peak, w4, rounding_mode="floor")
        near = ((cell_u - peak % w4).abs() <= PEAK_WINDOW) & ((cell_v - peak_v).abs() <= PEAK_WINDOW)
        p = torch.softmax(logits.masked_fill(~near, float("-inf")), -1)
        gu = self.grid_u.repeat(h4)
        gv = self.grid_v.repeat_interleave(w4)
        u = (p * gu).sum(-1)
        v = (p * gv).sum(-1)
        depth_maps = self.depths(d4).float().flatten(2).unflatten(1, (-1, self.n_keypoints))  # (B, T or 1, K, hw)
        log_span = (p[:, None] * depth_maps).sum(-1)  # (B, T or 1, K)
        pooled = torch.cat([x16.float().mean((2, 3)), x16.float().amax((2, 3))], 1)
        type_logits = self._branch_type(mid) if branch else self.type_fc(pooled)
        if self.type_at_keypoints is not None:  # the keypoints' windows chosen by the heatmaps, not by the type
            at = torch.einsum("bkn,bcn->bkc", p.detach(), d4.float().flatten(2))  # (B, K, C)
            type_logits = type_logits + self.type_at_keypoints(at.flatten(1))
        if self.depth_global is not None:
            log_span = log_span + self.depth_global(pooled)[:, :, None]
        log_span = log_span.clamp(-4.0, 3.0)
        cam = camera.float()
        fx, fy, cx, cy = (cam[:, i : i + 1] for i in range(4))
        z_unit = torch.exp(log_span) * fx[:, None] / self.width  # depth per metre of span unit
        by_type = self.span_unit[None, :, None] * z_unit  # (B, T or 1, K)
        if self.by_type:
            z = by_type.gather(1, type_logits.argmax(-1)[:, None, None].expand(-1, 1, by_type.shape[2]))[:, 0]
        else:
            z = by_type[:, 0]
        points = torch.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], -1)  # (B, K, 3)
        confidence_logit = (p * self.confidence(d4).float().flatten(2)).sum(-1)
        mask_small = self.mask_out(d4)
        out = {
            "mask_logits": F.interpolate(mask_small, size=image.shape[-2:], mode="bilinear", align_corners=False),
            "base": points[:, 0],
            "joints": points[:, 1:],
            "type_logits": type_logits,
            "keypoints_px": torch.stack([u, v], -1),
            "keypoint_depth": z,
            "keypoint_confidence": torch.sigmoid(confidence_logit),
        }
        if self.by_type:
            out["keypoint_depth_by_type"] = by_type
        if self.training:  # for the heatmap and confidence losses; not outputs of the exported network
            out["heatmap_logits"] = logits.view(b, self.n_keypoints, h4, w4)
            out["confidence_logits"] = confidence_logit
        return out
