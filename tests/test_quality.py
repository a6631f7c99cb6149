"""How far off an answer says it is: the error model's features, its fit, its refusals, and the answers that carry
it."""

import json

import numpy as np
import pytest

from robloc.errors import InputError
from robloc.infer.quality import FEATURES, ErrorModel, answer_features, fit_error_model
from robloc.infer.settings import InferenceSettings


def test_an_answers_features_are_its_residual_share_confidences_and_depth():
    T = np.eye(4)
    T[2, 3] = 2.0
    box = np.array([10.0, 20.0, 210.0, 220.0])
    x = answer_features(2.0, box, (640, 480), np.array([0.5, 0.5, 0.5]), 0.9, T)
    np.testing.assert_allclose(x, [np.log(0.01), 0.0, np.log(9.0), np.log(2.0)])
    # no crop (a one-network model): the image's longer side
    assert answer_features(2.0, None, (400, 200), np.full(3, 0.5), 0.9, T)[0] == pytest.approx(np.log(0.005))
    T[2, 3] = -1.0  # a depth behind the camera or a perfect fit do not give infinities
    assert np.isfinite(answer_features(0.0, box, (640, 480), np.ones(3), 1.0, T)).all()


def test_the_fit_finds_the_log_linear_model_behind_the_errors_and_orders_answers_by_it():
    rng = np.random.default_rng(3)
    X = rng.normal(0.0, [1.0, 2.0, 0.5, 0.3], (400, len(FEATURES)))
    truth = np.array([0.4, -0.2, -0.5, 1.0])
    errors = np.exp(-2.0 + X @ truth + rng.normal(0, 0.05, len(X)))
    model = fit_error_model(X, errors, ridge=0.0)
    np.testing.assert_allclose(np.array(model.weights) / np.array(model.scale), truth, atol=0.03)
    expected = np.array([model.expected_error_m(x) for x in X])
    np.testing.assert_allclose(expected / errors, 1.0, atol=0.2)
    # the ridge shrinks the weights toward none; the mean error stays
    shrunk = fit_error_model(X, errors, ridge=1e4)
    assert np.abs(shrunk.weights).sum() < 0.2 * np.abs(model.weights).sum()
    with pytest.raises(InputError, match="at least 8 answers"):
        fit_error_model(X[:5], errors[:5])


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"weights": (1.0, 2.0)}, "needs 4 means"),
        ({"scale": (1.0, 0.0, 1.0, 1.0)}, "scales must be numbers > 0"),
        ({"bias": float("nan")}, "finite"),
        ({"features": ("a", "b", "c", "d")}, "must read the features"),
    ],
)
def test_a_bad_error_model_is_refused_in_one_line(changes, message):
    good = {"mean": (0.0,) * 4, "scale": (1.0,) * 4, "weights": (0.1,) * 4, "bias": -2.0}
    with pytest.raises(InputError, match=message):
        ErrorModel(**{**good, **changes})


def test_the_error_model_is_a_setting_saved_with_the_model_as_plain_json():
    model = ErrorModel((0.1, 0.2, 0.3, 0.4), (1.0, 2.0, 3.0, 4.0), (0.5, -0.1, -0.2, 0.3), -1.6)
    s = InferenceSettings(error_model=model)
    back = InferenceSettings.from_json(json.loads(json.dumps(s.to_json())))
    assert back == s and isinstance(back.error_model, ErrorModel)
    assert InferenceSettings.from_json({}).error_model is None  # a model saved before it: no estimate
    with pytest.raises(InputError, match="unknown to this robloc"):
        InferenceSettings.from_json({"error_model": {**s.to_json()["error_model"], "colour": 1}})


def test_evaluate_reports_how_well_the_expected_errors_order_the_answers():
    from types import SimpleNamespace

    from robloc.evaluate.report import _expected_error_metrics

    truth = np.array([0.10, 0.30, 0.50, 0.20, 0.9])
    fitted = SimpleNamespace(expected_error=np.array([0.1, 0.2, 0.4, np.nan, 0.3]))  # the last 3x too low
    x = _expected_error_metrics(fitted, truth)["expected_error"]
    assert x["rank_correlation"] == pytest.approx(0.8)  # one pair out of order, where there is an expected error
    assert x["true_over_expected_median"] == pytest.approx(1.375) and x["within_2x"] == pytest.approx(0.75)
    fitted.expected_error[-1] = 0.6
    assert _expected_error_metrics(fitted, truth)["expected_error"]["rank_correlation"] == pytest.approx(1.0)
    assert _expected_error_metrics(SimpleNamespace(expected_error=np.full(5, np.nan)), truth) == {}
