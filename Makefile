# jaxcloth: two set-up commands, `make demo` and `make test`.
# Each creates .venv when missing and installs the project into it (torch==2.13.0 first, a CPU build),
# then runs. A stamp file keeps a second call fast: the install reruns only when pyproject.toml changes.
# `make demo` needs only the plain install; `make test` installs every extra (Ray, the MJX backend),
# so that the tests of every executor and backend run.

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYTHONUNBUFFERED := 1

.PHONY: demo test test-slow bench experiments lint clean

TEST_STAMP := $(VENV)/.installed-test

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e .
	touch $(STAMP)

$(TEST_STAMP): $(STAMP)
	$(PY) -m pip install --quiet -e '.[test,ray,mjx]'
	touch $(TEST_STAMP)

demo: $(STAMP)
	$(PY) -m jaxcloth.demo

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
	$(PY) experiments/grasping.py --out results/paper/grasping
	$(PY) experiments/sweep.py --out results/paper/sweep

lint: $(TEST_STAMP)
	$(PY) -m pip install --quiet ruff
	$(PY) -m ruff check .

clean:
	rm -rf $(VENV) build *.egg-info
