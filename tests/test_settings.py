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


def _model_copy(tmp_path, name="m"):
    """A model folder holding only the shipped default's model.json: enough for its settings."""
    from robloc.weights import shipped_model_dir

    folder = tmp_path / name
    folder.mkdir()
    (folder / "model.json").write_text((shipped_model_dir("default") / "model.json").read_text())
    return folder


def test_settings_changed_in_the_presets_named_and_refused_whole_when_bad(tmp_path):
    from robloc.infer.settings import changed_settings

    top = json.loads((_model_copy(tmp_path) / "model.json").read_text())
    new = changed_settings(top, {"mask_logit": 0.5, "refine.outline_weight": 2.0}, ["refined"])
    assert new["inference"]["refined"]["mask_logit"] == 0.5
    assert new["inference"]["refined"]["refine"]["outline_weight"] == 2.0
    assert new["inference"]["default"] == top["inference"]["default"]  # the other presets kept as they were
    assert new["inference"]["refined"]["gate"] == top["inference"]["refined"]["gate"]
    assert read_settings(new, "refined").mask_logit == 0.5
    with pytest.raises(InputError, match="no inference setting 'passes'"):
        changed_settings(top, {"passes": 2})
    with pytest.raises(InputError, match="no render-and-compare setting 'steps'"):
        changed_settings(top, {"refine.steps": 2}, ["refined"])
    with pytest.raises(InputError, match="preset 'default' has no render and compare"):
        changed_settings(top, {"refine.outline_weight": 2.0})
    with pytest.raises(InputError, match="close_passes must be >= 1"):
        changed_settings(top, {"close_passes": 0})
    with pytest.raises(InputError, match="wrong kind of value"):
        changed_settings(top, {"calibration_mask_tiles": "four"})
    with pytest.raises(InputError, match="no inference preset 'slow'"):
        changed_settings(top, {"mask_logit": 1.0}, ["slow"])


def test_robloc_settings_shows_changes_and_copies_a_model(tmp_path, capsys):
    from robloc.cli import main

    folder = _model_copy(tmp_path)
    text = (folder / "model.json").read_text()
    assert main(["settings", str(folder)]) == 0
    shown = capsys.readouterr().out
    assert "mask_logit" in shown and "search_below" in shown and "fitted (9 features" in shown
    assert main(["settings", str(folder), "--set", "search_below=0.2", "--preset", "fast"]) == 0
    out = capsys.readouterr().out
    assert "search_below: 0.0 -> 0.2 (fast)" in out
    saved = json.loads((folder / "model.json").read_text())["inference"]
    assert saved["fast"]["search_below"] == 0.2 and saved["default"]["search_below"] == 0.4
    text = (folder / "model.json").read_text()
    for bad in (["--set", "mask_logit=high"], ["--set", "nope=1"], ["--set", "refine.outline_weight=1"],
                ["--set", "mask_logit"], ["--fields", "mask_logit"]):  # fmt: skip
        assert main(["settings", str(folder), *bad]) == 2
        assert (folder / "model.json").read_text() == text  # refused before anything was written
    err = capsys.readouterr().err
    assert err.count("robloc: error:") == 5 and "Traceback" not in err
    # a shipped model is changed only into a copy
    assert main(["settings", "default", "--set", "mask_logit=1.0"]) == 2
    assert "--out DIR" in capsys.readouterr().err
    other = _model_copy(tmp_path, "other")
    top = json.loads((other / "model.json").read_text())
    top["inference"]["refined"]["calibration_min_iou"] = 0.7
    (other / "model.json").write_text(json.dumps(top))
    copy = tmp_path / "copy"
    args = ["settings", str(folder), "--copy-from", str(other), "--fields", "calibration_min_iou", "--out", str(copy)]
    assert main(args) == 0
    assert "calibration_min_iou: 0.5 -> 0.7 (refined)" in capsys.readouterr().out
    assert (folder / "model.json").read_text() == text  # the model kept, its copy changed
    assert read_settings(json.loads((copy / "model.json").read_text()), "refined").calibration_min_iou == 0.7
    assert main(args) == 2  # --out names a new folder
