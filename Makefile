# jaxcloth: two set-up commands, `make demo` and `make test`.
# Each creates .venv when missing and installs the project into it (torch==2.13.0 first, a CPU build),
# then runs. A stamp file keeps a second call fast: the install reruns only when pyproject.toml changes.
# `make demo` needs only the plain install; `make test` installs every extra (Ray, the MJX backend),
# so that the tests of every executor and backend run. Both install the exact versions of the lock
# file for the Python in use (requirements/lock-pyX.Y.txt, as pip constraints): the published
# figures and the golden records come from that install. `make lock` regenerates the lock file from
# pyproject.toml's ranges in a fresh venv.

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PYVER := $(shell $(PYTHON) -c 'import sys; print("%d.%d" % sys.version_info[:2])')
LOCK := requirements/lock-py$(PYVER).txt
export MUJOCO_GL ?= egl
export PYTHONUNBUFFERED := 1

.PHONY: demo test test-slow bench experiments lint clean lock

TEST_STAMP := $(VENV)/.installed-test

$(LOCK):
	@echo "no lock file for Python $(PYVER) ($(LOCK)): use Python 3.11 (PYTHON=python3.11), or make one: make lock PYTHON=python$(PYVER)" >&2; exit 2

$(STAMP): pyproject.toml $(LOCK)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c $(LOCK) torch
	$(PY) -m pip install --quiet -c $(LOCK) -e .
	touch $(STAMP)

$(TEST_STAMP): $(STAMP)
	$(PY) -m pip install --quiet -c $(LOCK) -e '.[test,ray,mjx]'
	touch $(TEST_STAMP)

# A fresh venv from pyproject.toml's ranges with every extra, frozen into $(LOCK).
lock:
	rm -rf build/lock-venv && $(PYTHON) -m venv build/lock-venv
	build/lock-venv/bin/python -m pip install --quiet --upgrade pip
	build/lock-venv/bin/python -m pip install --quiet torch==2.13.0
	build/lock-venv/bin/python -m pip install --quiet '.[test,ray,mjx]'
	mkdir -p requirements
	{ echo "# jaxcloth's locked install for CPython $(PYVER) on x86-64 Linux: every package, transitive ones included."; \
	  echo "# Used as pip constraints by 'make demo', 'make test' and CI; 'make lock' regenerates it (a fresh venv from"; \
	  echo "# pyproject.toml's ranges with every extra). The published figures come from this install."; \
	  build/lock-venv/bin/python -m pip freeze --exclude jaxcloth | grep -v '^#'; } > $(LOCK).tmp
	mv $(LOCK).tmp $(LOCK)
	rm -rf build/lock-venv

demo: $(STAMP)
	$(PY) -m envs.commands.demo

test: $(TEST_STAMP)
	$(PY) -m pytest -n 2 --dist loadfile -q

test-slow: $(TEST_STAMP)
	$(PY) -m pytest -q -m slow

bench: $(TEST_STAMP)
	$(PY) experiments/bench_perception.py
	$(PY) experiments/bench_planning.py
	$(PY) experiments/bench_sim.py
	$(PY) experiments/bench_episodes.py
	$(PY) experiments/bench_stereo.py --data ../shared/data/stereo

# the paper's experiments in simulation (hours on 2 cores; each resumes where it stopped)
experiments: $(TEST_STAMP)
	$(PY) experiments/benchmark_single_wrinkle.py --out results/paper
	$(PY) experiments/highly_wrinkled_towel.py --out results/paper --sensors ideal,xtion,stereo
	$(PY) experiments/garment_types.py --out results/paper
	$(PY) experiments/grasp_success.py --out results/paper/grasping
	$(PY) experiments/sweep.py --out results/paper/sweep
	$(PY) experiments/true_flatness.py --out results/true_flatness
	$(PY) experiments/plateau.py --out results/plateau
	$(PY) experiments/tune_truth.py --out results/tune_truth

lint: $(TEST_STAMP)
	$(PY) -m pip install --quiet ruff
	$(PY) -m ruff check .

clean:
	rm -rf $(VENV) build *.egg-info
