"""Evaluation: the paper's metrics and the field's, one definition each (``metrics``), run on a split part of a
data set (``predict``), written up with figures beside the paper's numbers (``report``, ``plots``); ``run`` does
it all (``evaluate``, what the command calls). Its modules import on first use: ``metrics`` is a leaf training
reads without the rest."""

from robloc import lazy_attributes

__all__ = ["evaluate"]
# evaluate (the localiser, matplotlib) loads when asked for, not with the metrics training reads
__getattr__ = lazy_attributes(__name__, {"evaluate": "robloc.evaluate.run"})
