PYTHON ?= python
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: install test lint run bench format mutation encoder

# The pinned CPU build of torch goes first: a bare `torch` requirement would pull a CUDA build.
install:
	$(PYTHON) -m pip install -q torch==2.13.0
	$(PYTHON) -m pip install -q -e ".[tests]"

test: install
	$(PYTHON) -m ruff check .
	$(PYTHON) -m pytest -n 2 -q tests

lint:
	$(PYTHON) -m ruff check .

format:
	$(PYTHON) -m ruff format .
	$(PYTHON) -m ruff check --fix .

run: install
	$(PYTHON) scripts/main_job.py

# The shipped HILP encoder of the grasping env's wrist images (sb3_simplified_q/encoders/, docs/image_pipeline.md):
# 50 scripted demos (seed 0), recorded when missing, then the pretraining; the manifest beside it has this command.
# Resumable (--resume): a stopped run continues from its saved state.
ENCODER_STEPS ?= 1200
encoder: install
	$(PYTHON) scripts/pretrain_encoder.py --demos demos/VacuumGrasp-v0_50.hdf5 --env VacuumGrasp-v0 \
		--env-kwargs '{"obs_mode": "image"}' --demo-seed 0 --out sb3_simplified_q/encoders/hilp_vacuum_grasp.pt \
		--steps $(ENCODER_STEPS) --batch-size 128 --threads 1 --manifest --resume

bench:
	$(PYTHON) scripts/bench_learner.py
	$(PYTHON) scripts/bench_buffer.py
	$(PYTHON) scripts/bench_env.py

# Mutation testing of the update, the regularisers, the buffers and BC (docs/testing.md); not part of `make test`.
# The mutated files and the test subset are in pyproject.toml's [tool.mutmut] (and the timeout multiplier);
# MUTANTS selects some of them, e.g. `make mutation MUTANTS='sb3_simplified_q.bc.*'`.
MUTANTS ?=
mutation:
	OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $(PYTHON) -m mutmut run --max-children 1 $(MUTANTS)
	$(PYTHON) -m mutmut results
