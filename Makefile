# Set-up and the two commands the README opens with. Works on a fresh Debian/Ubuntu machine as root
# (or with sudo): installs libusb-1.0-0 (Open3D imports it) and chromium (the browser tests/test_report_html.py
# drives with playwright), makes .venv, installs the package with its extras.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: setup demo test lint bench

$(BIN)/mdgd: pyproject.toml
	@ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0 || \
	  ($(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq libusb-1.0-0 >/dev/null)
	@command -v chromium >/dev/null || \
	  ($(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq chromium >/dev/null)
	@[ -x $(BIN)/python ] || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[dev,baselines,scale]'
	@touch $@

setup: $(BIN)/mdgd

demo: setup
	$(BIN)/mdgd demo --out result/demo

test: setup
	OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 $(BIN)/python -m pytest -p no:dash -q

lint: setup
	$(BIN)/ruff check mdgd_pyg tests benchmarks
