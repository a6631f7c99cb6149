# Set-up and the main jobs. On a fresh machine `make demo` and `make test` do all the set-up themselves.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
OUT    ?= out/demo

.PHONY: setup demo test lint format bench model compare paper clean

# torch first, pinned: `pip install torch==2.13.0` takes the CPU build from this machine's disk; any other
# spec would download a multi-GB CUDA build. The project's own range (<=2.13.0) then keeps what is there.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $@

setup: $(STAMP)

# The first command on a fresh machine: sample renders per robot, then a small free-camera test set with a seed no
# training saw, the shipped default model run on it (overlays, JSON) and its evaluation report, all in out/demo/.
demo: $(STAMP)
	$(BIN)/robloc render --robot ur3 --out $(OUT)/ur3
	$(BIN)/robloc render --robot ur5 --out $(OUT)/ur5
	$(BIN)/robloc render --robot ur10 --out $(OUT)/ur10
	$(BIN)/robloc render --robot ur5 --intrinsics examples/camera_info_1280x720.yaml --out $(OUT)/ur5_720p
	$(BIN)/robloc generate --preset freecam --frames 60 --size 256x212 --seed 2026 --out $(OUT)/freecam --overwrite
	$(BIN)/robloc dataset check $(OUT)/freecam
	$(BIN)/robloc dataset show $(OUT)/freecam --n 16 --out $(OUT)/freecam_contact_sheet.png
	$(BIN)/robloc predict $(OUT)/ur5_720p/rgb.png --intrinsics $(OUT)/ur5_720p/camera.yaml --out $(OUT)/predict
	$(BIN)/robloc predict $$(ls $(OUT)/freecam/rgb/*.jpg | head -n 6) --out $(OUT)/predict
	$(BIN)/robloc evaluate --model default --data $(OUT)/freecam --split all --out $(OUT)/report
	@echo "open $(OUT)/report/report.md (figures beside it) and the overlays in $(OUT)/predict/"

test: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

bench: $(STAMP)
	$(BIN)/python benchmarks/render_speed.py
	$(BIN)/python benchmarks/generate_speed.py
	$(BIN)/python benchmarks/train_speed.py

# The shipped default model (src/robloc/weights/default, MODEL_CARD.md): free-camera data with the background
# photos where they are (MODEL_PHOTOS=), the training in configs/default.toml (about 1 h on a 2-core CPU), a test
# set with a seed training never saw, its evaluation, and the model folder with its card.
MODEL_OUT ?= out/model
MODEL_PHOTOS ?= $(wildcard ../shared/backgrounds/grocery)
PHOTOS_FLAG = $(if $(MODEL_PHOTOS),--backgrounds $(MODEL_PHOTOS))
model: $(STAMP)
	$(BIN)/robloc generate --preset freecam --frames 20000 --size 256x212 --seed 1 --workers 2 $(PHOTOS_FLAG) \
		--out $(MODEL_OUT)/data
	rm -rf $(MODEL_OUT)/run
	$(BIN)/robloc train --data $(MODEL_OUT)/data --out $(MODEL_OUT)/run --config configs/default.toml
	$(BIN)/robloc generate --preset freecam --frames 1000 --size 256x212 --seed 7 --workers 2 $(PHOTOS_FLAG) \
		--out $(MODEL_OUT)/test
	$(BIN)/robloc evaluate --model $(MODEL_OUT)/run --data $(MODEL_OUT)/test --split all --out $(MODEL_OUT)/report
	$(BIN)/robloc model-card --run $(MODEL_OUT)/run --report $(MODEL_OUT)/report --out src/robloc/weights/default \
		--command "make model"

# The free-camera protocol, side by side: each model in COMPARE_MODELS (run or model folders, or `default`) on the
# free-camera test set of `make model` (a seed training never saw) and, where REALDEV holds labelled real photos,
# on those (imported with the same ground-truth code as renders; never trained on). Raw and fitted rows.
REALDEV ?= ../shared/real-dev/ur10-lab
COMPARE_MODELS ?= default
COMPARE_OUT ?= out/compare
compare: $(STAMP)
	$(if $(wildcard $(REALDEV)/labels.json),$(BIN)/robloc dataset import --labels $(REALDEV)/labels.json \
		--images $(REALDEV)/images --intrinsics $(REALDEV)/camera_info.yaml --out $(COMPARE_OUT)/realdev --overwrite)
	set -e; reports=""; for m in $(COMPARE_MODELS); do \
		name=$$(echo $$m | tr '/' '_'); \
		$(BIN)/robloc evaluate --model $$m --data $(MODEL_OUT)/test --split all --out $(COMPARE_OUT)/$$name-freecam; \
		reports="$$reports $(COMPARE_OUT)/$$name-freecam"; \
		if [ -d $(COMPARE_OUT)/realdev ]; then \
			$(BIN)/robloc evaluate --model $$m --data $(COMPARE_OUT)/realdev --split all --out $(COMPARE_OUT)/$$name-real; \
			reports="$$reports $(COMPARE_OUT)/$$name-real"; fi; \
	done; $(BIN)/robloc compare $$reports --out $(COMPARE_OUT)/table.md

# The paper's reproduction: its nine recordings, its random 80/20 split, its schedule (8000 x 64); and the same
# schedule trained without one whole recording per robot, scored on those. About 2 x 2.2 h on a 2-core CPU.
# Every step continues where it stopped (data generation resumes, training resumes from its last checkpoint),
# so an interrupted `make paper` is simply run again. BACKGROUNDS=DIR adds a folder of photos to the scenes.
PAPER ?= out/paper
# A run folder with a checkpoint is resumed; one stopped before its first checkpoint is started again.
train_or_resume = if [ -f $(1)/checkpoint.safetensors ]; then resume=--resume; else rm -rf $(1); resume=; fi; \
	$(BIN)/robloc train --data $(PAPER)/data --config configs/paper.toml --out $(1) $$resume
paper: $(STAMP)
	$(BIN)/robloc generate --preset paper --out $(PAPER)/data --seed 0 --workers 2 $(if $(BACKGROUNDS),--backgrounds $(BACKGROUNDS))
	$(call train_or_resume,$(PAPER)/run)
	$(BIN)/robloc evaluate --model $(PAPER)/run --data $(PAPER)/data --protocol random --out $(PAPER)/report-random
	$(call train_or_resume,$(PAPER)/run-recording) --split recording
	$(BIN)/robloc evaluate --model $(PAPER)/run-recording --data $(PAPER)/data --protocol recording \
		--out $(PAPER)/report-recording
	$(BIN)/robloc compare $(PAPER)/report-random $(PAPER)/report-recording --out $(PAPER)/comparison.md

clean:
	rm -rf $(VENV) out .pytest_cache .ruff_cache
