# GuideWalk-Kuavo: `make sim` runs the main job, `make test` the test suite; each sets itself up.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: setup sim test bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@command -v apt-get >/dev/null && ! dpkg -s libosmesa6 >/dev/null 2>&1 && \
		(apt-get update -qq && apt-get install -y -qq libosmesa6) || true
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q --no-deps rsl-rl-lib==5.5.1
	$(PY) -m pip install -q -e '.[dev,train]'
	touch $(STAMP)

sim: setup
	$(VENV)/bin/guidewalk-run --sim --rig lockstep --scene course --goal 5.5,0,0 --duration 45 --out runs/sim

test: setup
	$(PY) -m pytest

bench: setup
	$(PY) bench/sim_hw.py
	$(PY) bench/runtime_jitter.py --seconds 60
	$(PY) bench/teleop_flood.py --out runs/bench_flood
	$(PY) bench/leju_dds.py --hil

clean:
	rm -rf $(VENV) runs
