"""What combines the layers, so it sits on top of them all (below only ``robloc.cli``).

Everything here needs a trained model *and* the localiser that runs it, so no layer beneath may own it:

- ``card``: the model card, written from a run's records and the localiser's own settings (``robloc.infer``);
- ``gate``: choosing the close look's gate on a data set, by running the localiser over it;
- ``negatives``: hard negatives, frames the localiser gets wrong, written as a data set to train on.

Keeping them here keeps ``model/``, ``dataset/`` and ``evaluate/`` free of imports upward (``tests/test_layers.py``
checks the order).
"""
