# One-command entry points for a fresh machine. Each creates/uses the local venv in .venv.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup chromium demo test test-slow test-all test-fast typecheck test-floors bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# CPU build of torch first (a bare torch requirement would pull a multi-GB CUDA build).
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/python -m pip install -q "torch==2.13.0"
	$(BIN)/python -m pip install -q -e ".[test]"
	touch $(STAMP)

setup: $(STAMP) chromium

# Debian's headless Chromium, for the web viewer's screenshot test (tests/fmnet/reconstruct/test_view.py). Idempotent:
# nothing when a chromium is on PATH; apt-get only when it exists and we are root (CI); elsewhere the test skips.
chromium:
	@if command -v chromium-headless-shell >/dev/null 2>&1 || command -v chromium >/dev/null 2>&1; then :; \
	elif command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
			chromium-headless-shell; \
	else echo "no chromium and no root apt-get: the viewer's screenshot test will skip"; fi

demo: $(STAMP)
	$(BIN)/fmd demo --out demo_out

test: $(STAMP) chromium
	# the suite without the slow group (the ONNX export's tests, the cost-volume memory profile: pyproject's
	# addopts leaves them out); make test-slow runs those, make test-all everything in one call; CI runs
	# make test, then make test-slow. The type check (make typecheck: about 13 s of one core in a fresh clone,
	# no mypy cache) runs beside the suite's two workers instead of before them; either failing fails the target.
	@out=$$(mktemp); $(BIN)/python -m mypy > $$out 2>&1 & pid=$$!; \
	$(BIN)/python -m pytest -q -n 2 --dist worksteal --durations=15; rc=$$?; \
	wait $$pid; mrc=$$?; echo "mypy (make typecheck):"; cat $$out; rm -f $$out; \
	test $$rc -eq 0 && test $$mrc -eq 0

# the slow group alone: the tests of the one shared ONNX export (tests/fmnet/conftest.py), the CLI's own export,
# the cost-volume memory profile, the viewer's headless-Chromium screenshot, the kill-and-resume training run, two
# reconstruction runs and the one-pair overfit (each 5-20 s); --dist loadgroup: one worker takes the export's
# tests (their xdist_group), the other the rest
test-slow: $(STAMP) chromium
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup -m slow --durations=10

# everything in one pytest call, the slow group beside the others
test-all: $(STAMP) chromium typecheck
	$(BIN)/python -m pytest -q -n 2 --dist worksteal -m "slow or not slow" --durations=15

# the suite without the slow group and without the type check (what a change's author runs between edits)
test-fast: $(STAMP) chromium
	$(BIN)/python -m pytest -q -n 2 --dist worksteal --durations=15

# fmgeo's types, strict (it ships py.typed), and its overloads as a user sees them: [tool.mypy] in pyproject.toml.
typecheck: $(STAMP)
	$(BIN)/python -m mypy

# The lowest releases pyproject.toml declares (.ci/floors.txt), in their own venv, and the suite on them.
FLOORS := .venv-floors
test-floors:
	test -x $(FLOORS)/bin/python || $(PY) -m venv $(FLOORS)
	$(FLOORS)/bin/python -m pip install -q --upgrade pip
	$(FLOORS)/bin/python -m pip install -q -r .ci/floors.txt
	$(FLOORS)/bin/python -m pip install -q --no-deps -e .
	# the export extra is left out: onnxruntime's releases before 1.32 lack float64 kernels the exported pose
	# solve uses (Cos, ReduceL2), and 1.32 needs numpy 2, which OpenCV 4.8 does not load; its tests skip here and
	# run in .venv (make test) at the declared export floors
	$(FLOORS)/bin/python -m pip install -q pytest hypothesis pytest-xdist
	$(FLOORS)/bin/python -m pip check
	$(FLOORS)/bin/python -m pytest -q -n 2 --dist worksteal

bench: $(STAMP)
	$(BIN)/python bench/network.py

clean:
	rm -rf $(VENV) $(FLOORS) demo_out
