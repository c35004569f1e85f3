# Two commands on a fresh machine:  `make demo` (set up, then run the main job)  and  `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench video-deps clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[dev]"
	touch $(STAMP)

setup: $(STAMP)

# The main job on its built-in default. It grows with the project: today the robot models, the
# dynamics check against MuJoCo, a small disturbed-trajectory dataset of the six scenarios, the
# adaptive controller against the non-adaptive one, the full cascade (robust MPC + adaptive
# inversion) against its baselines on scenario a, f_hat, the tube and V_hat trained offline on the
# dataset (a-f and the constraint scenarios g-i), the evaluation of the deep MPC with all three
# against its baselines on the six scenarios (3 s each), the table and limit scenarios g and i with
# the deep MPC's ablations (untightened, no f_hat prior, nominal and learned torque budgets, no V_hat), and the dynamics benchmark.
demo: setup
	$(BIN)/dmpc robots
	$(BIN)/dmpc check ur5e --json runs/demo/check_ur5e.json
	$(BIN)/dmpc generate --out runs/demo/dataset.zarr --scenarios a,b,c,d,e,f,g,h,i --episodes 2 --max-duration 4 --workers 2 --overwrite
	$(BIN)/dmpc dataset validate runs/demo/dataset.zarr
	$(BIN)/dmpc dataset info runs/demo/dataset.zarr --json runs/demo/dataset_info.json
	$(BIN)/dmpc experiment adaptive --scenarios a,d --out runs/demo/adaptive
	$(BIN)/dmpc experiment mpc --scenarios a --max-duration 3 --out runs/demo/mpc
	$(BIN)/dmpc train runs/demo/dataset.zarr --out runs/demo/train --epochs 20 --overwrite
	$(BIN)/dmpc evaluate --checkpoint runs/demo/train/fhat.ckpt --max-duration 3 --out runs/demo/evaluate
	$(BIN)/dmpc evaluate --checkpoint runs/demo/train/fhat.ckpt --scenarios g,i --max-duration 4 --controllers adaptive,deep-mpc --out runs/demo/evaluate_limits
	$(BIN)/dmpc bench dynamics --json runs/demo/bench_dynamics.json

test: setup
	bash scripts/test.sh

bench: setup
	$(BIN)/dmpc bench dynamics --json runs/bench/dynamics.json
	$(BIN)/dmpc bench generate --json runs/bench/generate.json
	$(BIN)/dmpc bench control --json runs/bench/control.json
	$(BIN)/dmpc bench mpc --json runs/bench/mpc.json
	$(BIN)/dmpc bench train --json runs/bench/train.json

# Headless OpenGL for `dmpc evaluate --video` (Debian/Ubuntu; MuJoCo renders through EGL).
video-deps: setup
	apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1 || sudo apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1

clean:
	rm -rf $(VENV) runs .pytest_cache
