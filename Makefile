# Two quick-start commands: `make demo` and `make test`. Each works alone on a fresh clone:
# it creates .venv and installs the project into it first.
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed

.PHONY: demo test test-unit test-hil lint bench bench-accuracy clean help

help:
	@echo "make demo       the real pipeline: krang run --sim + the LQR over zenoh, a 20-s course"
	@echo "make test       whole suite: unit tests natively, HIL tests on vcan (UML if needed)"
	@echo "make test-unit  unit tests only";
	@echo "make test-hil   hardware-in-the-loop tests only (scripts/with-vcan)"
	@echo "make lint       ruff"
	@echo "make bench      speed benches (native), each beside its baseline"
	@echo "make bench-accuracy  Monte-Carlo estimator accuracy (about 38 min on 2 cores)"

$(STAMP): pyproject.toml
	scripts/bootstrap "$(PYTHON)" "$(VENV)"
	@touch $@

# the kernels compiled once first: the demo's three processes would otherwise each compile
# them at the same time, on a fresh machine
demo: $(STAMP)
	$(PY) scripts/warm-kernels
	$(VENV)/bin/krang demo --out demo-out

test: test-unit test-hil

# the kernels compiled once first, as for the demo: the daemon's tests start the estimator
# while the virtual Krang balances, and a first compile there (about a minute on a fresh
# clone) would leave the robot without estimates
test-unit: $(STAMP)
	$(PY) scripts/warm-kernels
	$(PY) -m pytest -m "not hil" -q --color=no

# HIL kernels are compiled for a generic x86-64 CPU and cached before the suite: a guest's
# CPU (QEMU's emulated one) differs from the host's, and would otherwise recompile every numba
# kernel, for minutes, in each test process.
HIL_ENV = NUMBA_CPU_NAME=generic

test-hil: $(STAMP)
	scripts/ensure-hil-deps
	$(HIL_ENV) $(PY) scripts/warm-kernels
	$(HIL_ENV) scripts/with-vcan -- $(PY) -m pytest -m hil -q -p no:cacheprovider --color=no

lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: $(STAMP)
	$(PY) bench/bench_model.py
	$(PY) bench/bench_can.py
	$(PY) bench/bench_ekf_speed.py
	$(PY) bench/bench_messages.py
	$(PY) bench/bench_dispatch.py
	$(PY) bench/bench_frame_schedule.py
	$(PY) bench/bench_daemon.py
	$(PY) bench/bench_replay.py --out bench-out

bench-accuracy: $(STAMP)
	$(PY) bench/bench_estimators.py --runs 50 --out bench-out

# the kernels' cache is .numba-cache/<digest of their sources> (estimator/kernel_cache.py);
# the find removes what numba kept beside the sources before that
clean:
	rm -rf $(VENV) demo-out bench-out .pytest_cache .numba-cache
	find estimator krang_hw replay -name '*.nbi' -delete -o -name '*.nbc' -delete
