# Two commands on a fresh machine:  `make demo` (set up, then run the main job)  and  `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

setup: $(STAMP)

# The main job on its built-in default. It grows with the project: today the robot models,
# the dynamics check against MuJoCo and the dynamics benchmark.
demo: setup
	$(BIN)/dmpc robots
	$(BIN)/dmpc check ur5e --json runs/demo/check_ur5e.json
	$(BIN)/dmpc bench dynamics --json runs/demo/bench_dynamics.json

test: setup
	bash scripts/test.sh

bench: setup
	$(BIN)/dmpc bench dynamics --json runs/bench/dynamics.json

clean:
	rm -rf $(VENV) runs .pytest_cache
