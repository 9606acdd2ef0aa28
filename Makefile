# Two commands do all the set-up on a fresh machine with Python 3.11: `make demo` and `make test`.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench install clean

$(BIN)/python:
	$(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# Every distribution of the repository, in editable mode (services/*/ and the rest: see README.md, "Layout").
PACKAGES := schemas services/common services/capture services/detect services/compensate services/store \
	services/view sim app
PYPROJECTS := $(addsuffix /pyproject.toml,$(PACKAGES))

$(STAMP): $(PYPROJECTS) | $(BIN)/python
	$(BIN)/python -m pip install --quiet $(foreach p,$(filter-out app,$(PACKAGES)),-e ./$(p)) -e './app[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/bridgecam demo $(DEMO_ARGS)

test: $(STAMP)
	$(BIN)/python -m pytest -q $(TEST_ARGS)

bench: $(STAMP)
	$(BIN)/python -m pip install --quiet -r bench/requirements.txt
	$(BIN)/python bench/accuracy.py
	$(BIN)/python bench/throughput.py

clean:
	rm -rf $(VENV) data build $(addsuffix /build,$(PACKAGES))
	find . -name "*.egg-info" -prune -exec rm -rf {} +
