# Two commands do all the set-up on a fresh machine with Python 3.11: `make demo` and `make test`.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench install clean

$(BIN)/python:
	$(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# Every distribution of the repository (schemas/, services/*/, sim/, app/: README.md, "Layout"), editable,
# with the test extras; deploy/install.py follows their dependencies on each other to their folders.
PYPROJECTS := $(wildcard schemas/pyproject.toml services/*/pyproject.toml sim/pyproject.toml app/pyproject.toml)

$(STAMP): $(PYPROJECTS) deploy/install.py deploy/precompile.py | $(BIN)/python
	$(BIN)/python deploy/install.py --editable 'bridgecam[test]' --quiet
	$(BIN)/python deploy/precompile.py
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/bridgecam demo $(DEMO_ARGS)

# the browser check of the rerun view (tests/test_demo_notify.py) needs Debian's chromium: installed here when it
# is missing (CI runs as root; elsewhere through sudo)
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

test: $(STAMP)
	@command -v chromium >/dev/null || { $(SUDO) apt-get update -qq && \
		DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq --no-install-recommends chromium; }
	$(BIN)/python -m pytest -q --durations=25 $(TEST_ARGS)

bench: $(STAMP)
	$(BIN)/python -m pip install --quiet -r bench/requirements.txt
	$(BIN)/python bench/accuracy.py
	$(BIN)/python bench/throughput.py

clean:
	rm -rf $(VENV) data build $(patsubst %/pyproject.toml,%/build,$(PYPROJECTS))
	find . -name "*.egg-info" -prune -exec rm -rf {} +
