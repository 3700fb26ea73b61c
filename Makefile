# gipipe: the two commands a new user needs are `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.gipipe-installed
OUT    ?= out

.PHONY: setup demo test gate gate-baseline bench oracles stages clean

setup: $(STAMP)
	@$(PY) gipipe/llvm.py --setup
	@$(PY) gipipe/browser.py --setup

# Re-install only when the package metadata changes (idempotent `make setup`).
$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

stages: setup
	$(PY) stages/build.py

GIPIPE := $(VENV)/bin/gipipe
DEMO_STAGES := stages/cornell_box.usda stages/hallway.usda stages/window_interior.usda \
	stages/forest.usda stages/wall_foot.usda stages/parallel_planes.usda

# A 16-frame shot (a camera path), sized so that its 16 frames cost less than the stills:
# 32x24, 64 spp, the low presets (raster's shadow maps at 512 px, 1 sample, and the bake's
# samples: the default preset made the shot 3.5 times the stills), no FLIP (most of the scoring
# cost; the shot's plots read relMSE and MSE). ssao and ssdo sit it out: their direct light's
# shadow pass costs about a second a render at any resolution, 3 renders a frame. --merge puts
# it in the same folder and report (its section has the per-frame error and flicker plot).
DEMO_SHOT := stages/hallway_walk.usda
DEMO_SHOT_SCORE := --frames 0:15 --backends raster,gtao,hbao,bake,probes --preset low --no-flip \
	--resolution 32x24 --spp 64
# A moving occluder in the Cornell box over 8 frames: the lightmaps re-bake every frame, the
# probes bake the static scene once and light the moving box, SSDO needs no bake.
DEMO_MOVING := stages/moving_occluder.usda
DEMO_MOVING_SCORE := --frames 0:7 --backends bake,probes,ssdo --preset low --no-flip \
	--resolution 32x24 --spp 64

# The main job: score every backend on the built-in stages and the shot, then the HTML report.
demo: setup
	$(GIPIPE) score $(DEMO_STAGES) --resolution 96x72 --spp 256 --out $(OUT)/demo
	$(GIPIPE) score $(DEMO_SHOT) $(DEMO_SHOT_SCORE) --merge --out $(OUT)/demo
	$(GIPIPE) score $(DEMO_MOVING) $(DEMO_MOVING_SCORE) --merge --out $(OUT)/demo
	$(GIPIPE) report $(OUT)/demo
	@echo "gipipe: report at $(OUT)/demo/report.html"

# The whole suite, then the metric regression gate (a change that makes an approximation
# worse fails here).
test: setup
	$(PY) -m pytest -q
	@$(MAKE) --no-print-directory gate

# The gate tests what changed: a fresh score of two built-in stages (own output and reference
# cache, nothing reused), its images against baselines/ci/ (docs/scoring.md, "The gate").
# SEED=N changes every Monte Carlo seed (`make gate SEED=3` must pass as well, on any CPU).
# 64x64 at 1024 spp: the smallest size at which the reference's pooled test sees one bounce
# fewer with another seed too (99 % power; 77 % at 64x64 / 512 spp, 2 % at 32x32 / 256 spp),
# for about half a minute more than 32x32 / 256 spp and a 0.7 MB baseline (docs/scoring.md).
SEED     ?= 0
CI_SCORE  = GIPIPE_CACHE=$(OUT)/ci/cache $(GIPIPE) score stages/wall_foot.usda \
	stages/cornell_box.usda --resolution 64x64 --spp 1024 --seed $(SEED) --out $(OUT)/ci
gate: setup
	rm -rf $(OUT)/ci
	$(CI_SCORE)
	$(GIPIPE) gate $(OUT)/ci --baseline baselines/ci --rules baselines/ci-rules.toml

# After an intended change: the one command that rewrites baselines/ci/ (commit it with the change).
gate-baseline: override SEED = 0
gate-baseline: setup
	rm -rf $(OUT)/ci
	$(CI_SCORE)
	$(GIPIPE) gate $(OUT)/ci --baseline baselines/ci --update

bench: setup
	$(PY) benchmarks/run_all.py

# The oracle tests (every tests/test_oracle_*.py: gipipe against code that shares none of it)
# with many more generated examples than `make test` runs.
.PHONY: oracles
ORACLE_EXAMPLES ?= 500
oracles: setup
	GIPIPE_ORACLE_EXAMPLES=$(ORACLE_EXAMPLES) $(PY) -m pytest -q -s tests/test_oracle_*.py

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache
