"""Batch norm folded into the convolution before it, for inference: at eval time a batch norm is a per-channel
scale and shift, which the convolution's weights and bias can carry, so the network computes the same function
with one pass over each feature map fewer (about a tenth of the close look's CPU time). Training keeps the
batch norms; ``robloc.infer`` runs a folded copy."""

from __future__ import annotations

import copy
import itertools

from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval


def fold_batch_norms(model: nn.Module) -> nn.Module:
    """An eval-mode copy of ``model`` with every BatchNorm2d that directly follows a Conv2d (in an
    ``nn.Sequential``, or as a pair a module names in its ``conv_bn_pairs``) folded into that convolution and
    replaced by an identity. ``model`` itself is left as it was."""
    folded = copy.deepcopy(model).eval()
    for module in folded.modules():
        if isinstance(module, nn.Sequential):
            children = list(module._modules.items())
            for (name, conv), (bn_name, bn) in itertools.pairwise(children):
                if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                    module._modules[name] = fuse_conv_bn_eval(conv, bn)
                    module._modules[bn_name] = nn.Identity()
        for conv_name, bn_name in getattr(module, "conv_bn_pairs", ()):
            conv, bn = getattr(module, conv_name), getattr(module, bn_name)
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                setattr(module, conv_name, fuse_conv_bn_eval(conv, bn))
                setattr(module, bn_name, nn.Identity())
    return folded
