# Setup is part of every target: a fresh Debian machine with Python and pip needs nothing else.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: setup demo test bench viewer-check

$(STAMP): pyproject.toml
	@# open3d imports libusb-1.0.so.0 (Debian package libusb-1.0-0)
	@ldconfig -p | grep -q libusb-1.0.so.0 || { apt-get update -qq && apt-get install -y -qq libusb-1.0-0; }
	$(PYTHON) -m venv $(VENV)
	@# -qq: errors only. pip's -q still prints a WARNING for every package a configured index
	@# lacks (a machine's pip.conf may list local mirrors: "Location ... is ignored") and
	@# setuptools' notes on editable installs; none of them is the user's to act on.
	$(BIN)/pip install -qq --upgrade pip
	$(BIN)/pip install -qq -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/gtcapture demo

test: $(STAMP)
	$(BIN)/lint-imports
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	for b in bench/bench_*.py; do $(BIN)/python $$b; done

# The recording in a real browser (docs/viewing.md): Debian's Chromium and its driver, installed when missing.
viewer-check: $(STAMP)
	@command -v chromium >/dev/null && command -v chromedriver >/dev/null || \
		{ apt-get update -qq && apt-get install -y -qq chromium chromium-driver; }
	$(BIN)/python bench/check_viewer_browser.py --out docs/figures/viewer-trial.png
