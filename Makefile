# Two commands on a fresh machine:  `make demo`  and  `make test`.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
EXAMPLE ?= examples/toy_orbit/images
DEMO_OUT ?= demo_out

.PHONY: demo test test-slow lint deps test-deps venv clean

# open3d needs libusb-1.0 at import time; install it if apt is available, otherwise say what is missing.
deps:
	@bash scripts/check_system_deps.sh

$(BIN)/mvs-recon: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	@touch $@

venv: deps $(BIN)/mvs-recon

# headless Chromium (report screenshot and 3D viewer tests), the npm glTF validator (GLB export test)
# and Ray (Ray executor tests); each test skips with a reason when its tool cannot be installed, and none
# of them is part of the default install
test-deps:
	@bash scripts/install_test_deps.sh
	@$(BIN)/python -c "import ray" 2>/dev/null || $(BIN)/pip install -q -e '.[ray]' \
		|| echo "mvs_pipeline: could not install ray; the Ray executor tests will be skipped" >&2

# The demo's depth maps come from MVSTER with its photometric refinement (`auto`, the default of
# `mvs-recon`); `make demo DEPTH_METHOD=planesweep` runs the classical plane sweep instead.
DEPTH_METHOD ?= auto

demo: venv
	$(BIN)/mvs-recon $(EXAMPLE) $(DEMO_OUT) --config fast --depth-method $(DEPTH_METHOD)
	@echo "Demo done: open $(DEMO_OUT)/fused/fused.ply, $(DEMO_OUT)/mesh/textured.glb and $(DEMO_OUT)/report.html"

lint: venv
	$(BIN)/ruff check mvs_pipeline tests bench scripts

test: venv test-deps
	$(BIN)/ruff check mvs_pipeline tests bench scripts
	$(BIN)/python -m pytest -q

test-slow: venv
	$(BIN)/python -m pytest -q -m slow

clean:
	rm -rf $(DEMO_OUT) .pytest_cache
