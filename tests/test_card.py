"""A two-stage model folder as it ships: half-precision weights, a stage given by folder, and its card written and
measured again from the records (its gate, mask threshold and inference settings)."""

import json

import pytest
import torch

from robloc.errors import InputError
from robloc.evaluate import evaluate
from robloc.infer import Localiser
from robloc.infer.settings import InferenceSettings
from robloc.infer.stages import Gate
from robloc.model import load_model, save_two_stage
from robloc.train.config import TrainConfig
from robloc.train.loop import train


def test_half_precision_weights_store_the_named_layers_as_float16_and_load_as_their_rounding(two_stage, tmp_path):
    """A two-stage folder stores the close look's type branch in float16 (``HALF_PRECISION_LAYERS``); named
    layers' floats become float16, the rest and the integers keep their bytes, and ``load_model`` gives the float32
    network the float16 rounding of the trained weights."""
    from safetensors.torch import load, load_file

    from robloc.model import HALF_PRECISION_LAYERS, half_precision_weights
    from robloc.weights import record_weights

    assert HALF_PRECISION_LAYERS == ("type_blocks.", "type_branch_fc.")
    full = load_file(str(two_stage.parent / "close_sure" / "model.safetensors"))
    stored = load_file(str(two_stage / "close" / "model.safetensors"))  # the tiny close look has no type branch
    assert all(torch.equal(stored[k], v) and stored[k].dtype == v.dtype for k, v in full.items())
    folder = tmp_path / "half"
    folder.mkdir()
    (folder / "model.json").write_text((two_stage / "close" / "model.json").read_text())
    (folder / "model.safetensors").write_bytes(
        half_precision_weights(two_stage / "close" / "model.safetensors", ("heatmaps.", "mask_out."))
    )
    record_weights(folder)  # a model folder made by hand: its weights' sha256 recorded as robloc's writers do
    half = load(half_precision_weights(folder / "model.safetensors", ("heatmaps.", "mask_out.")))
    loaded = load_model(folder).state_dict()
    for k, v in full.items():
        named = k.startswith(("heatmaps.", "mask_out.")) and v.is_floating_point()
        assert half[k].dtype == (torch.float16 if named else v.dtype)  # converting twice: the same tensors
        assert loaded[k].dtype == v.dtype
        assert torch.equal(loaded[k], v.half().to(v.dtype) if named else v)
    assert any(k.startswith("heatmaps.") for k in full) and any(v.dtype == torch.int64 for v in full.values())


def test_a_stages_half_precision_layers_go_to_a_file_of_their_own_and_load_back_with_the_rest(two_stage, tmp_path):
    """``stage_weights``: the half-precision layers in model-type.safetensors (each file within the repository's
    limit), the rest in model.safetensors; both recorded, both checked, both loaded; converting again the same."""
    from safetensors.torch import load

    from robloc.model import stage_weights, write_weights
    from robloc.weights import TYPE_WEIGHTS_FILE, WEIGHTS_FILE, record_weights

    layers = ("heatmaps.", "mask_out.")
    full = load_model(two_stage / "close").state_dict()
    folder = tmp_path / "split"
    folder.mkdir()
    (folder / "model.json").write_text((two_stage / "close" / "model.json").read_text())
    files = stage_weights(two_stage / "close", layers)
    assert set(files) == {WEIGHTS_FILE, TYPE_WEIGHTS_FILE}
    assert all(k.startswith(layers) for k in load(files[TYPE_WEIGHTS_FILE]))
    assert not any(k.startswith(layers) and v.is_floating_point() for k, v in load(files[WEIGHTS_FILE]).items())
    write_weights(folder, files)
    record_weights(folder)
    assert set(json.loads((folder / "model.json").read_text())["sha256"]) == {WEIGHTS_FILE, TYPE_WEIGHTS_FILE}
    loaded = load_model(folder).state_dict()
    for k, v in full.items():
        named = k.startswith(layers) and v.is_floating_point()
        assert torch.equal(loaded[k], v.half().to(v.dtype) if named else v)
    again = stage_weights(folder, layers)  # converting again: the same tensors in the same files
    assert again.keys() == files.keys()
    for name, data in files.items():
        a, b = load(again[name]), load(data)
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) and a[k].dtype == b[k].dtype for k in a)
    write_weights(folder, stage_weights(folder, ()))  # nothing in half precision: the type file goes
    assert not (folder / TYPE_WEIGHTS_FILE).exists()
    write_weights(folder, files)
    (folder / TYPE_WEIGHTS_FILE).unlink()
    with pytest.raises(InputError, match=r"model-type\.safetensors is missing"):
        load_model(folder)
    (folder / TYPE_WEIGHTS_FILE).write_bytes(files[TYPE_WEIGHTS_FILE][:-8] + b"\x00" * 8)
    with pytest.raises(InputError, match=r"model-type\.safetensors is damaged"):
        load_model(folder)


