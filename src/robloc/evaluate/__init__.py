"""Evaluation: the localiser run on a split part of a data set (``predict``) and scored with the metrics
(``robloc.metrics``, a leaf that training reads too), written up with figures beside the paper's numbers
(``report``, ``plots``); ``run`` does it all (``evaluate``, what the command calls). Its modules import on first
use."""

from robloc import lazy_attributes

__all__ = ["evaluate"]
# evaluate (the localiser, matplotlib) loads when asked for, not with the package
__getattr__ = lazy_attributes(__name__, {"evaluate": "robloc.evaluate.run"})
