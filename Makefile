# scanloc developer commands. `make serve` and `make test` are all a fresh machine needs.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_SCENE := models/.demo-scene
DEMO_MAP := models/demo
PORT ?= 8000

.PHONY: setup test test-fast lint typecheck serve demo-map bench clean openapi fuzz lock

setup: $(STAMP)

$(STAMP): pyproject.toml requirements-dev.lock
	@bash scripts/setup.sh "$(PY)" "$(VENV)"
	@touch $(STAMP)

lint: setup
	$(BIN)/ruff check core app tests bench client scripts
	$(BIN)/lint-imports

typecheck: setup
	$(BIN)/mypy

test: setup lint typecheck
	$(BIN)/pytest

# the suite without the tests marked slow (map builds, multi-second runs): ~70 s on 2 cores
test-fast: setup
	$(BIN)/pytest -m "not slow"

demo-map: setup
	@test -f $(DEMO_MAP)/map.json || ( \
	  $(BIN)/scanloc demo-scene $(DEMO_SCENE) --seed 0 && \
	  $(BIN)/scanloc build-map $(DEMO_SCENE) --out $(DEMO_MAP) --preset demo )

serve: demo-map
	@bash scripts/serve.sh "$(BIN)" "$(DEMO_SCENE)" "$(PORT)"

# re-resolve the pinned dependencies of the service (Docker) and of development (make setup)
# from pyproject.toml with pip-tools; commit both files
lock: setup
	$(BIN)/pip install -q pip-tools
	$(BIN)/pip-compile -q --strip-extras --no-emit-index-url --no-emit-find-links --generate-hashes --allow-unsafe -o requirements.lock pyproject.toml
	$(BIN)/pip-compile -q --strip-extras --no-emit-index-url --no-emit-find-links --extra dev -o requirements-dev.lock pyproject.toml

openapi: setup
	$(BIN)/python -m app.openapi_export openapi/openapi.json

# schemathesis (every check) against the real app under uvicorn on a free loopback port, with a
# tiny map built on the spot (scripts/fuzz.py): ~35 s here, schemathesis stopped (a failure)
# after 120 s
fuzz: setup
	$(BIN)/python scripts/fuzz.py

bench: demo-map
	$(BIN)/python bench/bench_localize.py $(DEMO_MAP) --scene $(DEMO_SCENE) --out bench/results/localize-demo.json

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
