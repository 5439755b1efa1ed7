# shapesil: `make demo` (set up and run the sample), `make test` (set up and test).
SHELL := bash
.SHELLFLAGS := -eu -o pipefail -c
.DELETE_ON_ERROR:
.DEFAULT_GOAL := help
MAKEFLAGS += --no-builtin-rules

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
OUT    := out

.PHONY: help install demo test test-fast test-installed bench sample-data config-schema three-assets docs-view3d clean

help: ## List the targets
	@grep -E '^[a-zA-Z_-]+:.*## ' $(MAKEFILE_LIST) | sed -E 's/:.*## /\t/' | awk -F'\t' '{printf "  %-12s %s\n", $$1, $$2}'

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,dask]'
	touch $@

install: $(STAMP) ## Create .venv and install shapesil with its test extras

demo: $(STAMP) ## Reconstruct the bundled sample capture and evaluate it against its truth
	$(BIN)/shapesil reconstruct sample_data/box -o $(OUT)/demo --overwrite
	$(BIN)/shapesil evaluate $(OUT)/demo/superquadric.json --truth sample_data/box/truth.json

test: $(STAMP) ## Run the whole test suite (the command CI runs), on two processes
	$(BIN)/pytest -q -n 2 --dist loadfile

WHEEL_VENV := .venv-wheel
test-installed: ## Build a wheel, install it into a fresh venv and run the README's blocks and --config there
	rm -rf dist $(WHEEL_VENV)
	$(PYTHON) -m venv $(WHEEL_VENV)
	$(WHEEL_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(WHEEL_VENV)/bin/python -m pip wheel --quiet --no-deps -w dist .
	$(WHEEL_VENV)/bin/python -m pip install --quiet "$$(ls dist/shapesil-*.whl)[test]"
	SHAPESIL_EXPECT_INSTALLED=1 $(WHEEL_VENV)/bin/python -P -m pytest -q -p no:cacheprovider tests/test_readme.py

test-fast: $(STAMP) ## Run the tests not marked slow
	$(BIN)/pytest -q -n 2 --dist loadfile -m "not slow"

bench: $(STAMP) ## Run every benchmark in bench/ (medians, ratios)
	for b in bench/bench_*.py; do echo "== $$b"; $(BIN)/python $$b; done

sample-data: $(STAMP) ## Re-render sample_data/box from sample_data/box.scene.json
	$(BIN)/shapesil simulate sample_data/box.scene.json -o sample_data/box --overwrite

config-schema: $(STAMP) ## Rebuild shapesil_cli/config.schema.json from the option declarations
	$(BIN)/python -m shapesil_cli.config_schema

# three.js for the report's 3D panel, from the npm registry at these pinned versions
THREE_VERSION   := 0.182.0
ESBUILD_VERSION := 0.27.2
ASSETS          := stages/report_assets

three-assets: ## Rebuild stages/report_assets/three.min.js (+ licence) from npm three@THREE_VERSION
	tmp=$$(mktemp -d); trap 'rm -rf "$$tmp"' EXIT; \
	cp $(ASSETS)/three-entry.js "$$tmp"/ && cd "$$tmp" && npm init -y >/dev/null && \
	npm install --no-audit --no-fund --silent three@$(THREE_VERSION) esbuild@$(ESBUILD_VERSION) && \
	./node_modules/.bin/esbuild three-entry.js --bundle --format=iife --minify --legal-comments=none \
	  --target=es2020 --log-level=warning --outfile=three.min.js \
	  --banner:js="/* three.js $(THREE_VERSION) (npm three@$(THREE_VERSION), with examples/jsm OrbitControls), bundled by esbuild $(ESBUILD_VERSION) from three-entry.js. MIT licence: LICENSE-three.txt */" && \
	cd - >/dev/null && cp "$$tmp"/three.min.js $(ASSETS)/three.min.js && cp "$$tmp"/node_modules/three/LICENSE $(ASSETS)/LICENSE-three.txt

docs-view3d: $(STAMP) ## Re-shoot docs/img/report-3d.png: the sample run's report page in headless Chromium
	$(BIN)/python docs/img/make_report_3d_picture.py $(OUT)/docs-view3d docs/img/report-3d.png

clean: ## Remove outputs and the virtual environment
	rm -rf $(OUT) $(VENV) $(WHEEL_VENV) dist *.egg-info .pytest_cache
