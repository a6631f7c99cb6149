"""How far off an answer is likely to be, from what the answer itself shows, so that a user can drop bad ones.

A fitted answer carries a few numbers that go with its error: how well the fitted robot explains the close look's
keypoints (the fit's residual, in shares of the crop's side), how sure the close look was of its keypoints and of
the type, and how far away the robot stands (a centimetre of error is a smaller share of a far robot's pixels).
``ErrorModel`` is a linear model of their logarithms and log-odds for the logarithm of the fitted joints' mean
error, fitted per model on validation renders (``fit_error_model``, ``benchmarks/error_model.py``) and saved in
its ``model.json`` settings; ``Prediction.expected_error_m`` is its answer, in metres. What it is worth, measured:
docs/geometry.md, "How far off an answer is".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robloc.errors import InputError

# the numbers an answer is judged by, in the order ``answer_features`` gives them
FEATURES = ("fit_residual", "keypoint_confidence", "type_probability", "distance")
_P_FLOOR = 1e-4  # probabilities are read as log-odds within [floor, 1 - floor]


@dataclass(frozen=True)
class ErrorModel:
    """log(expected error, metres) = bias + sum of weights times the standardised features ((x - mean) / scale)."""

    mean: tuple[float, ...]
    scale: tuple[float, ...]
    weights: tuple[float, ...]
    bias: float
    features: tuple[str, ...] = FEATURES

    def __post_init__(self) -> None:
        if self.features != FEATURES:
            raise InputError(f"an error model must read the features {list(FEATURES)}, got {list(self.features)}")
        n = len(FEATURES)
        if not (len(self.mean) == len(self.scale) == len(self.weights) == n):
            raise InputError(f"an error model needs {n} means, scales and weights")
        if not all(np.isfinite(s) and s > 0 for s in self.scale):
            raise InputError(f"an error model's scales must be numbers > 0, got {list(self.scale)}")
        if not all(np.isfinite(v) for v in (*self.mean, *self.weights, self.bias)):
            raise InputError("an error model's means, weights and bias must be finite numbers")

    def expected_error_m(self, features: np.ndarray) -> float:
        """The expected fitted joints' mean error (metres) of an answer with these ``features`` (``FEATURES``)."""
        z = (np.asarray(features, dtype=np.float64) - np.asarray(self.mean)) / np.asarray(self.scale)
        return float(np.exp(self.bias + z @ np.asarray(self.weights)))


def _log_odds(p: float) -> float:
    p = float(np.clip(p, _P_FLOOR, 1 - _P_FLOOR))
    return float(np.log(p / (1 - p)))


def answer_features(
    residual_px: float,
    box: np.ndarray | None,
    image_size: tuple[int, int],
    confidence: np.ndarray,
    type_probability: float,
    T_cam_base: np.ndarray,
) -> np.ndarray:
    """``FEATURES`` of a fitted answer: log of the fit's residual as a share of the close look's crop side (its
    ``box``, u0 v0 u1 v1; the image's longer side, ``image_size`` (width, height), for a one-network model without
    one), log-odds of the keypoints' mean confidence and of the type's probability, log of the base's depth in the
    camera (at least 0.1 m)."""
    side = float(box[2] - box[0]) if box is not None else float(max(image_size))
    share = max(float(residual_px), 1e-3) / max(side, 1.0)
    depth = max(float(np.asarray(T_cam_base)[2, 3]), 0.1)
    c = float(np.mean(np.asarray(confidence, dtype=np.float64)))
    return np.array([np.log(share), _log_odds(c), _log_odds(type_probability), np.log(depth)])


def fit_error_model(features: np.ndarray, errors_m: np.ndarray, ridge: float = 1.0) -> ErrorModel:
    """The ``ErrorModel`` of answers' ``features`` (N, len(FEATURES)) and their true errors (N,) in metres: least
    squares on the log errors over standardised features, ``ridge`` times the weights' squares added."""
    X = np.asarray(features, dtype=np.float64)
    e = np.asarray(errors_m, dtype=np.float64)
    keep = np.isfinite(X).all(1) & np.isfinite(e) & (e > 0)
    X, y = X[keep], np.log(e[keep])
    if len(X) < 2 * len(FEATURES):
        raise InputError(f"an error model needs at least {2 * len(FEATURES)} answers with a known error, got {len(X)}")
    mean, scale = X.mean(0), X.std(0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    A = np.c_[(X - mean) / scale, np.ones(len(X))]
    reg = np.diag([ridge] * len(FEATURES) + [0.0])
    w = np.linalg.solve(A.T @ A + reg, A.T @ y)
    return ErrorModel(tuple(mean.tolist()), tuple(scale.tolist()), tuple(w[:-1].tolist()), float(w[-1]))
