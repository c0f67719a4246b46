# Two quick-start commands: `make demo` and `make test`. Each works alone on a fresh clone:
# it creates .venv and installs the project into it first.
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed

.PHONY: demo test test-unit test-hil lint bench clean help

help:
	@echo "make demo       closed-loop simulation of the reference robot, with a plot"
	@echo "make test       whole suite: unit tests natively, HIL tests on vcan (UML if needed)"
	@echo "make test-unit  unit tests only";
	@echo "make test-hil   hardware-in-the-loop tests only (scripts/with-vcan)"
	@echo "make lint       ruff"
	@echo "make bench      performance benches (native)"

$(STAMP): pyproject.toml
	scripts/bootstrap "$(PYTHON)" "$(VENV)"
	@touch $@

demo: $(STAMP)
	$(VENV)/bin/krang demo --out demo-out

test: test-unit test-hil

test-unit: $(STAMP)
	$(PY) -m pytest -m "not hil" -q

test-hil: $(STAMP)
	scripts/ensure-hil-deps
	scripts/with-vcan -- $(PY) -m pytest -m hil -q -p no:cacheprovider

lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: $(STAMP)
	for b in bench/*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) demo-out .pytest_cache
