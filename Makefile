# MonoGAE: the two commands a new user needs are `make demo` and `make test`.
# Everything runs in a virtual environment (.venv, or the active $VIRTUAL_ENV).
VENV ?= .venv
ifdef VIRTUAL_ENV
PY := $(VIRTUAL_ENV)/bin/python
else
PY := $(abspath $(VENV))/bin/python
endif
export PYTHONHASHSEED ?= 0

.PHONY: install test test-slow test-all demo demo-quick clean-demo

$(PY):
	python3 -m venv $(VENV)

install: $(PY)
	PYTHON=$(PY) bash tools/install.sh

# pytest's exit code 5 (no test collected) counts as a failure.
test: install
	@$(PY) -m pytest -q tests -m "not slow" -p no:cacheprovider; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "[test] no test was collected"; exit 1; fi; exit $$rc

# the slow tests only (CI runs them after `make test`)
test-slow: install
	@$(PY) -m pytest -q tests -m slow -p no:cacheprovider; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "[test] no test was collected"; exit 1; fi; exit $$rc

test-all: install
	@$(PY) -m pytest -q tests -p no:cacheprovider; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "[test] no test was collected"; exit 1; fi; exit $$rc

demo: install
	$(PY) tools/demo.py

demo-quick: install
	$(PY) tools/demo.py --quick