def test_the_card_of_a_gated_model_carries_its_gate(two_stage, crops, frames, empty_frames, tmp_path):
    from robloc.pipeline.card import write_two_stage_card
    from robloc.pipeline.gate import choose_gate

    close_run = tmp_path / "close"
    cfg = TrainConfig.from_dict(dict(model="cropnet_tiny", steps=4, batch_size=4, val_every=4, checkpoint_every=4,
                                     log_every=1, augment=0.0))  # fmt: skip
    train(cfg, crops, close_run, progress=False)
    gated = tmp_path / "gated"
    save_two_stage(two_stage / "finder", two_stage / "close", gated)
    gate = choose_gate(Localiser.load(gated), [frames, empty_frames], progress=False)
    save_two_stage(two_stage / "finder", two_stage / "close", gated, extra={"gate": gate})
    evaluate(gated, frames, tmp_path / "report", part="all", progress=False, fit=False)
    out = write_two_stage_card(two_stage / "finder", close_run, tmp_path / "report", tmp_path / "shipped", "make x")
    assert json.loads((out / "model.json").read_text())["gate"] == gate
    assert "mask" not in json.loads((out / "model.json").read_text())  # none chosen: none written
    assert Localiser.load(out).settings.gate == Gate.from_json(gate)
    assert '"No robot" gate' in (out / "MODEL_CARD.md").read_text()
    # ... and its mask's threshold
    mask = {"logit": 1.5, "chosen_on": gate["chosen_on"], "robot_frames": 3, "mean_iou": {"0": 0.5, "1.5": 0.6}}
    save_two_stage(two_stage / "finder", two_stage / "close", gated, extra={"gate": gate, "mask": mask})
    evaluate(gated, frames, tmp_path / "report", part="all", progress=False, fit=False)
    out = write_two_stage_card(two_stage / "finder", close_run, tmp_path / "report", tmp_path / "shipped1", "make x")
    assert json.loads((out / "model.json").read_text())["mask"] == mask
    assert Localiser.load(out).settings.mask_logit == 1.5
    assert "mask logit above 1.5" in (out / "MODEL_CARD.md").read_text()
    # a close look trained on from a run that started from pretrained weights: its card names them and their licence
    record = json.loads((close_run / "config.json").read_text())
    (close_run / "config.json").write_text(json.dumps({**record, "pretrained": "ImageNet Weights (a-package, MIT)"}))
    later = train(cfg, crops, tmp_path / "later", init=close_run, progress=False)
    out = write_two_stage_card(two_stage / "finder", later, tmp_path / "report", tmp_path / "shipped2", "make x")
    assert "started from the weights of ImageNet Weights (a-package, MIT)" in (out / "MODEL_CARD.md").read_text()
    assert json.loads((out / "model.json").read_text())["card"]["close_pretrained"].endswith("MIT)")


