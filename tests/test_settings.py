"""Inference settings saved with the model: one frozen dataclass, plain JSON, read back whole, refused when bad."""

import json
from dataclasses import fields

import pytest

from robloc.errors import InputError
from robloc.infer.settings import ABSENT_MEANS, PRESETS, InferenceSettings, read_settings, saved_presets, with_settings
from robloc.infer.stages import Gate
from robloc.refine import RefineSettings


def test_settings_go_through_plain_json_and_come_back_equal():
    gate, refine = Gate(threshold=0.3, min_mask_share=0.02), RefineSettings(sweep_steps=(0.2,))
    s = InferenceSettings(close_view_scales=(1.2, 2.0), search_tiles=((0.5, 3),), distal_pass=True, gate=gate,
                          refine=refine)  # fmt: skip
    text = json.dumps(s.to_json())
    back = InferenceSettings.from_json(json.loads(text))
    assert back == s and isinstance(back.search_tiles[0], tuple) and isinstance(back.refine, RefineSettings)
    assert set(json.loads(text)) == {f.name for f in fields(InferenceSettings)}
    # a field missing: today's default, or what its absence meant before it existed (ABSENT_MEANS)
    assert InferenceSettings.from_json({}) == InferenceSettings(**ABSENT_MEANS)
    assert InferenceSettings.from_json({}).type_vote_below is None  # saved before the vote could be skipped
    assert InferenceSettings().type_vote_below == 0.9  # a model made today skips it where the type is sure
    assert InferenceSettings.from_json({}).fit_iterations == 30  # saved before: the fit's every step
    assert InferenceSettings().fit_iterations == 10


def test_the_presets_are_made_from_the_default_and_saved_whole():
    base = InferenceSettings(mask_logit=1.5)
    saved = saved_presets(base)
    assert set(saved) == set(PRESETS)
    fast, refined = (InferenceSettings.from_json(saved[p]) for p in ("fast", "refined"))
    assert fast.close_view_scales == fast.close_view_shifts == () and fast.search_below == 0.0
    assert fast.mask_logit == refined.mask_logit == 1.5  # the model's own choices go with every preset
    assert refined.refine == RefineSettings() and refined.grow_tries == 2
    assert refined.type_vote_below is None  # the surer path votes on every image
    assert refined.fit_iterations == 30  # ... and its fit takes every step
    assert InferenceSettings.from_json(saved["default"]) == base


def test_a_model_json_from_before_settings_reads_its_gate_mask_and_wrist_flag():
    gate = Gate(threshold=0.2).to_json()
    old = {"format": "robloc-model", "stages": {}, "gate": gate, "mask": {"logit": 1.0}, "distal_pass": True}
    s = read_settings(old)
    assert s.gate == Gate(threshold=0.2) and s.mask_logit == 1.0 and s.distal_pass
    assert s.type_vote_below is None  # it answers as it did when it was saved
    assert read_settings(old, "fast").search_below == 0.0
    new = with_settings(old, close_passes=3)
    assert all(read_settings(new, p).close_passes == 3 for p in PRESETS)
    assert read_settings(new) == s.configured(close_passes=3)


@pytest.mark.parametrize(
    ("saved", "message"),
    [
        ({"close_passes": 0}, "close_passes must be >= 1"),
        ({"box_scale": -1.0}, "box_scale must be a number > 0"),
        ({"close_passes": "two"}, "wrong kind of value"),
        ({"close_passes": 2.5}, "wrong kind of value"),
        ({"distal_pass": 1}, "wrong kind of value"),
        ({"search_tiles": [[0.5]]}, "wrong kind of value"),
        ({"colour": "red"}, "unknown to this robloc"),
        ({"refine": {"depth_scales": []}}, "depth_scales must be positive"),
        ({"refine": {"speed": 1}}, "unknown to this robloc"),
        ({"mask_logit": None}, "may not be null"),
        ({"type_vote_below": 1.5}, "type_vote_below must be in"),
        ({"calibration_min_iou": 1.5}, "calibration_min_iou must be in"),
        ({"calibration_silhouette_sigma_scale": 0.0}, "calibration_silhouette_sigma_scale must be a number > 0"),
    ],
)
def test_bad_saved_settings_are_refused_in_one_line(saved, message):
    with pytest.raises(InputError, match=message):
        InferenceSettings.from_json(saved)


def test_a_setting_changed_by_name_and_an_unknown_name_refused():
    s = InferenceSettings().configured(search_below=0.0)
    assert s.search_below == 0.0 and s != InferenceSettings()
    with pytest.raises(InputError, match="no inference setting 'passes'"):
        s.configured(passes=3)
    with pytest.raises(InputError, match="no inference preset"):
        s.preset("slow")
    with pytest.raises(InputError, match="no preset 'fast'"):
        read_settings({"inference": {"default": {}}}, "fast")
