# qpg — every target installs what it needs first, so on a fresh clone `make test` alone works.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
QPG := $(VENV)/bin/qpg

.PHONY: install lint format test claims bench demo eval demo-eval demo-eval-seeds clean

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	# torch first: the CPU build on disk; the project's torch range then pulls nothing more.
	$(VENV)/bin/pip install -q torch==2.13.0
	$(VENV)/bin/pip install -q -e '.[dev,render,align,serve,vrm]'
	# librosa's numba kernels compiled into their cache now (26 s of CPU, measured), not by the
	# first qpg command that aligns plain text or scores beats (3 s each once cached)
	$(PY) -c "import numpy as np, librosa; y = np.zeros(16000, np.float32); \
		librosa.feature.rms(y=y); librosa.onset.onset_detect(y=y, sr=16000, hop_length=160)"
	touch $@

install: $(STAMP)

lint: install
	$(VENV)/bin/ruff check src tests bench
	$(VENV)/bin/ruff format --check src tests bench

format: install
	$(VENV)/bin/ruff check --fix src tests bench
	$(VENV)/bin/ruff format src tests bench

test: lint
	$(VENV)/bin/pytest -q

# The method's claims as statistical tests on held-out demo takes (minutes; see tests/test_claims.py).
claims: install $(DEMO_DB)
	QPG_RUN_CLAIMS=1 QPG_CLAIMS_DB=$(DEMO_DB) $(VENV)/bin/pytest -q tests/test_claims.py

# --- demo: synthetic corpus -> database -> gestures for a held-out take, with a video ----------
DEMO_CORPUS := data/demo
DEMO_DB := db/demo.h5
DEMO_TAKE := $(DEMO_CORPUS)/1/1_alba_0_1_1

$(DEMO_CORPUS)/.complete: | $(STAMP)
	$(QPG) demo-corpus $(DEMO_CORPUS)
	touch $@

$(DEMO_DB): $(DEMO_CORPUS)/.complete
	$(QPG) build-db $(DEMO_CORPUS) -o $@

out/demo.bvh: $(DEMO_DB)
	$(QPG) -v match $(DEMO_TAKE).wav $(DEMO_TAKE).TextGrid --db $(DEMO_DB) -o $@ \
		--trace out/demo.json --render out/demo.mp4

demo: install out/demo.bvh
	@echo "demo: out/demo.bvh (open it in Blender), out/demo.json (why each step), out/demo.mp4"

# --- evaluation: the paper's objective table (README "Evaluation") ----------------------------
# make eval CORPUS=path/to/beat SPEAKERS=2 [SPLIT=test] [PRESET=cpu] [SPLIT_RULE=beat] -j2
# make eval CORPUS=path/to/beat_english_v2.0.0 SPEAKERS=2 SMPLX_MODEL=SMPLX_NEUTRAL_2020.npz -j2
#                           (BEAT2: split by its train_test_split.csv unless SPLIT_RULE is given)
# make demo-eval -j2        (the demo corpus at its defaults, db/demo.h5, results in out/demo/)
SPLIT ?= test
PRESET ?= cpu
# unset: build-db's default (beat; a BEAT2 folder: its csv)
SPLIT_RULE ?=
SMPLX_MODEL ?=
# SYSTEMS=a,b,... runs those; unset, every system qpg eval-plan knows (constants.SYSTEMS)
SYSTEMS ?=
EVAL_SEED ?= 0
SCORE_OPTS ?=
comma := ,
EVAL_NAME ?= $(notdir $(abspath $(CORPUS)))$(if $(SPEAKERS),-$(subst $(comma),_,$(SPEAKERS)))-$(PRESET)
EVAL_DB ?= db/$(EVAL_NAME).h5
EVAL_DIR ?= out/$(EVAL_NAME)

eval: install
	@test -n "$(CORPUS)" || { echo "error: make eval needs CORPUS=path/to/beat (e.g. make eval CORPUS=beat SPEAKERS=2)" >&2; exit 2; }
	@test -f $(EVAL_DB) || $(QPG) build-db $(CORPUS) $(if $(SPEAKERS),--speakers $(SPEAKERS)) $(if $(SPLIT_RULE),--split $(SPLIT_RULE)) $(if $(SMPLX_MODEL),--smplx-model $(SMPLX_MODEL)) --preset $(PRESET) --resume -o $(EVAL_DB)
	$(QPG) eval-plan $(EVAL_DB) $(CORPUS) --split $(SPLIT) $(if $(SYSTEMS),--systems $(SYSTEMS)) --seed $(EVAL_SEED) $(if $(SMPLX_MODEL),--smplx-model $(SMPLX_MODEL)) -d $(EVAL_DIR)
	$(MAKE) --no-print-directory -f $(EVAL_DIR)/eval.mk QPG=$(abspath $(QPG)) SCORE_OPTS='$(SCORE_OPTS)'
	@cat $(EVAL_DIR)/results.txt

demo-eval: install $(DEMO_DB)
	$(QPG) eval-plan $(DEMO_DB) $(DEMO_CORPUS) --split $(SPLIT) $(if $(SYSTEMS),--systems $(SYSTEMS)) --seed $(EVAL_SEED) -d out/demo
	$(MAKE) --no-print-directory -f out/demo/eval.mk QPG=$(abspath $(QPG)) SCORE_OPTS='$(SCORE_OPTS)'
	@cat out/demo/results.txt

# The same with several matching seeds, and their mean ± std (README "Evaluation"):
# make demo-eval-seeds -j2 [SEEDS="0 1 2 3"] [SEED_SYSTEMS=gt,full,random]
SEEDS ?= 0 1 2 3
SEED_SYSTEMS ?= gt,full,random

demo-eval-seeds: install $(DEMO_DB)
	@for s in $(SEEDS); do \
		d=out/demo-seed$$s; \
		$(QPG) eval-plan $(DEMO_DB) $(DEMO_CORPUS) --split $(SPLIT) --systems $(SEED_SYSTEMS) \
			--seed $$s -d $$d || exit 2; \
		if [ -f out/demo/fgd_extractor.h5 ] && [ ! -f $$d/fgd_extractor.h5 ]; then \
			cp out/demo/fgd_extractor.h5 $$d/; fi; \
		$(MAKE) --no-print-directory -f $$d/eval.mk QPG=$(abspath $(QPG)) SCORE_OPTS='$(SCORE_OPTS)' \
			|| exit 2; \
	done
	$(QPG) eval-summary $(foreach s,$(SEEDS),out/demo-seed$(s)) -o out/demo-seeds.json

bench: install
	$(PY) bench/bench_match.py
	$(PY) bench/bench_build.py
	$(PY) bench/bench_render.py
	$(PY) bench/bench_serve.py
	$(PY) bench/bench_decode.py

clean:
	rm -rf out build .pytest_cache .ruff_cache
