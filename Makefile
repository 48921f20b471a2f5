# Two commands for a fresh machine: `make demo` and `make test`.
# Both create .venv, install the system library open3d's wheel needs (libusb-1.0-0) when it is
# missing, install raxel into the venv, then run the demo or the tests. `make test` also installs
# mrcal for the system python (python3-mrcal) when it lacks it: the interchange tests run mrcal
# itself in /usr/bin/python3, and a test that skips is not a check.

PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: demo test test-slow bench system-deps test-deps clean

demo: $(STAMP)
	$(VENV)/bin/raxel demo

# two pytest workers (pytest-xdist): the suite is mostly single-threaded, and a clean clone's
# numba compilation is spread over both cores (times in README.md, Quickstart)
test: $(STAMP) test-deps
	$(VENV)/bin/python -m pytest -q -n 2

test-slow: $(STAMP) test-deps
	$(VENV)/bin/python -m pytest -q -m slow

system-deps:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
		echo "installing libusb-1.0-0 (needed by open3d)"; \
		SUDO=$$( [ "$$(id -u)" -eq 0 ] || echo sudo ); \
		$$SUDO apt-get update -qq && $$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0; \
	fi

# mrcal for the system python (tests/test_calib_pinhole_interchange.py runs it in /usr/bin/python3);
# chromium for the pattern player's browser tests (tests/test_capture_player.py)
test-deps:
	@if ! /usr/bin/python3 -c 'import mrcal' >/dev/null 2>&1; then \
		echo "installing python3-mrcal (the mrcal interchange tests run it in /usr/bin/python3)"; \
		SUDO=$$( [ "$$(id -u)" -eq 0 ] || echo sudo ); \
		{ $$SUDO apt-get update -qq && $$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-mrcal; } \
			|| echo "WARNING: could not install python3-mrcal: the 5 mrcal interchange tests will skip" >&2; \
	fi
	@if ! command -v chromium >/dev/null 2>&1 && ! command -v chromium-browser >/dev/null 2>&1; then \
		echo "installing chromium (the pattern player's tests run it headless, tests/test_capture_player.py)"; \
		SUDO=$$( [ "$$(id -u)" -eq 0 ] || echo sudo ); \
		{ $$SUDO apt-get update -qq && $$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; } \
			|| echo "WARNING: could not install chromium: the 7 browser tests of the pattern player will skip" >&2; \
	fi

$(STAMP): pyproject.toml | system-deps
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q --upgrade pip
	$(VENV)/bin/python -m pip install -q -e '.[test]'
	touch $(STAMP)

clean:
	rm -rf $(VENV) raxel-demo .pytest_cache .hypothesis
