# Set-up and the main jobs. On a fresh machine `make demo` and `make test` do all the set-up themselves.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
OUT    ?= out/demo

.PHONY: setup demo test test-fast lint format bench bench-speed photos default-finder default-chain default-close candidate-check default-chain-commands model ship-default ship-paper ablation plain-close cell look wrist type-head backbones compare paper paper-data paper-random paper-recording paper-ccnn protocols families families-axes panda-data panda ship-panda calibrate-recordings clean

# torch first, pinned: `pip install torch==2.13.0` takes the CPU build from this machine's disk; any other
# spec would download a multi-GB CUDA build. The project's own range (<=2.13.0) then keeps what is there.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[dev,ros,view,pretrained]'
	touch $@

setup: $(STAMP)

# The first command on a fresh machine: sample renders per robot, then a small free-camera test set with a seed no
# training saw, the shipped default model run on it (overlays, JSON) and its evaluation report, all in out/demo/.
demo: $(STAMP)
	$(BIN)/robloc render --robot ur3 --out $(OUT)/ur3
	$(BIN)/robloc render --robot ur5 --out $(OUT)/ur5
	$(BIN)/robloc render --robot ur10 --out $(OUT)/ur10
	$(BIN)/robloc render --robot ur5 --intrinsics examples/camera_info_1280x720.yaml --out $(OUT)/ur5_720p
	$(BIN)/robloc generate --preset freecam --frames 60 --size 512x424 --seed 2026 --out $(OUT)/freecam --overwrite
	$(BIN)/robloc dataset check $(OUT)/freecam
	$(BIN)/robloc dataset show $(OUT)/freecam --n 16 --out $(OUT)/freecam_contact_sheet.png
	$(BIN)/robloc predict $(OUT)/ur5_720p/rgb.png --intrinsics $(OUT)/ur5_720p/camera.yaml --out $(OUT)/predict
	$(BIN)/robloc predict $$(ls $(OUT)/freecam/rgb/*.jpg | head -n 6) --out $(OUT)/predict
	$(BIN)/robloc evaluate --model default --data $(OUT)/freecam --part all --out $(OUT)/report
	@echo "open $(OUT)/report/report.md (figures beside it) and the overlays in $(OUT)/predict/"

# What CI runs: every test, the slow ones included (`pytest` alone, as pyproject sets it, skips those marked slow).
test: $(STAMP)
	$(BIN)/python -m pytest -q -m "slow or not slow"

# The quick loop while editing: the tests not marked slow (the kill-anywhere runs, whole trainings and the like).
test-fast: $(STAMP)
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

# The answer's speed, every figure of docs/inference.md's "The settings and their time" and tracking table: the
# shipped default under both back ends and its speed setting, tracked video, and the median per image over three
# validation render sets (generated into $(SPEED_OUT), seeds nobody trains on, with the model's background photos;
# NO_PHOTOS=1 goes on without them). About ten minutes on two cores; run it with nothing else running.
SPEED_OUT ?= out/speed
bench-speed: $(STAMP) photos
	$(BIN)/robloc bench --model default --backend both --repeats 30
	$(BIN)/robloc bench --model default --backend onnx --repeats 30 --fast
	$(BIN)/python benchmarks/track.py --frames 300 --out $(SPEED_OUT)/track.json
	$(BIN)/robloc generate --preset freecam --frames 120 --seed 11 --workers 2 $(PHOTOS_FLAG) --out $(SPEED_OUT)/val-freecam
	$(BIN)/robloc generate --preset lab --frames 120 --seed 12 --workers 2 $(PHOTOS_FLAG) --out $(SPEED_OUT)/val-lab
	$(BIN)/robloc generate --preset workcell --frames 120 --seed 13 --workers 2 $(PHOTOS_FLAG) --out $(SPEED_OUT)/val-workcell
	$(BIN)/python benchmarks/speed_settings.py --data $(SPEED_OUT)/val-freecam $(SPEED_OUT)/val-lab \
		$(SPEED_OUT)/val-workcell --frames 120 --json $(SPEED_OUT)/settings.json \
		--variants '{"default": {}, "vote on every image": {"type_vote_below": null}, "fast": {"close_view_scales": [], "close_view_shifts": [], "search_below": 0.0}}'

# The shipped default model (src/robloc/weights/default, MODEL_CARD.md), two stages, remade from scratch by
# `make default-chain` (`make model` is the same) into $(MODEL_OUT): every step of the shipped model's history, its
# inits included, each stage training into a run folder of its own there; the candidate it ends with is
# $(MODEL_OUT)/default, and only `make ship-default` copies a candidate into src/robloc/weights/default. The finder:
# `lab` data (the free camera in a cluttered lab by day) at 256x212, trained with configs/ship/default.toml (30 min on
# a 2-core CPU with bf16), then on `workcell` frames (a tool on the flange, a second arm in the room) with camera
# effects, configs/ship/finder.toml (about 1.2 h), then with 4,000 frames drawn without the robot beside them,
# configs/ship/finder-empty.toml (about 40 min). The close look: ImageNet EfficientNet-Lite0 (`cropnet_efflite0`,
# weights from the `pretrained` extra) on 20,000 robot-centred 160x160 `workcell` crops rendered with the crop
# camera of the Kinect V2 at 512x424 and 4,000 drawn without the robot, trained with
# configs/ship/backbone-efflite0.toml for 2240 steps (1.4 h of a 2-core CPU, fp32), then on with
# configs/ship/close-efflite0.toml (1.5 h), then on 20,000 `lab` crops beside those with
# configs/ship/close-efflite0-more.toml (2.4 h; the shipped run was cut from an 8000-step schedule to this 6000-step
# one at its step 1500: the config's early_schedule remakes that), then with 3,000 hard negatives beside those (what the finder boxes in frames
# drawn without the robot, cut as the close look sees them: `robloc dataset negatives`),
# configs/ship/close-negatives.toml (43 min), then its type branch (the backbone's late blocks and type head copied
# and trained alone for the type, the rest frozen) on 8,000 `workcell` and 8,000 `lab` crops,
# configs/ship/close-type-branch.toml (38 min, fp32). Its "no robot" gate is chosen on two validation sets (seeds 11
# and 13, a fifth of their frames without the robot). Then a free-camera test set at 512x424 with a seed training
# never saw, the evaluation of both stages as `robloc predict` runs them, the labelled real photographs where they
# are (REALDEV=; never trained on), and the model folder with its card, which lists these very commands. Every step
# continues where it stopped: run it again. Every scene is rendered with the background photos (MODEL_PHOTOS): the
# recipe stops where they are missing, unless NO_PHOTOS=1 says to go on without them (another model: it warns).
# The sizes are variables, so the chain can be tried small into another folder, e.g.
#   make default-finder MODEL_OUT=/tmp/try MODEL_FRAMES=8 EMPTY_FRAMES=8 CHAIN_STEPS=2
MODEL_OUT ?= out/model
MODEL_PRESET ?= lab
MODEL_FRAMES ?= 20000
CROP_FRAMES ?= 20000
EMPTY_FRAMES ?= 4000
TEST_FRAMES ?= 1000
TEST_SIZE ?= 512x424
VAL_FRAMES ?= 300
NEG_FRAMES ?= 2000
NEG_LAB_FRAMES ?= 1000
TYPE_FRAMES ?= 8000
# CHAIN_STEPS=N: every training of the chain N steps (a try of the recipe, not the shipped schedules)
CHAIN_STEPS ?=
STEPS_FLAG = $(if $(CHAIN_STEPS),--steps $(CHAIN_STEPS))
# CLOSE_MODEL=NAME: the close look's network (robloc.model.MODELS) for its first schedule instead of its config's
# (the configs name EfficientNet-Lite0's); the shipped default's is EfficientNet-Lite1's (docs/sim-to-real.md,
# "Held-out scene families"); CLOSE_MODEL= (empty) the configs' own
CLOSE_MODEL ?= cropnet_efflite1
CLOSE_MODEL_FLAG = $(if $(CLOSE_MODEL),--model $(CLOSE_MODEL))
# CLOSE_CROP=N: the close look's crops and input N px a side (the shipped default's 160; 224 read the held-out
# families better at the same CPU time and costs a third more a pass: docs/sim-to-real.md, "Held-out scene
# families"); its first schedule takes the size (`train --input-size`), the later ones keep their init's
CLOSE_CROP ?= 160
CLOSE_SIZE_FLAG = $(if $(filter-out 160,$(CLOSE_CROP)),--input-size $(CLOSE_CROP))
MODEL_PHOTOS ?= ../shared/backgrounds/grocery
NO_PHOTOS ?=
PHOTOS_FLAG = $(if $(NO_PHOTOS),,--backgrounds $(MODEL_PHOTOS))
# the validation sets the two-stage settings are chosen on (robloc stack --gate-data; never the test set): robots with a
# fifth of their frames drawn without one, and two sets drawn without the robot that the "no robot" gate is weighed
# against (docs/geometry.md)
GATE_DATA = $(MODEL_OUT)/val-lab $(MODEL_OUT)/val-freecam $(MODEL_OUT)/val-empty-lab $(MODEL_OUT)/val-empty-freecam
REALDEV ?= ../shared/real-dev/ur10-lab
HAVE_REALDEV = $(wildcard $(REALDEV)/labels.json)
import_realdev = $(BIN)/robloc dataset import --labels $(REALDEV)/labels.json --images $(REALDEV)/images \
	--intrinsics $(REALDEV)/camera_info.yaml --out $(1) --overwrite
# A run folder $(1) with a checkpoint is resumed; one stopped before its first checkpoint is started again.
# $(2): the rest of `robloc train`'s arguments.
train_or_resume = if [ -f $(1)/model/model.json ]; then echo "$(1): trained"; \
	elif [ -f $(1)/checkpoint.safetensors ]; then $(BIN)/robloc train --out $(1) $(2) --resume; \
	else rm -rf $(1); $(BIN)/robloc train --out $(1) $(2); fi
# One step of a chain, $(1): robloc's arguments; a training step reads `train --out RUN ...` and resumes.
step = $(if $(filter train,$(word 1,$(1))),$(call train_or_resume,$(word 3,$(1)),$(wordlist 4,999,$(1))),$(BIN)/robloc $(1))

# The background photos every shipped recipe renders with: missing, they stop it (or NO_PHOTOS=1 goes on without).
photos:
ifeq ($(NO_PHOTOS),)
	@[ -d "$(MODEL_PHOTOS)" ] || { echo "make: the background photos $(MODEL_PHOTOS) are missing: the shipped models were rendered with them. Put them there, point MODEL_PHOTOS=DIR at them, or pass NO_PHOTOS=1 to go on without (a different model)" >&2; exit 2; }
else
	@echo "make: warning: NO_PHOTOS=1: scenes rendered without background photos; what trains is not the shipped recipe" >&2
endif

M = $(MODEL_OUT)
# The chain's steps, each once: run by the targets below and listed on the card (robloc model-card --chain).
# The finder, from scratch:
F1 = generate --preset $(MODEL_PRESET) --frames $(MODEL_FRAMES) --size 256x212 --seed 1 --workers 2 $(PHOTOS_FLAG) --out $(M)/data
F2 = train --out $(M)/run --data $(M)/data --config configs/ship/default.toml $(STEPS_FLAG)
F3 = generate --preset workcell --frames $(MODEL_FRAMES) --size 256x212 --seed 22 --workers 2 $(PHOTOS_FLAG) --out $(M)/cell-frames
F4 = train --out $(M)/finder2 --data $(M)/cell-frames --init $(M)/run --config configs/ship/finder.toml $(STEPS_FLAG)
F5 = generate --preset workcell --frames $(EMPTY_FRAMES) --size 256x212 --seed 24 --no-robot 1 --workers 2 $(PHOTOS_FLAG) --out $(M)/empty-frames
F6 = train --out $(M)/finder3 --data $(M)/cell-frames $(M)/empty-frames --init $(M)/finder2 --config configs/ship/finder-empty.toml $(STEPS_FLAG)
# the test set (a seed training never saw) and the finder's own model folder with its card
T1 = generate --preset freecam --frames $(TEST_FRAMES) --size $(TEST_SIZE) --seed 7 --workers 2 $(PHOTOS_FLAG) --out $(M)/test
F7 = evaluate --model $(M)/finder3 --data $(M)/test --part all --out $(M)/report-finder3
F8 = model-card --run $(M)/finder3 --report $(M)/report-finder3 --out $(M)/finder
FINDER_CHAIN = F1 F2 F3 F4 F5 F6 T1 F7 F8
# The close look, from the ImageNet weights:
C1 = generate --preset workcell --crop $(CLOSE_CROP) --frames $(CROP_FRAMES) --seed 21 --workers 2 $(PHOTOS_FLAG) --out $(M)/cell-crops
C2 = generate --preset workcell --crop $(CLOSE_CROP) --frames $(EMPTY_FRAMES) --seed 25 --no-robot 1 --workers 2 $(PHOTOS_FLAG) --out $(M)/empty-crops
C3 = train --out $(M)/close-lite-a --data $(M)/cell-crops $(M)/empty-crops --config configs/ship/backbone-efflite0.toml --steps 2240 $(STEPS_FLAG) $(CLOSE_MODEL_FLAG) $(CLOSE_SIZE_FLAG)
C4 = train --out $(M)/close-lite --data $(M)/cell-crops $(M)/empty-crops --init $(M)/close-lite-a --config configs/ship/close-efflite0.toml $(STEPS_FLAG)
C5 = generate --preset lab --crop $(CLOSE_CROP) --frames $(CROP_FRAMES) --seed 1 --workers 2 $(PHOTOS_FLAG) --out $(M)/lab-crops
C6 = train --out $(M)/close-lite-b --data $(M)/cell-crops $(M)/lab-crops $(M)/empty-crops --init $(M)/close-lite --config configs/ship/close-efflite0-more.toml $(STEPS_FLAG)
# the validation sets of the gate and the mask threshold
V1 = generate --preset lab --frames $(VAL_FRAMES) --size $(TEST_SIZE) --seed 11 --no-robot 0.2 --workers 2 $(PHOTOS_FLAG) --out $(M)/val-lab
V2 = generate --preset freecam --frames $(VAL_FRAMES) --size $(TEST_SIZE) --seed 13 --no-robot 0.2 --workers 2 $(PHOTOS_FLAG) --out $(M)/val-freecam
V3 = generate --preset lab --frames $(VAL_FRAMES) --size $(TEST_SIZE) --seed 17 --no-robot 1 --workers 2 $(PHOTOS_FLAG) --out $(M)/val-empty-lab
V4 = generate --preset freecam --frames $(VAL_FRAMES) --size $(TEST_SIZE) --seed 19 --no-robot 1 --workers 2 $(PHOTOS_FLAG) --out $(M)/val-empty-freecam
# hard negatives: what the two stages so far box in frames drawn without the robot
N1 = stack --finder $(M)/finder --close $(M)/close-lite-b --out $(M)/two-stage-b
N2 = generate --preset workcell --frames $(NEG_FRAMES) --size $(TEST_SIZE) --seed 26 --no-robot 1 --workers 2 $(PHOTOS_FLAG) --out $(M)/neg-frames-cell
N3 = generate --preset lab --frames $(NEG_LAB_FRAMES) --size $(TEST_SIZE) --seed 27 --no-robot 1 --workers 2 $(PHOTOS_FLAG) --out $(M)/neg-frames-lab
N4 = dataset negatives --model $(M)/two-stage-b --data $(M)/neg-frames-cell $(M)/neg-frames-lab --out $(M)/negatives
C7 = train --out $(M)/close-neg --data $(M)/cell-crops $(M)/lab-crops $(M)/empty-crops $(M)/negatives --init $(M)/close-lite-b --config configs/ship/close-negatives.toml $(STEPS_FLAG)
# the type branch
C8 = generate --preset workcell --crop $(CLOSE_CROP) --frames $(TYPE_FRAMES) --seed 21 --workers 2 $(PHOTOS_FLAG) --out $(M)/type-cell-crops
C9 = generate --preset lab --crop $(CLOSE_CROP) --frames $(TYPE_FRAMES) --seed 1 --workers 2 $(PHOTOS_FLAG) --out $(M)/type-lab-crops
C10 = train --out $(M)/close-branch --data $(M)/type-cell-crops $(M)/type-lab-crops --init $(M)/close-neg --config configs/ship/close-type-branch.toml $(STEPS_FLAG)
# the two stages, their gate, their evaluation and the candidate with its card
S1 = stack --finder $(M)/finder --close $(M)/close-branch --out $(M)/two-stage --gate-data $(GATE_DATA)
S2 = evaluate --model $(M)/two-stage --data $(M)/test --part all --out $(M)/report
R1 = dataset import --labels $(REALDEV)/labels.json --images $(REALDEV)/images --intrinsics $(REALDEV)/camera_info.yaml --out $(M)/realdev --overwrite
R2 = evaluate --model $(M)/two-stage --data $(M)/realdev --part all --out $(M)/report-real
REAL_CHAIN = $(if $(HAVE_REALDEV),R1 R2)
S3 = model-card --run $(M)/finder --close-run $(M)/close-branch --report $(M)/report --out $(M)/default $(if $(HAVE_REALDEV),--real-report $(M)/report-real)
CLOSE_CHAIN = C1 C2 C3 C4 C5 C6 V1 V2 V3 V4 N1 N2 N3 N4 C7 C8 C9 C10 S1 S2 $(REAL_CHAIN) S3
# the card's list (model-card --chain): every command above, in order
chain_list = $(foreach s,$(1),"robloc $(strip $($(s)))")

default-finder: $(STAMP) photos
	$(call step,$(F1))
	$(call step,$(F2))
	$(call step,$(F3))
	$(call step,$(F4))
	$(call step,$(F5))
	$(call step,$(F6))
	$(call step,$(T1))
	$(call step,$(F7))
	$(BIN)/robloc $(F8) --command "make default-finder" --chain $(call chain_list,$(FINDER_CHAIN))

# The close look's steps, as default-chain and default-close run them
define close_steps
	$(call step,$(C1))
	$(call step,$(C2))
	$(call step,$(C3))
	$(call step,$(C4))
	$(call step,$(C5))
	$(call step,$(C6))
	$(call step,$(V1))
	$(call step,$(V2))
	$(call step,$(V3))
	$(call step,$(V4))
	$(call step,$(N1))
	$(call step,$(N2))
	$(call step,$(N3))
	$(call step,$(N4))
	$(call step,$(C7))
	$(call step,$(C8))
	$(call step,$(C9))
	$(call step,$(C10))
	$(call step,$(S1))
	$(call step,$(S2))
	$(if $(HAVE_REALDEV),$(call step,$(R1)))
	$(if $(HAVE_REALDEV),$(call step,$(R2)))
endef

# The candidate's last settings, after its card: the calibration's masks as the shipped default's (chosen on the
# validation recordings, docs/ros.md: `robloc settings --copy-from`), and its error model fitted on its own
# validation renders (docs/geometry.md, "How far off an answer is"; onnxruntime's answers, its graphs written for
# that and removed after, as the shipped models' are made when first used)
define finish_candidate
	$(BIN)/robloc settings $(M)/default --copy-from $(SHIPPED) --fields calibration_mask_logit calibration_mask_tiles
	$(BIN)/robloc export --model $(M)/default
	$(BIN)/python benchmarks/error_model.py --model $(M)/default --fit $(M)/val-freecam $(M)/val-lab \
		--write $(M)/default --out $(M)/default-error-model.json
	rm -f $(M)/default/finder/model*.onnx $(M)/default/close/model*.onnx
endef

default-chain: default-finder
	$(close_steps)
	$(BIN)/robloc $(S3) --command "make default-chain" --chain $(call chain_list,$(FINDER_CHAIN) $(CLOSE_CHAIN))
	$(finish_candidate)
	@echo "the candidate: $(M)/default (its card: $(M)/default/MODEL_CARD.md); ship it with make ship-default"

# The close look's chain alone, behind a finder already made: FINDER_FROM (a model folder, the shipped default's
# finder unless told) is copied to $(M)/finder, the test set drawn, then every close-look step above; CLOSE_MODEL
# names the close look's network for its first schedule (the ones after it continue its weights), e.g.
#   make default-close MODEL_OUT=out/lite1 CLOSE_MODEL=cropnet_efflite1
# the shipped recipe on an EfficientNet-Lite1 encoder (docs/sim-to-real.md, "Held-out scene families").
FINDER_FROM ?= $(SHIPPED)/finder
default-close: $(STAMP) photos
	@[ -f "$(FINDER_FROM)/model.json" ] || { echo "make: $(FINDER_FROM) holds no finder model folder (FINDER_FROM=DIR)" >&2; exit 2; }
	[ -f $(M)/finder/model.json ] || { rm -rf $(M)/finder && mkdir -p $(M) && cp -r $(FINDER_FROM) $(M)/finder; }
	$(call step,$(T1))
	$(close_steps)
	$(BIN)/robloc $(S3) --command "make default-close$(if $(CLOSE_MODEL), CLOSE_MODEL=$(CLOSE_MODEL))" --chain $(call chain_list,T1 $(CLOSE_CHAIN))
	$(finish_candidate)
	@echo "the candidate: $(M)/default (its card: $(M)/default/MODEL_CARD.md); ship it with make ship-default SHIP_FROM=$(M)/default"

model: default-chain

# The chain's commands, one a line, as the candidate's card lists them (model.json "card" -> "chain")
default-chain-commands:
	@printf '%s\n' $(call chain_list,$(FINDER_CHAIN) $(CLOSE_CHAIN))

# Shipping is a copy, and only this: the candidate SHIP_FROM (a two-stage model folder with its card) replaces
# src/robloc/weights/default. Run `make test` after it: the shipped-model tests read their thresholds from its card.
SHIP_FROM ?= $(MODEL_OUT)/default
# Shipping a model is a copy, and only this: the model folder $(1) (with its card) replaces src/robloc/weights/$(2);
# $(3): what to run first where $(1) holds none.
ship_model = [ -f "$(1)/model.json" ] && [ -f "$(1)/MODEL_CARD.md" ] || { echo "make: $(1) holds no model folder with \
	its card: $(3)" >&2; exit 2; }; rm -rf src/robloc/weights/$(2).new && cp -r $(1) src/robloc/weights/$(2).new && \
	rm -rf src/robloc/weights/$(2) && mv src/robloc/weights/$(2).new src/robloc/weights/$(2) && \
	echo "shipped $(1) as src/robloc/weights/$(2)"
SHIP_DEFAULT_HINT = make default-chain first, or SHIP_FROM=DIR
SHIP_PAPER_HINT = make paper first (stepped motion, per-recording looks)
SHIP_PANDA_HINT = make panda first
ship-default:
	@$(call ship_model,$(SHIP_FROM),default,$(SHIP_DEFAULT_HINT))

# What the experiment targets below (wrist, type-head, backbones, paper-ccnn) start from or stack behind: the shipped
# default, by this explicit choice; SHIPPED=$(MODEL_OUT)/default takes the chain's candidate instead.
SHIPPED ?= src/robloc/weights/default

# The two-stage model's measurements beside `make model`'s report (docs/geometry.md): the close look from true
# boxes (the finder's share), the whole-frame finder alone, the two stages on the same scenes at 256x212 (crops
# upsampled from a small frame), the real photographs, robot-free windows ("no robot"), the fit against 2D and
# depth noise, and the latency per stage. Run after `make model`.
ablation: $(STAMP) photos
	$(BIN)/robloc evaluate --model $(MODEL_OUT)/two-stage --data $(MODEL_OUT)/test --part all --true-boxes \
		--out $(MODEL_OUT)/report-true-boxes
	$(BIN)/robloc generate --preset freecam --frames $(TEST_FRAMES) --size 256x212 --seed 7 --workers 2 $(PHOTOS_FLAG) \
		--out $(MODEL_OUT)/test256
	$(BIN)/robloc evaluate --model $(MODEL_OUT)/two-stage --data $(MODEL_OUT)/test256 --part all --out $(MODEL_OUT)/report-256
	$(BIN)/robloc compare $(MODEL_OUT)/report $(MODEL_OUT)/report-true-boxes $(MODEL_OUT)/report-finder3 \
		$(MODEL_OUT)/report-256 $(if $(HAVE_REALDEV),$(MODEL_OUT)/report-real) --out $(MODEL_OUT)/ablation.md
	$(BIN)/robloc generate --preset freecam --frames 500 --size $(TEST_SIZE) --seed 8 --no-robot 1 --workers 2 \
		$(PHOTOS_FLAG) --out $(MODEL_OUT)/test-empty
	$(BIN)/python benchmarks/no_robot.py --model $(MODEL_OUT)/two-stage --data $(MODEL_OUT)/test $(MODEL_OUT)/test-empty \
		$(if $(HAVE_REALDEV),$(MODEL_OUT)/realdev) --out $(MODEL_OUT)/no_robot.json
	$(BIN)/python benchmarks/fit_noise.py --data $(MODEL_OUT)/test --frames 300 --out $(MODEL_OUT)/fit_noise.json
	$(BIN)/robloc bench --model $(MODEL_OUT)/two-stage

# The Franka Panda (docs/robots.md, "The Franka Panda"): the shipped default's two stages carried over to the Panda's
# seven keypoints (`robloc train --init` on data of another robot: the layers shaped by the keypoints and robot types
# start fresh, the rest keeps its weights), on Panda `workcell` frames for the finder and `workcell` and `lab` crops
# for the close look, then stacked with its "no robot" gate chosen on Panda validation sets and tested on a
# free-camera set with a seed no step trains on (DREAM's measures in its report). About 2 hours on two cores.
# Continues where it stopped; the sizes are variables (PANDA_OUT=/tmp/p PANDA_FRAMES=8 ... CHAIN_STEPS=2 tries it).
PANDA_OUT ?= out/panda
PANDA_FRAMES ?= 6000
PANDA_CROPS ?= 10000
PANDA_LAB_CROPS ?= 5000
PANDA_TEST_FRAMES ?= 500
PANDA_VAL_FRAMES ?= 200
PANDA_RECORDING_FRAMES ?= 600
PM = $(PANDA_OUT)
PANDA_GATE = $(PM)/val-lab $(PM)/val-freecam $(PM)/val-empty-lab $(PM)/val-empty-freecam
PA1 = generate --robot panda --preset workcell --frames $(PANDA_FRAMES) --size 256x212 --seed 22 --workers 2 $(PHOTOS_FLAG) --out $(PM)/cell-frames
PA2 = generate --robot panda --preset workcell --crop 160 --frames $(PANDA_CROPS) --seed 21 --workers 2 $(PHOTOS_FLAG) --out $(PM)/cell-crops
PA3 = generate --robot panda --preset lab --crop 160 --frames $(PANDA_LAB_CROPS) --seed 1 --workers 2 $(PHOTOS_FLAG) --out $(PM)/lab-crops
PA4 = generate --robot panda --preset freecam --frames $(PANDA_TEST_FRAMES) --size $(TEST_SIZE) --seed 7 --workers 2 $(PHOTOS_FLAG) --out $(PM)/test
PA5 = generate --robot panda --preset lab --frames $(PANDA_VAL_FRAMES) --size $(TEST_SIZE) --seed 11 --no-robot 0.2 --workers 2 $(PHOTOS_FLAG) --out $(PM)/val-lab
PA6 = generate --robot panda --preset freecam --frames $(PANDA_VAL_FRAMES) --size $(TEST_SIZE) --seed 13 --no-robot 0.2 --workers 2 $(PHOTOS_FLAG) --out $(PM)/val-freecam
PA7 = generate --robot panda --preset lab --frames $(PANDA_VAL_FRAMES) --size $(TEST_SIZE) --seed 17 --no-robot 1 --workers 2 $(PHOTOS_FLAG) --out $(PM)/val-empty-lab
PA8 = generate --robot panda --preset freecam --frames $(PANDA_VAL_FRAMES) --size $(TEST_SIZE) --seed 19 --no-robot 1 --workers 2 $(PHOTOS_FLAG) --out $(PM)/val-empty-freecam
PA9 = train --out $(PM)/finder-run --data $(PM)/cell-frames --init $(SHIPPED)/finder --config configs/ship/panda-finder.toml $(STEPS_FLAG)
PA10 = evaluate --model $(PM)/finder-run --data $(PM)/test --part all --out $(PM)/report-finder
PA11 = model-card --run $(PM)/finder-run --report $(PM)/report-finder --out $(PM)/finder
PA12 = train --out $(PM)/close-run --data $(PM)/cell-crops $(PM)/lab-crops --init $(SHIPPED)/close --config configs/ship/panda-close.toml $(STEPS_FLAG)
PA13 = stack --finder $(PM)/finder --close $(PM)/close-run --out $(PM)/two-stage --gate-data $(PANDA_GATE)
PA14 = evaluate --model $(PM)/two-stage --data $(PM)/test --part all --out $(PM)/report
PA15 = model-card --run $(PM)/finder --close-run $(PM)/close-run --report $(PM)/report --out $(PM)/panda
PANDA_DATA = PA1 PA2 PA3 PA4 PA5 PA6 PA7 PA8
PANDA_CHAIN = $(PANDA_DATA) PA9 PA10 PA11 PA12 PA13 PA14 PA15
panda-data: $(STAMP) photos
	$(call step,$(PA1))
	$(call step,$(PA2))
	$(call step,$(PA3))
	$(call step,$(PA4))
	$(call step,$(PA5))
	$(call step,$(PA6))
	$(call step,$(PA7))
	$(call step,$(PA8))
panda: panda-data
	$(call step,$(PA9))
	$(call step,$(PA10))
	$(BIN)/robloc $(PA11) --command "make panda"
	$(call step,$(PA12))
	$(call step,$(PA13))
	$(call step,$(PA14))
	$(BIN)/robloc $(PA15) --command "make panda" --chain $(call chain_list,$(PANDA_CHAIN))
	$(BIN)/robloc generate --robot panda --preset recording --frames $(PANDA_RECORDING_FRAMES) --seed 9 --workers 2 \
		$(PHOTOS_FLAG) --out $(PM)/recordings
	$(BIN)/python benchmarks/calibrate_recordings.py --model $(PM)/panda --data $(PM)/recordings --robot panda \
		--images 24 --out $(PM)/calibrate.json
	@echo "the candidate: $(PM)/panda (its card: $(PM)/panda/MODEL_CARD.md); ship it with make ship-panda"
ship-panda:
	@$(call ship_model,$(PM)/panda,panda,$(SHIP_PANDA_HINT))

# `robloc calibrate` on rendered fixed-camera recordings: the `recording` preset's ten recordings (four of the UR3,
# three of the UR5 and of the UR10) at 1280x720, 30 frames each, their light drifting and people walking through,
# with a seed nobody trains on, each calibrated from the command line with the shipped default
# (benchmarks/calibrate_recordings.py); and ten more with the validation seed that calibration settings are chosen
# on (43; `make candidate-check` scores a candidate on both). A few minutes on two cores.
CAL_OUT ?= out/calibrate-recordings
CAL_MODEL ?= default
calibrate-recordings: $(STAMP) photos
	$(BIN)/robloc generate --preset recording --recordings 10 --frames 300 --size 1280x720 --seed 41 --workers 2 \
		$(PHOTOS_FLAG) --out $(CAL_OUT)/recordings-10
	$(BIN)/robloc generate --preset recording --recordings 10 --frames 300 --size 1280x720 --seed 43 --workers 2 \
		$(PHOTOS_FLAG) --out $(CAL_OUT)/val-recordings-10
	$(BIN)/python benchmarks/calibrate_recordings.py --model $(CAL_MODEL) --data $(CAL_OUT)/recordings-10 \
		--images 30 --out $(CAL_OUT)/calibrate-10.json

# Held-out scene families (docs/sim-to-real.md, "Held-out scene families"): close looks trained from the ImageNet
# weights for the same steps, on `workcell` crops of the in-family side (`--families in`), with and without
# Fourier-style mixing toward the photos (configs/experiments/close-fourier.toml) and on an EfficientNet-Lite1
# encoder (configs/experiments/close-efflite1.toml); each behind the shipped finder,
# scored from the true boxes on 1280x720 validation frames of either side (seeds no run trains on) and on real-dev,
# report only, beside the shipped default. FAM_RUNS="$(FAM_RUNS) $(FAM_CONTROL)" adds a close look trained on crops
# of every family (the control: what the held-out side reads when it is not unseen). About 25 minutes a run on two
# cores. Continues where it stopped. Needs the photos (the photos are a family).
FAM_OUT ?= out/fam
FAM_STEPS ?= 1200
FAM_CROPS ?= 10000
FAM_RUNS ?= in:configs/ship/backbone-efflite0.toml:crops-in fourier:configs/experiments/close-fourier.toml:crops-in \
	lite1:configs/experiments/close-efflite1.toml:crops-in
FAM_CONTROL = all:configs/ship/backbone-efflite0.toml:crops-all
families: $(STAMP) photos
	$(BIN)/robloc generate --preset workcell --crop 160 --frames $(FAM_CROPS) --seed 301 --families in --workers 2 \
		$(PHOTOS_FLAG) --out $(FAM_OUT)/crops-in
	$(BIN)/robloc generate --preset workcell --crop 160 --frames $(FAM_CROPS) --seed 301 --workers 2 $(PHOTOS_FLAG) \
		--out $(FAM_OUT)/crops-all
	$(BIN)/robloc generate --preset workcell --size 1280x720 --frames 150 --seed 311 --families in --workers 2 \
		$(PHOTOS_FLAG) --out $(FAM_OUT)/val-in
	$(BIN)/robloc generate --preset workcell --size 1280x720 --frames 150 --seed 313 --families held-out --workers 2 \
		$(PHOTOS_FLAG) --out $(FAM_OUT)/val-held
	$(if $(HAVE_REALDEV),$(call import_realdev,$(FAM_OUT)/realdev))
	set -e; models=""; for entry in $(FAM_RUNS); do \
		name=$${entry%%:*}; rest=$${entry#*:}; config=$${rest%%:*}; crops=$${rest#*:}; \
		$(call train_or_resume,$(FAM_OUT)/close-$$name,--data $(FAM_OUT)/$$crops --config $$config \
			--steps $(FAM_STEPS) $$([ $$name = fourier ] && echo --style-photos $(MODEL_PHOTOS))); \
		[ -f $(FAM_OUT)/two-stage-$$name/model.json ] || $(BIN)/robloc stack --finder $(SHIPPED) \
			--close $(FAM_OUT)/close-$$name --out $(FAM_OUT)/two-stage-$$name; \
		models="$$models $$name=$(FAM_OUT)/two-stage-$$name"; \
		if [ -d $(FAM_OUT)/realdev ]; then $(BIN)/robloc evaluate --model $(FAM_OUT)/two-stage-$$name \
			--data $(FAM_OUT)/realdev --part all --true-boxes --out $(FAM_OUT)/report-$$name-real; fi; \
	done; $(BIN)/python benchmarks/families_gap.py --in $(FAM_OUT)/val-in --held-out $(FAM_OUT)/val-held \
		--model $$models shipped=default --out $(FAM_OUT)/gap

# Which kind of unseen content the held-out gap comes from (docs/sim-to-real.md, "Held-out scene families"): one
# validation set per axis, holding out that axis's families alone (`--held-out-axes`, the rest drawn as on the in
# side; 150 frames at 1280x720, seed 315, about a minute each), scored from the true boxes with the close looks
# `make families` trained (FAM_AXES_MODELS: NAME=two-stage folder) beside the all-axes set. Needs `make families`'s
# validation sets and the photos.
FAM_AXES = photos support tool lighting clutter camera
FAM_AXES_MODELS ?= $(foreach r,$(FAM_RUNS),$(firstword $(subst :, ,$(r)))=$(FAM_OUT)/two-stage-$(firstword $(subst :, ,$(r)))) shipped=default
families-axes: $(STAMP) photos
	for axis in $(FAM_AXES); do \
		$(BIN)/robloc generate --preset workcell --size 1280x720 --frames 150 --seed 315 --families held-out \
			--held-out-axes $$axis --workers 2 $(PHOTOS_FLAG) --out $(FAM_OUT)/val-axis-$$axis || exit 1; done
	$(BIN)/python benchmarks/families_gap.py --in $(FAM_OUT)/val-in --held-out all=$(FAM_OUT)/val-held \
		$(foreach a,$(FAM_AXES),$(a)=$(FAM_OUT)/val-axis-$(a)) --model $(FAM_AXES_MODELS) --out $(FAM_OUT)/gap-axes

# The plain close look shipped until session 11 (docs/sim-to-real.md's rows before the pretrained backbone): 40,000
# robot-centred 160x160 crops of `lab` scenes, trained with configs/experiments/close.toml (about 1.3 h), then on with
# configs/experiments/close-more.toml (about 1.7 h), the same on 40,000 `workcell` crops (about 1.4 h), then
# configs/experiments/close-empty.toml with 8,000 crops drawn without the robot and the robot's own look changed (about 15
# min), then its depth head alone again with one depth reading per robot type, configs/experiments/close-type-depth-head.toml
# (about 6 min; docs/geometry.md, "Depth tied to the type"); behind `make model`'s finder with its own gate, scored
# on the same test set and real photographs. Run after `make model`; continues where it stopped.
PLAIN_OUT ?= out/plain
plain-close: $(STAMP) photos
	$(BIN)/robloc generate --preset lab --crop 160 --frames 40000 --seed 1 --workers 2 $(PHOTOS_FLAG) \
		--out $(PLAIN_OUT)/crops
	$(call train_or_resume,$(PLAIN_OUT)/close,--data $(PLAIN_OUT)/crops --config configs/experiments/close.toml)
	$(call train_or_resume,$(PLAIN_OUT)/close2,--data $(PLAIN_OUT)/crops --config configs/experiments/close-more.toml \
		--init $(PLAIN_OUT)/close)
	$(BIN)/robloc generate --preset workcell --crop 160 --frames 40000 --seed 21 --workers 2 $(PHOTOS_FLAG) \
		--out $(PLAIN_OUT)/cell-crops
	$(call train_or_resume,$(PLAIN_OUT)/close3,--data $(PLAIN_OUT)/cell-crops --init $(PLAIN_OUT)/close2 \
		--config configs/experiments/close-more.toml)
	$(BIN)/robloc generate --preset workcell --crop 160 --frames 8000 --seed 25 --no-robot 1 --workers 2 $(PHOTOS_FLAG) \
		--out $(PLAIN_OUT)/empty-crops
	$(call train_or_resume,$(PLAIN_OUT)/close4,--data $(PLAIN_OUT)/cell-crops $(PLAIN_OUT)/empty-crops \
		--init $(PLAIN_OUT)/close3 --config configs/experiments/close-empty.toml)
	$(call train_or_resume,$(PLAIN_OUT)/close-types,--data $(PLAIN_OUT)/cell-crops $(PLAIN_OUT)/empty-crops \
		--init $(PLAIN_OUT)/close4 --config configs/experiments/close-type-depth-head.toml)
	$(BIN)/robloc stack --finder $(MODEL_OUT)/finder --close $(PLAIN_OUT)/close-types --out $(PLAIN_OUT)/two-stage \
		--gate-data $(GATE_DATA)
	$(BIN)/robloc evaluate --model $(PLAIN_OUT)/two-stage --data $(MODEL_OUT)/test --part all --out $(PLAIN_OUT)/report
	$(if $(HAVE_REALDEV),$(BIN)/robloc evaluate --model $(PLAIN_OUT)/two-stage --data $(MODEL_OUT)/realdev --part all \
		--out $(PLAIN_OUT)/report-real)

# Sim-to-real, the scene-content row of docs/sim-to-real.md for the close look (the finder's is in `make model`):
# `make plain-close`'s close look trained on `workcell` crops (tools on the flange, another arm in the room; close3,
# before it learned "no robot"), behind the shipped finder, scored on the seed-7 free-camera test set and on the
# real photographs (REALDEV=; never trained on) beside the shipped model. Run after `make plain-close`.
CELL_OUT ?= out/cell
cell: $(STAMP)
	$(BIN)/robloc stack --finder $(MODEL_OUT)/finder --close $(PLAIN_OUT)/close3 --out $(CELL_OUT)/two-stage
	set -e; reports="$(MODEL_OUT)/report $(if $(HAVE_REALDEV),$(MODEL_OUT)/report-real) $(CELL_OUT)/report"; \
	$(BIN)/robloc evaluate --model $(CELL_OUT)/two-stage --data $(MODEL_OUT)/test --part all --out $(CELL_OUT)/report; \
	if [ -n "$(HAVE_REALDEV)" ]; then \
		$(BIN)/robloc evaluate --model $(CELL_OUT)/two-stage --data $(MODEL_OUT)/realdev --part all \
			--out $(CELL_OUT)/report-real; \
		reports="$$reports $(CELL_OUT)/report-real"; fi; \
	$(BIN)/robloc compare $$reports --out $(CELL_OUT)/table.md

# Sim-to-real, the robot-look row of docs/sim-to-real.md: the plain close look (`make plain-close`'s close2)
# trained 3000 more steps on its own crops with the robot's own brightness and tint changed on half of them
# (configs/experiments/close-look.toml), and the same without (configs/experiments/close-look-control.toml); each behind the shipped
# finder, scored on the seed-7 free-camera test set and on the real photographs (REALDEV=; never trained on) from
# the finder's and from true boxes, with benchmarks/twin_gap.py beside. About 2 x 20 min of training. Run after
# `make plain-close`; continues where it stopped.
LOOK_OUT ?= out/look
look: $(STAMP)
	set -e; for run in control robot; do \
		cfg=configs/experiments/close-look.toml; [ $$run = robot ] || cfg=configs/experiments/close-look-control.toml; \
		$(call train_or_resume,$(LOOK_OUT)/$$run,--data $(PLAIN_OUT)/crops --init $(PLAIN_OUT)/close2 --config $$cfg); \
		$(BIN)/robloc stack --finder $(MODEL_OUT)/finder --close $(LOOK_OUT)/$$run --out $(LOOK_OUT)/two-stage-$$run; \
	done
	set -e; reports=""; for run in control robot; do \
		m=$(LOOK_OUT)/two-stage-$$run; \
		$(BIN)/robloc evaluate --model $$m --data $(MODEL_OUT)/test --part all --out $(LOOK_OUT)/report-$$run; \
		reports="$$reports $(LOOK_OUT)/report-$$run"; \
		if [ -n "$(HAVE_REALDEV)" ]; then \
			$(BIN)/robloc evaluate --model $$m --data $(MODEL_OUT)/realdev --part all --out $(LOOK_OUT)/report-$$run-real; \
			$(BIN)/robloc evaluate --model $$m --data $(MODEL_OUT)/realdev --part all --true-boxes \
				--out $(LOOK_OUT)/report-$$run-real-true-boxes; \
			$(BIN)/python benchmarks/twin_gap.py --data $(MODEL_OUT)/realdev --model $$m --out $(LOOK_OUT)/twin-$$run.json; \
			reports="$$reports $(LOOK_OUT)/report-$$run-real $(LOOK_OUT)/report-$$run-real-true-boxes"; fi; \
	done; $(BIN)/robloc compare $$reports --out $(LOOK_OUT)/table.md

# The wrist pass (docs/geometry.md, "The wrist pass"; session 19, not kept): the shipped close look trained 1000 more
# steps on robot crops and crops around the robot's distal keypoints (`--crop-focus distal`) with hard negatives
# cut by the shipped model (configs/experiments/close-distal.toml, 47 min fp32 on a 2-core CPU), stacked behind the shipped
# finder with the wrist pass (`stack --distal`) and without it, scored on make model's validation sets and the
# real photographs (REALDEV=; never trained on). Run after `make model` (its validation sets); resumes.
WRIST_OUT ?= out/wrist
wrist: $(STAMP) photos
	$(BIN)/robloc generate --preset workcell --crop 160 --crop-focus distal --frames 5000 --seed 31 --workers 2 \
		$(PHOTOS_FLAG) --out $(WRIST_OUT)/cell-distal
	$(BIN)/robloc generate --preset workcell --crop 160 --frames 10000 --seed 21 --workers 2 $(PHOTOS_FLAG) \
		--out $(WRIST_OUT)/cell-crops
	$(BIN)/robloc generate --preset lab --crop 160 --crop-focus distal --frames 3000 --seed 32 --workers 2 $(PHOTOS_FLAG) \
		--out $(WRIST_OUT)/lab-distal
	$(BIN)/robloc generate --preset lab --crop 160 --frames 6000 --seed 1 --workers 2 $(PHOTOS_FLAG) --out $(WRIST_OUT)/lab-crops
	$(BIN)/robloc generate --preset workcell --crop 160 --frames 1500 --seed 25 --no-robot 1 --workers 2 $(PHOTOS_FLAG) \
		--out $(WRIST_OUT)/empty-crops
	$(BIN)/robloc generate --preset workcell --frames 1200 --size $(TEST_SIZE) --seed 26 --no-robot 1 --workers 2 \
		$(PHOTOS_FLAG) --out $(WRIST_OUT)/neg-frames-cell
	$(BIN)/robloc generate --preset lab --frames 600 --size $(TEST_SIZE) --seed 27 --no-robot 1 --workers 2 $(PHOTOS_FLAG) \
		--out $(WRIST_OUT)/neg-frames-lab
	$(BIN)/robloc dataset negatives --model $(SHIPPED) --data $(WRIST_OUT)/neg-frames-cell $(WRIST_OUT)/neg-frames-lab \
		--out $(WRIST_OUT)/negatives
	$(call train_or_resume,$(WRIST_OUT)/close,--data $(WRIST_OUT)/cell-crops $(WRIST_OUT)/lab-crops \
		$(WRIST_OUT)/cell-distal $(WRIST_OUT)/lab-distal $(WRIST_OUT)/empty-crops $(WRIST_OUT)/negatives \
		--init $(SHIPPED)/close --config configs/experiments/close-distal.toml)
	$(BIN)/robloc stack --finder $(SHIPPED) --close $(WRIST_OUT)/close --out $(WRIST_OUT)/two-stage-wrist --distal \
		--gate-data $(GATE_DATA)
	$(BIN)/robloc stack --finder $(SHIPPED) --close $(WRIST_OUT)/close --out $(WRIST_OUT)/two-stage --gate-data $(GATE_DATA)
	set -e; for m in two-stage two-stage-wrist; do for d in val-freecam val-lab $(if $(HAVE_REALDEV),realdev); do \
		$(BIN)/robloc evaluate --model $(WRIST_OUT)/$$m --data $(MODEL_OUT)/$$d --part all --out $(WRIST_OUT)/report-$$m-$$d; \
	done; done

# The type head at the keypoints (docs/geometry.md, "The type vote's shifted looks, and a type head at the
# keypoints"; session 20, not kept): the shipped close look with a second type head on the features where its
# keypoints are, trained alone (configs/experiments/close-type-head.toml, 36 min fp32 on a 2-core CPU), stacked behind the
# shipped finder and scored on make model's validation sets and the real photographs (REALDEV=; never trained on).
# Run after `make model` (its validation sets); resumes.
TYPE_OUT ?= out/type
type-head: $(STAMP) photos
	$(BIN)/robloc generate --preset workcell --crop 160 --frames 8000 --seed 21 --workers 2 $(PHOTOS_FLAG) \
		--out $(TYPE_OUT)/cell-crops
	$(BIN)/robloc generate --preset lab --crop 160 --frames 8000 --seed 1 --workers 2 $(PHOTOS_FLAG) --out $(TYPE_OUT)/lab-crops
	$(call train_or_resume,$(TYPE_OUT)/close-type,--data $(TYPE_OUT)/cell-crops $(TYPE_OUT)/lab-crops \
		--init $(SHIPPED)/close --config configs/experiments/close-type-head.toml)
	$(BIN)/robloc stack --finder $(SHIPPED) --close $(TYPE_OUT)/close-type --out $(TYPE_OUT)/two-stage --gate-data $(GATE_DATA)
	set -e; for d in val-freecam val-lab $(if $(HAVE_REALDEV),realdev); do \
		$(BIN)/robloc evaluate --model $(TYPE_OUT)/two-stage --data $(MODEL_OUT)/$$d --part all \
			--out $(TYPE_OUT)/report-$$d; \
	done

# Sim-to-real, the backbone row of docs/sim-to-real.md: the close look trained from its first step with the plain
# backbone and with the ImageNet EfficientNet-Lite0 one (configs/*/backbone-*.toml: the same data, augmentation and
# loss), each for the same 35 minutes of a 2-core CPU's time (the steps below: 58 and 34 training images/s,
# fp32 on session 11's AMD EPYC without native bf16, each measured alone over 60 steps), behind the shipped finder, "no robot" gate chosen on make model's
# validation sets, scored on the seed-7 free-camera test set and on the real photographs (REALDEV=; never trained
# on) from the finder's and from true boxes. Run after `make model` (its test and validation sets); resumes.
BACKBONE_OUT ?= out/backbones
BACKBONE_STEPS ?= plain:3800 efflite0:2240
backbones: $(STAMP) photos
	$(BIN)/robloc generate --preset workcell --crop 160 --frames 20000 --seed 21 --workers 2 $(PHOTOS_FLAG) \
		--out $(BACKBONE_OUT)/crops
	$(BIN)/robloc generate --preset workcell --crop 160 --frames 4000 --seed 25 --no-robot 1 --workers 2 $(PHOTOS_FLAG) \
		--out $(BACKBONE_OUT)/empty-crops
	$(if $(HAVE_REALDEV),$(call import_realdev,$(BACKBONE_OUT)/realdev))
	set -e; reports=""; for entry in $(BACKBONE_STEPS); do \
		b=$${entry%%:*}; steps=$${entry##*:}; \
		$(call train_or_resume,$(BACKBONE_OUT)/$$b,--data $(BACKBONE_OUT)/crops $(BACKBONE_OUT)/empty-crops \
			--config $$(ls configs/*/backbone-$$b.toml) --steps $$steps); \
		$(BIN)/robloc stack --finder $(SHIPPED) --close $(BACKBONE_OUT)/$$b --out $(BACKBONE_OUT)/two-stage-$$b \
			--gate-data $(GATE_DATA); \
		m=$(BACKBONE_OUT)/two-stage-$$b; \
		$(BIN)/robloc evaluate --model $$m --data $(MODEL_OUT)/test --part all --out $(BACKBONE_OUT)/report-$$b; \
		reports="$$reports $(BACKBONE_OUT)/report-$$b"; \
		if [ -d $(BACKBONE_OUT)/realdev ]; then \
			$(BIN)/robloc evaluate --model $$m --data $(BACKBONE_OUT)/realdev --part all \
				--out $(BACKBONE_OUT)/report-$$b-real; \
			$(BIN)/robloc evaluate --model $$m --data $(BACKBONE_OUT)/realdev --part all --true-boxes \
				--out $(BACKBONE_OUT)/report-$$b-real-true-boxes; \
			reports="$$reports $(BACKBONE_OUT)/report-$$b-real $(BACKBONE_OUT)/report-$$b-real-true-boxes"; fi; \
	done; $(BIN)/robloc compare $$reports --out $(BACKBONE_OUT)/table.md

# The free-camera protocol, side by side: each model in COMPARE_MODELS (run or model folders, or `default`) on the
# free-camera test set of `make model` (a seed training never saw) and, where REALDEV holds labelled real photos,
# on those (imported with the same ground-truth code as renders; never trained on). Raw and fitted rows.
COMPARE_MODELS ?= default
COMPARE_OUT ?= out/compare
compare: $(STAMP)
	$(if $(HAVE_REALDEV),$(call import_realdev,$(COMPARE_OUT)/realdev))
	set -e; reports=""; for m in $(COMPARE_MODELS); do \
		name=$$(echo $$m | tr '/' '_'); \
		$(BIN)/robloc evaluate --model $$m --data $(MODEL_OUT)/test --part all --out $(COMPARE_OUT)/$$name-freecam; \
		reports="$$reports $(COMPARE_OUT)/$$name-freecam"; \
		if [ -d $(COMPARE_OUT)/realdev ]; then \
			$(BIN)/robloc evaluate --model $$m --data $(COMPARE_OUT)/realdev --part all --out $(COMPARE_OUT)/$$name-real; \
			reports="$$reports $(COMPARE_OUT)/$$name-real"; fi; \
	done; $(BIN)/robloc compare $$reports --out $(COMPARE_OUT)/table.md

# A candidate default beside the shipped one (docs/training.md, "Recipes"), both scored as `robloc predict` runs them:
# on the validation renders that choose (lab seed 11, freecam seed 13: the chain's gate sets), on the card's seed-7
# test set, on real-dev (report only; whole and from the true boxes) and, where `make families` and
# `make calibrate-recordings` made them, on the held-out scene families (from the true boxes) and on fixed-camera
# recordings (validation seed 43, test seed 41; `robloc calibrate` as a user runs it). One table, check/table.md.
# Needs the chain's folder (MODEL_OUT: its test and validation sets); about 40 minutes on two cores.
CANDIDATE ?= $(MODEL_OUT)/default
CHECK_OUT ?= $(MODEL_OUT)/check
CHECK_SETS = val-lab val-freecam test
candidate-check: $(STAMP)
	@[ -f "$(CANDIDATE)/model.json" ] || { echo "make: $(CANDIDATE) holds no model folder (CANDIDATE=DIR)" >&2; exit 2; }
	$(if $(HAVE_REALDEV),$(call import_realdev,$(CHECK_OUT)/realdev))
	set -e; reports=""; for entry in shipped=$(SHIPPED) candidate=$(CANDIDATE); do \
		name=$${entry%%=*}; m=$${entry#*=}; \
		for set in $(CHECK_SETS); do [ -f $(CHECK_OUT)/$$name-$$set/metrics.json ] || $(BIN)/robloc evaluate \
			--model $$m --data $(MODEL_OUT)/$$set --part all --out $(CHECK_OUT)/$$name-$$set; \
			reports="$$reports $(CHECK_OUT)/$$name-$$set"; done; \
		if [ -d $(CHECK_OUT)/realdev ]; then for boxes in "" --true-boxes; do \
			out=$(CHECK_OUT)/$$name-real$${boxes#-}; [ -f $$out/metrics.json ] || $(BIN)/robloc evaluate --model $$m \
				--data $(CHECK_OUT)/realdev --part all $$boxes --out $$out; reports="$$reports $$out"; done; fi; \
		for rec in val-recordings-10 recordings-10; do if [ -d $(CAL_OUT)/$$rec ] && \
			[ ! -f $(CHECK_OUT)/$$name-calibrate-$$rec.json ]; then $(BIN)/python benchmarks/calibrate_recordings.py --model $$m --data $(CAL_OUT)/$$rec --images 30 \
				--out $(CHECK_OUT)/$$name-calibrate-$$rec.json; fi; done; \
	done; $(BIN)/robloc compare $$reports --out $(CHECK_OUT)/table.md
	if [ -d $(FAM_OUT)/val-held ]; then $(BIN)/python benchmarks/families_gap.py --in $(FAM_OUT)/val-in \
		--held-out all=$(FAM_OUT)/val-held $(foreach a,$(FAM_AXES),$$([ -d $(FAM_OUT)/val-axis-$(a) ] && echo \
		$(a)=$(FAM_OUT)/val-axis-$(a))) --model shipped=$(SHIPPED) candidate=$(CANDIDATE) --out $(CHECK_OUT)/families; fi

# The paper's reproduction: its nine recordings, its random 80/20 split, its schedule (8000 x 64); and the same
# schedule trained without one whole recording per robot, scored on those (about 2 x 1.1 h on a 2-core CPU, bf16);
# then the C-CNN column's family on both splits: the shipped finder and close look trained on these recordings (their
# frames and close-look crops of them) and scored the same way (about 2 x 30 min).
# Every step continues where it stopped (data generation resumes, training resumes from its last checkpoint),
# so an interrupted `make paper` is simply run again. BACKGROUNDS=DIR adds a folder of photos to the scenes.
PAPER ?= out/paper
# PAPER_MOTION: how the recordings' joints move. stepped (the default, the preset's): through nested sweeps, a frame
# after each move, as the paper describes them; sines (with its own PAPER folder, e.g. PAPER=out/paper-sines):
# every joint along an incommensurate sine, the reproduction's first reading
PAPER_MOTION ?= stepped
# the stepped reproduction's MO-CNN is the shipped `paper` model (Localiser.from_pretrained("paper")): `make paper`
# writes it with its card into $(PAPER)/model, a candidate; `make ship-paper` copies it into src/robloc/weights/paper
PAPER_SHIPPABLE = $(if $(filter stepped,$(PAPER_MOTION)),$(if $(filter-out per_recording,$(PAPER_LOOKS)),,yes))
PAPER_FRAMES ?=
# PAPER_LOOKS: empty, the preset's default (per_recording): each recording's surfaces, lights and camera effects drawn
# once, as a real lab's stay while its robot moves (docs/paper-reproduction.md, "Is it the looks?"); per_frame (with
# its own PAPER folder): drawn anew for every frame, the reproduction's earlier reading; such a run does not
# replace the shipped `paper` model.
PAPER_LOOKS ?=
PAPER_FRAMES_FLAG = $(if $(PAPER_FRAMES),--frames $(PAPER_FRAMES)) $(if $(PAPER_LOOKS),--looks $(PAPER_LOOKS))
# the C-CNN column's family: SHIPPED's two stages trained on each split (configs/ship/ccnn-*.toml; CCNN_STEPS= to change
# their length)
CCNN_STEPS ?=
CCNN_FLAGS = $(if $(CCNN_STEPS),--steps $(CCNN_STEPS))
# Its steps are targets of their own too (paper-data, paper-random, paper-recording, paper-ccnn), so a session can
# run the later ones without the first: `make paper-recording paper-ccnn PAPER=...`.
# the shipped paper model's chain, each step once: run by the targets below and listed on its card
P1 = generate --preset paper $(PAPER_FRAMES_FLAG) $(if $(PAPER_MOTION),--motion $(PAPER_MOTION)) --out $(PAPER)/data --seed 0 --workers 2 $(if $(BACKGROUNDS),--backgrounds $(BACKGROUNDS))
P2 = train --out $(PAPER)/run --data $(PAPER)/data --config configs/ship/paper.toml
P3 = evaluate --model $(PAPER)/run --data $(PAPER)/data --split random --out $(PAPER)/report-random
P4 = model-card --run $(PAPER)/run --report $(PAPER)/report-random --out $(PAPER)/model
paper-data: $(STAMP)
	$(call step,$(P1))

paper-random: paper-data
	$(call step,$(P2))
	$(call step,$(P3))

paper-recording: paper-data
	$(call train_or_resume,$(PAPER)/run-recording,--data $(PAPER)/data --config configs/ship/paper.toml --split recording)
	$(BIN)/robloc evaluate --model $(PAPER)/run-recording --data $(PAPER)/data --split recording \
		--out $(PAPER)/report-recording

paper-ccnn: paper-data
	$(BIN)/robloc generate --preset paper --crop 160 $(PAPER_FRAMES_FLAG) --motion $(PAPER_MOTION) --seed 0 --workers 2 \
		--out $(PAPER)/crops $(if $(BACKGROUNDS),--backgrounds $(BACKGROUNDS))
	set -e; for split in random recording; do \
		$(call train_or_resume,$(PAPER)/ccnn-finder-$$split,--data $(PAPER)/data --split $$split \
			--init $(SHIPPED)/finder --config configs/ship/ccnn-finder.toml $(CCNN_FLAGS)); \
		$(call train_or_resume,$(PAPER)/ccnn-close-$$split,--data $(PAPER)/crops --split $$split \
			--init $(SHIPPED)/close --config configs/ship/ccnn-close.toml $(CCNN_FLAGS)); \
		$(BIN)/robloc stack --finder $(PAPER)/ccnn-finder-$$split --close $(PAPER)/ccnn-close-$$split \
			--out $(PAPER)/ccnn-$$split; \
		$(BIN)/robloc evaluate --model $(PAPER)/ccnn-$$split --data $(PAPER)/data --split $$split \
			--out $(PAPER)/report-ccnn-$$split; \
	done

paper: paper-random paper-recording paper-ccnn
	$(BIN)/robloc compare $(PAPER)/report-random $(PAPER)/report-recording $(PAPER)/report-ccnn-random \
		$(PAPER)/report-ccnn-recording --out $(PAPER)/comparison.md
	$(if $(PAPER_SHIPPABLE),$(BIN)/robloc $(P4) --command "make paper PAPER=$(PAPER) PAPER_MOTION=$(PAPER_MOTION)" \
		--chain $(call chain_list,P1 P2 P3 P4))

# Shipping the paper model is a copy, and only this: $(PAPER)/model replaces src/robloc/weights/paper.
ship-paper:
	@$(call ship_model,$(PAPER)/model,paper,$(SHIP_PAPER_HINT))

# The three protocols side by side, for both architectures, raw and fitted (docs/evaluation.md): the paper's random
# 80/20 and its held-out recordings (`make paper`'s data), and the free camera (`make model`'s training data, scored
# on its seed-7 free-camera test set and on the real photographs where REALDEV has them). Every cell is trained with
# configs/experiments/protocols.toml; the data are made if missing and every training resumes, like `make paper`.
PROTOCOLS ?= out/protocols
ARCHS ?= mocnn kpnet
PROTOCOL_STEPS ?=
PROTOCOL_FLAGS = --config configs/experiments/protocols.toml $(if $(PROTOCOL_STEPS),--steps $(PROTOCOL_STEPS))
protocols: $(STAMP) photos
	$(BIN)/robloc generate --preset paper $(PAPER_FRAMES_FLAG) --motion $(PAPER_MOTION) --out $(PAPER)/data --seed 0 \
		--workers 2
	$(BIN)/robloc generate --preset $(MODEL_PRESET) --frames $(MODEL_FRAMES) --size 256x212 --seed 1 --workers 2 \
		$(PHOTOS_FLAG) --out $(MODEL_OUT)/data
	$(BIN)/robloc generate --preset freecam --frames $(TEST_FRAMES) --size 256x212 --seed 7 --workers 2 $(PHOTOS_FLAG) \
		--out $(MODEL_OUT)/test
	$(if $(HAVE_REALDEV),$(call import_realdev,$(PROTOCOLS)/realdev))
	set -e; reports=""; for arch in $(ARCHS); do \
		for protocol in random recording; do \
			$(call train_or_resume,$(PROTOCOLS)/$$arch-$$protocol,--data $(PAPER)/data --model $$arch \
				$(PROTOCOL_FLAGS) --split $$protocol); \
			$(BIN)/robloc evaluate --model $(PROTOCOLS)/$$arch-$$protocol --data $(PAPER)/data --split $$protocol \
				--out $(PROTOCOLS)/report-$$arch-$$protocol; \
			reports="$$reports $(PROTOCOLS)/report-$$arch-$$protocol"; \
		done; \
		$(call train_or_resume,$(PROTOCOLS)/$$arch-freecam,--data $(MODEL_OUT)/data --model $$arch \
			$(PROTOCOL_FLAGS) --split frame); \
		$(BIN)/robloc evaluate --model $(PROTOCOLS)/$$arch-freecam --data $(MODEL_OUT)/test --part all \
			--out $(PROTOCOLS)/report-$$arch-freecam; \
		reports="$$reports $(PROTOCOLS)/report-$$arch-freecam"; \
		if [ -d $(PROTOCOLS)/realdev ]; then \
			$(BIN)/robloc evaluate --model $(PROTOCOLS)/$$arch-freecam --data $(PROTOCOLS)/realdev --part all \
				--out $(PROTOCOLS)/report-$$arch-real; \
			reports="$$reports $(PROTOCOLS)/report-$$arch-real"; fi; \
	done; $(BIN)/robloc compare $$reports --out $(PROTOCOLS)/comparison.md

clean:
	rm -rf $(VENV) out .pytest_cache .ruff_cache
