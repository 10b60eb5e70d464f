# One command sets up and runs the demo, one sets up and runs the tests (see README.md).
PYTHON ?= python3
PIP := $(PYTHON) -m pip
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: setup demo test bench

# open3d needs the system library libusb-1.0 at import time.
setup:
	@$(PYTHON) -c "import ctypes.util, sys; sys.exit(0 if ctypes.util.find_library('usb-1.0') else 1)" || \
		( $(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq libusb-1.0-0 libgomp1 )
	$(PIP) install -q -e '.[test]'

demo: setup
	ds-registration demo

test: setup
	$(PYTHON) -m pytest -q

bench: setup
	$(PYTHON) -m ds_registration.evaluation.bench preprocess
