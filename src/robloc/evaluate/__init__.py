"""Evaluation: the paper's metrics and the field's, one definition each (``metrics``), run on a split part of a
data set (``predict``), written up with figures beside the paper's numbers (``report``, ``plots``); ``run`` does
it all (``evaluate``, what the command calls). Its modules import on first use: ``metrics`` is a leaf training
reads without the rest."""

from typing import Any

__all__ = ["evaluate"]


def __getattr__(name: str) -> Any:  # evaluate (the localiser, matplotlib) loads when asked for, not with metrics
    if name == "evaluate":
        from robloc.evaluate.run import evaluate

        return evaluate
    raise AttributeError(f"module 'robloc.evaluate' has no attribute {name!r}")
