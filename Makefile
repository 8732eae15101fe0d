# sam4d-lite: every target works on a fresh Debian/Ubuntu machine with Python 3.11.
# `make demo` and `make test` set everything up on first use (virtual env at .venv).
PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed

.PHONY: install sysdeps browser demo test test-fast bench clean help

help:
	@echo "make demo      set up (first time) and run the main demo"
	@echo "make test      set up (first time) and run the whole test suite"
	@echo "make test-fast the suite without notebooks, browser apps, DDP and evaluate --all"
	@echo "make bench     run the benchmarks (JSON on stdout)"
	@echo "make install   only set up: system library, .venv, the project"

# open3d needs libusb-1.0 at import time.
sysdeps:
	@if ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0; then :; \
	elif [ "$$(id -u)" = "0" ]; then \
		echo "installing libusb-1.0-0 (needed by open3d)"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0; \
	else \
		echo "open3d needs the system library libusb-1.0. Run:  sudo apt-get install -y libusb-1.0-0"; \
		exit 1; \
	fi

# tests/test_apps.py screenshots the viser and meshcat apps in headless Chromium (Debian's
# `chromium`); only `make test` needs it, and those checks skip where none can be installed.
browser:
	@if command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1; then :; \
	elif [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then \
		echo "installing chromium (headless browser for the app tests)"; \
		{ apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; } \
			|| echo "could not install chromium: the browser checks of tests/test_apps.py will skip"; \
	else \
		echo "no chromium: the browser checks of tests/test_apps.py will skip (sudo apt-get install -y chromium)"; \
	fi

$(STAMP): pyproject.toml
	$(MAKE) sysdeps
	@command -v $(PY) >/dev/null || { echo "needs $(PY) (set PY=python3.x)"; exit 1; }
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# CPU build first: a plain `torch` requirement would pull a multi-GB CUDA build.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/sam4d-lite demo

test: $(STAMP) browser
	$(BIN)/python -m pytest tests

# The suite without the notebooks, the browser apps, the DDP run and evaluate --all.
test-fast: $(STAMP)
	$(BIN)/python -m pytest tests --ignore=tests/test_notebooks.py --ignore=tests/test_apps.py \
		-k "not ddp and not test_all_writes_every_table"

bench: $(STAMP)
	$(BIN)/python bench/synth.py
	$(BIN)/python bench/predictor.py
	$(BIN)/python bench/engine.py
	$(BIN)/python bench/decoder_diagnostics.py
	$(BIN)/python bench/train_step.py
	$(BIN)/python bench/fingerprint.py

clean:
	rm -rf $(VENV) out runs *.egg-info
