"""The paper's four losses and their weighted sum (Eq. 1-8), one function per equation.

Shapes: ``mask_logits`` (B, 1, H, W) or (B, H, W), ``mask`` the same with 0/1; ``joints`` (B, J, 3);
``base`` (B, 3); ``type_logits`` (B, T), ``robot_type`` (B,) class indices.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

from robloc.model.cropnet import CONFIDENT_SHARE

_EPS = 1e-12  # under the square root, so that a perfect prediction still has a finite gradient


def class_weights(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 1-2 per image: w_fg = 1 / P(fg), w_bg = 1 / P(bg), P the share of pixels of each class.

    The shares are clipped to one pixel at least (the paper clips to avoid a division by zero), which only
    matters for an image without robot (or all robot), where the weight's class has no pixels anyway.
    """
    m = mask.flatten(1).float()
    n = m.shape[1]
    p_fg = m.mean(1).clamp(min=1.0 / n)
    p_bg = (1 - m).mean(1).clamp(min=1.0 / n)
    return 1.0 / p_fg, 1.0 / p_bg


MASK_WEIGHTINGS = ("balanced", "plain")


def mask_loss(
    mask_logits: torch.Tensor,
    mask: torch.Tensor,
    present: torch.Tensor | None = None,
    hardest: float = 0.0,
    weighting: str = "balanced",
    edge_weight: float = 0.0,
    iou: float = 0.0,
) -> torch.Tensor:
    """Eq. 3-4: class-weighted binary cross-entropy, normalised by the pixel count, averaged over the batch.

    Eq. 3 as printed puts the estimate and the ground truth the wrong way round inside the logarithms
    (-w_fg i_est log(i_gt) - ...), which is infinite wherever the ground truth is 0 or 1; this is the standard
    weighted cross-entropy it means: -w_fg i_gt log(i_est) - w_bg (1 - i_gt) log(1 - i_est), computed from logits
    (log(sigmoid(x)) = -softplus(-x)) for stability.

    Beyond the paper, for a mask that is evidence for render and compare rather than a score of its own:
    ``weighting="plain"`` drops Eq. 1-2's class weights (which make a missed robot pixel cost P(bg) / P(fg) false
    ones, so the mask comes out fat); ``edge_weight`` adds that much weight to the pixels within ``EDGE_PX`` of
    the true outline, where a silhouette's fit is decided; ``iou`` adds that much of a soft IoU loss (1 - the
    IoU of the probabilities with the truth) over the images that show the robot.
    """
    if weighting not in MASK_WEIGHTINGS:
        raise ValueError(f"mask weighting {weighting!r}: one of {', '.join(MASK_WEIGHTINGS)}")
    if mask_logits.ndim == 3:
        mask_logits = mask_logits[:, None]
    truth = mask.reshape(mask_logits.shape).float()
    x = mask_logits.flatten(1).float()
    y = truth.flatten(1)
    missed, false = y * F.softplus(-x), (1 - y) * F.softplus(x)
    if weighting == "balanced":
        w_fg, w_bg = class_weights(y)
        missed, false = w_fg[:, None] * missed, w_bg[:, None] * false
    per_pixel = missed + false
    if edge_weight > 0:
        per_pixel = per_pixel * (1 + edge_weight * outline_band(truth).flatten(1))
    per_image = per_pixel.mean(1)
    if iou > 0:
        p = torch.sigmoid(x)
        inter = (p * y).sum(1)
        soft_iou = inter / (p.sum(1) + y.sum(1) - inter).clamp(min=1.0)
        shown = y.sum(1) > 0 if present is None else present > 0
        per_image = per_image + iou * torch.where(shown, 1 - soft_iou, torch.zeros_like(soft_iou))
    if present is not None and hardest > 0:
        # an image without the robot: the mean over its ``hardest`` share of most robot-like pixels. Over all its
        # pixels (the weighting above) a robot-sized false blob costs a few per cent of the image's loss, so a
        # network keeps seeing the robot where one would stand.
        k = max(1, round(hardest * x.shape[1]))
        worst = F.softplus(x).topk(k, dim=1).values.mean(1)
        per_image = torch.where(present > 0, per_image, worst)
    return per_image.mean()


EDGE_PX = 2  # the outline band's half width, pixels of the mask as trained


def outline_band(mask: torch.Tensor) -> torch.Tensor:
    """1 on the pixels (B, 1, H, W) within ``EDGE_PX`` of a change between robot and background, 0 elsewhere."""
    k = 2 * EDGE_PX + 1
    grown = F.max_pool2d(mask, k, stride=1, padding=EDGE_PX)
    shrunk = -F.max_pool2d(-mask, k, stride=1, padding=EDGE_PX)
    return grown - shrunk


def _over(per_image: torch.Tensor, present: torch.Tensor | None) -> torch.Tensor:
    """The mean over the images (B,) that show the robot (``present`` 1; all of them if None)."""
    if present is None:
        return per_image.mean()
    return (per_image * present).sum() / present.sum().clamp(min=1)


