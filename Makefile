# Setup is part of every target: a fresh Debian machine with Python needs nothing else (system packages by apt-get).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: setup demo test bench viewer-check

# The system libraries the wheels link against and no wheel bundles (soname:Debian package):
# open3d's libOpen3D needs all of these (readelf -d: NEEDED); opencv-python-headless needs none.
SYSTEM_LIBS := libusb-1.0.so.0:libusb-1.0-0 libGL.so.1:libgl1 libEGL.so.1:libegl1 libX11.so.6:libx11-6 \
               libudev.so.1:libudev1 libidn2.so.0:libidn2-0
LDCONFIG    := $(shell command -v ldconfig || echo /sbin/ldconfig)

$(STAMP): pyproject.toml
	@# the packages of the missing libraries, and python3-venv when the venv module has no ensurepip
	@missing="$$(for lib in $(SYSTEM_LIBS); do $(LDCONFIG) -p | grep -q "$${lib%%:*}" || echo "$${lib#*:}"; done; \
	            $(PYTHON) -c 'import ensurepip' 2>/dev/null || echo python3-venv)"; \
	if [ -n "$$missing" ]; then \
		echo "installing system packages:" $$missing; \
		apt-get update -qq && apt-get install -y -qq $$missing; \
	fi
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