def test_a_card_measured_again_after_its_runs_are_gone(two_stage, crops, frames, tmp_path, monkeypatch, request):
    """`robloc model-card --remeasure`: the evaluation sections and model.json's numbers are the new report's,
    the record of how the model was made stays, and a report of another model is refused with nothing written."""
    import shutil

    from robloc.pipeline.card import remeasure_two_stage_card, write_two_stage_card

    close_run = tmp_path / "close"
    cfg = TrainConfig.from_dict(dict(model="cropnet_tiny", steps=4, batch_size=4, val_every=4, checkpoint_every=4,
                                     log_every=1, augment=0.0))  # fmt: skip
    train(cfg, crops, close_run, init=two_stage / "close", progress=False)  # from the close look that confirms
    evaluate(two_stage, frames, tmp_path / "report", part="all", progress=False, fit=False)
    shipped = write_two_stage_card(two_stage / "finder", close_run, tmp_path / "report", tmp_path / "shipped", "make x")
    shutil.rmtree(close_run)  # the runs are gone; the folder is measured again with the fit on this time
    before = (shipped / "MODEL_CARD.md").read_text()
    made = before[: before.index("## Evaluation on unseen data")]
    evaluate(shipped, frames, tmp_path / "again", part="all", progress=False)
    remeasure_two_stage_card(shipped, tmp_path / "again")
    after = (shipped / "MODEL_CARD.md").read_text()
    metrics = json.loads((tmp_path / "again" / "metrics.json").read_text())
    assert after.startswith(made) and after != before
    assert after.rstrip().endswith(before.rstrip()[before.index("## Limits") :])
    card = json.loads((shipped / "model.json").read_text())["card"]
    assert card["evaluation"]["joint_error_cm"] == metrics["joint_error_cm"] and card["command"] == "make x"
    # a report that scored another folder: refused, nothing changed
    with pytest.raises(InputError, match="scored"):
        remeasure_two_stage_card(shipped, tmp_path / "report")
    assert (shipped / "MODEL_CARD.md").read_text() == after
    # a gate chosen again in the folder (robloc stack --model): the card's gate line says the new one
    top = json.loads((shipped / "model.json").read_text())
    gate = {**Gate(threshold=0.05).to_json(), "keep": 0.99, "chosen_on": [{"data": "frames", "preset": "tiny",
            "seed": 6}], "robot_frames": 3, "found_by_finder": 3, "confirmed": 3}  # fmt: skip
    (shipped / "model.json").write_text(json.dumps({**top, "gate": gate}))
    evaluate(shipped, frames, tmp_path / "third", part="all", progress=False, fit=False)
    remeasure_two_stage_card(shipped, tmp_path / "third")
    third = (shipped / "MODEL_CARD.md").read_text()
    assert third.count('"No robot" gate') == 1 and "mean keypoint confidence of 0.05 or more" in third
    assert third.index('"No robot" gate') < third.index("- Wall time:") < third.index("## Evaluation on unseen data")
    # the card describes the model's own settings: a default changed in code changes nothing ...
    top = json.loads((shipped / "model.json").read_text())
    now = f"with {len(top['inference']['default']['close_view_scales'])} more crop size(s)"
    assert request.getfixturevalue("other_inference_defaults") != InferenceSettings.from_json(
        top["inference"]["default"]
    )
    remeasure_two_stage_card(shipped, tmp_path / "third")
    assert now in third and (shipped / "MODEL_CARD.md").read_text() == third
    monkeypatch.undo()
    # ... the model's settings changed (more views vote on the type): its description says how it runs now
    top["inference"]["default"]["close_view_scales"] = [1.4, 1.6, 1.8, 2.0, 2.2, 2.4, 2.6]
    (shipped / "model.json").write_text(json.dumps(top))
    remeasure_two_stage_card(shipped, tmp_path / "third")
    fourth = (shipped / "MODEL_CARD.md").read_text()
    assert fourth == third.replace(now, "with 7 more crop size(s)")
    assert json.loads((shipped / "model.json").read_text())["card"]["inference"] == top["inference"]["default"]