def joints_loss(joints: torch.Tensor, joints_gt: torch.Tensor, present: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 5: Euclidean distance averaged over the joints (and the batch)."""
    return _over(torch.sqrt(((joints.float() - joints_gt.float()) ** 2).sum(-1) + _EPS).mean(-1), present)


def base_loss(base: torch.Tensor, base_gt: torch.Tensor, present: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 6: Euclidean distance of the base position (averaged over the batch)."""
    return _over(torch.sqrt(((base.float() - base_gt.float()) ** 2).sum(-1) + _EPS), present)


def type_loss(type_logits: torch.Tensor, robot_type: torch.Tensor, present: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 7: categorical cross-entropy of the robot type."""
    return _over(F.cross_entropy(type_logits.float(), robot_type, reduction="none"), present)


@dataclass
class LossWeights:
    """Eq. 8's weights, the paper's by default."""

    mask: float = 1.0
    joints: float = 1.5
    base: float = 1.5
    type: float = 0.3
    pixels: float = 0.05  # networks that find keypoints in the image (kpnet): L1 in heatmap cells, not Eq. 8
    heatmap: float = 0.0  # kpnet: cross-entropy of its heatmaps against a Gaussian at the true pixel, not Eq. 8
    depth: float = 0.0  # networks that give keypoint depths: L1 of log depth (scale-free), not Eq. 8
    confidence: float = 0.0  # cropnet: its confidence against whether each keypoint's pixel is right


def total_loss(
    outputs: dict[str, torch.Tensor],
    batch: dict[str, torch.Tensor],
    weights: LossWeights | None = None,
    intrinsics: torch.Tensor | None = None,
    no_robot_pixels: float = 0.0,
    mask_options: dict[str, Any] | None = None,
) -> dict[str, torch.Tensor]:
    """Eq. 8: the weighted sum, with each term (``total``, ``mask``, ``joints``, ``base``, ``type``).

    Images drawn without the robot (``batch["robot"]`` 0) teach "no robot": an empty mask (over their
    ``no_robot_pixels`` share of most robot-like pixels if > 0; see ``mask_loss``) and no keypoint confident; the
    terms about the robot itself leave them out. ``mask_options``: ``mask_loss``'s ``weighting``, ``edge_weight``
    and ``iou`` (the paper's class-weighted loss alone if None)."""
    w = weights or LossWeights()
    if "keypoint_depth_by_type" in outputs:  # depths in the robot's own size: scored in the true type's metres
        outputs = in_type(outputs, batch["robot_type"])
    present = batch.get("robot")
    present = None if present is None else present.float()
    terms = {
        "mask": mask_loss(outputs["mask_logits"], batch["mask"], present, no_robot_pixels, **(mask_options or {})),
        "joints": joints_loss(outputs["joints"], batch["keypoints_cam"][:, 1:], present),
        "base": base_loss(outputs["base"], batch["base_cam"], present),
        "type": type_loss(outputs["type_logits"], batch["robot_type"], present),
    }
    terms["total"] = (
        w.mask * terms["mask"] + w.joints * terms["joints"] + w.base * terms["base"] + w.type * terms["type"]
    )
    if "keypoints_px" in outputs and intrinsics is not None:
        terms["pixels"] = pixel_loss(outputs["keypoints_px"], batch["keypoints_cam"], intrinsics, present)
        terms["total"] = terms["total"] + w.pixels * terms["pixels"]
    if "heatmap_logits" in outputs and intrinsics is not None and w.heatmap > 0:
        terms["heatmap"] = heatmap_loss(outputs["heatmap_logits"], batch["keypoints_cam"], intrinsics, present=present)
        terms["total"] = terms["total"] + w.heatmap * terms["heatmap"]
    if "keypoint_depth" in outputs and w.depth > 0:
        terms["depth"] = depth_loss(outputs["keypoint_depth"], batch["keypoints_cam"], present)
        terms["total"] = terms["total"] + w.depth * terms["depth"]
    if "confidence_logits" in outputs and intrinsics is not None and w.confidence > 0:
        terms["confidence"] = confidence_loss(
            outputs["confidence_logits"], outputs["keypoints_px"], batch["keypoints_cam"], intrinsics,
            present=present,
        )  # fmt: skip
        terms["total"] = terms["total"] + w.confidence * terms["confidence"]
    return terms


def in_type(outputs: dict[str, torch.Tensor], robot_type: torch.Tensor) -> dict[str, torch.Tensor]:
    """A close look's outputs in the metres of robot types (B,) given, from its ``keypoint_depth_by_type``: each
    3D point slides along its ray to that type's depth."""
    by_type = outputs["keypoint_depth_by_type"].float()
    z = by_type.gather(1, robot_type.long()[:, None, None].expand(-1, 1, by_type.shape[2]))[:, 0]  # (B, K)
    ratio = z / outputs["keypoint_depth"].float().clamp(min=1e-6)
    return {
        **outputs,
        "keypoint_depth": z,
        "base": outputs["base"].float() * ratio[:, :1],
        "joints": outputs["joints"].float() * ratio[:, 1:, None],
    }


def _shown(mask: torch.Tensor, present: torch.Tensor | None) -> torch.Tensor:
    """A per-keypoint mask (B, K) kept only on the images that show the robot."""
    return mask if present is None else mask & (present[:, None] > 0)


def depth_loss(
    keypoint_depth: torch.Tensor, keypoints_cam: torch.Tensor, present: torch.Tensor | None = None
) -> torch.Tensor:
    """L1 of log depth (B, K) over the keypoints in front of the camera: a 5 % error costs the same near and far."""
    z = keypoints_cam[..., 2].float()
    ok = _shown(z > 1e-3, present)
    err = (torch.log(keypoint_depth.float().clamp(min=1e-3)) - torch.log(z.clamp(min=1e-3))).abs()
    return (err * ok).sum() / ok.sum().clamp(min=1)


def confidence_loss(
    confidence_logits: torch.Tensor,
    keypoints_px: torch.Tensor,
    keypoints_cam: torch.Tensor,
    intrinsics: torch.Tensor,
    share: float = CONFIDENT_SHARE,
    present: torch.Tensor | None = None,
) -> torch.Tensor:
    """Binary cross-entropy of each keypoint's confidence (B, K) against whether its predicted pixel is within
    ``share`` of the image's width of the truth (a keypoint outside the image, or in an image without the robot,
    is never right)."""
    px, seen = _true_pixels(keypoints_cam, intrinsics)
    seen = _shown(seen, present)
    width = intrinsics.float()[..., 4]
    width = width[:, None] if width.ndim == 1 else width
    right = ((keypoints_px.detach().float() - px).norm(dim=-1) < share * width) & seen
    return F.binary_cross_entropy_with_logits(confidence_logits.float(), right.float())


def _true_pixels(keypoints_cam: torch.Tensor, intrinsics: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """True pixels (B, K, 2) of the keypoints and whether each is in the image (B, K)."""
    cam = intrinsics.to(torch.float32)
    cam = cam[:, None, :] if cam.ndim == 2 else cam  # one camera per image (B, 6), or one for all (6,)
    fx, fy, cx, cy, w, h = cam.unbind(-1)
    gt = keypoints_cam.float()
    z = gt[..., 2].clamp(min=1e-6)
    u = fx * gt[..., 0] / z + cx
    v = fy * gt[..., 1] / z + cy
    seen = (gt[..., 2] > 1e-6) & (u > -0.5) & (u < w - 0.5) & (v > -0.5) & (v < h - 0.5)
    return torch.stack([u, v], -1), seen


def heatmap_loss(
    heatmap_logits: torch.Tensor,
    keypoints_cam: torch.Tensor,
    intrinsics: torch.Tensor,
    sigma_cells: float = 1.0,
    present: torch.Tensor | None = None,
) -> torch.Tensor:
    """Cross-entropy of each heatmap's spatial softmax (B, K, h, w) against a Gaussian of ``sigma_cells`` at the
    true pixel, over the keypoints in the image: it makes the peaks sharp, which the soft-argmax alone does not."""
    b, k, hh, ww = heatmap_logits.shape
    px, seen = _true_pixels(keypoints_cam, intrinsics)
    seen = _shown(seen, present)
    size = intrinsics.float()[..., 4:6]
    size = size[:, None, :] if size.ndim == 2 else size
    sx, sy = size[..., 0] / ww, size[..., 1] / hh
    cu = (px[..., 0] + 0.5) / sx - 0.5  # in cells
    cv = (px[..., 1] + 0.5) / sy - 0.5
    gu = torch.arange(ww, device=px.device, dtype=torch.float32)
    gv = torch.arange(hh, device=px.device, dtype=torch.float32)
    target = torch.exp(
        -((gv[None, None, :, None] - cv[..., None, None]) ** 2 + (gu[None, None, None, :] - cu[..., None, None]) ** 2)
        / (2 * sigma_cells**2)
    )
    target = target / target.flatten(2).sum(-1).clamp(min=1e-12)[..., None, None]
    log_p = torch.log_softmax(heatmap_logits.float().flatten(2), -1).view(b, k, hh, ww)
    ce = -(target * log_p).flatten(2).sum(-1)  # (B, K)
    return (ce * seen).sum() / seen.sum().clamp(min=1)


def pixel_loss(
    keypoints_px: torch.Tensor,
    keypoints_cam: torch.Tensor,
    intrinsics: torch.Tensor,
    present: torch.Tensor | None = None,
) -> torch.Tensor:
    """L1 distance (in cells of 4 pixels) of predicted keypoint pixels to the true ones, over the keypoints that
    are in the image; ``intrinsics`` is (fx, fy, cx, cy, width, height) of the network's camera."""
    px, seen = _true_pixels(keypoints_cam, intrinsics)
    seen = _shown(seen, present)
    err = (keypoints_px.float() - px).abs().sum(-1)
    return (err * seen).sum() / seen.sum().clamp(min=1) / 4.0
