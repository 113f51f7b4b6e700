# Set-up and the two entry points. `make demo` and `make test` each install what they need into .venv first.
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: demo test lock bench bench-learning bench-dagger bench-vla system

# Exactly the versions the suite was tested with: requirements.lock pins every package with its hashes (torch as
# the CPU 2.13.0 wheel on this disk), requirements-nodeps.lock the few whose metadata conflicts with it (installed
# without their dependencies), and the project goes in on top with the locked setuptools, adding nothing. A changed lock or pyproject.toml builds the venv anew, so nothing stale stays in it.
LOCK := requirements.lock
NODEPS := requirements-nodeps.lock
$(BIN)/.installed: pyproject.toml $(LOCK) $(NODEPS)
	python3 -m venv --clear $(VENV)
	$(BIN)/pip install -q --require-hashes -r $(LOCK)
	$(BIN)/pip install -q --no-deps --require-hashes -r $(NODEPS)
	$(BIN)/pip install -q --no-deps --no-build-isolation -e .
	touch $@

# Refresh the lock on purpose (a new dependency, a range changed, or to move to newer releases), then `make test`
# and commit it: by default every package moves to the newest release its range admits; to move one only,
# `make lock LOCK_ARGS="--upgrade-package mujoco"`; to keep every pin that still fits, `make lock LOCK_ARGS=`.
LOCK_VENV := .venv-lock
LOCK_ARGS ?= --upgrade
lock:
	[ -x $(LOCK_VENV)/bin/pip-compile ] || (python3 -m venv $(LOCK_VENV) && $(LOCK_VENV)/bin/pip install -q pip-tools==7.7.0)
	$(LOCK_VENV)/bin/pip-compile -q $(LOCK_ARGS) --extra dev --generate-hashes --allow-unsafe --strip-extras \
		--no-emit-index-url --no-emit-find-links -o $(LOCK) pyproject.toml requirements.in

demo: $(BIN)/.installed system
	$(BIN)/abc demo

# Debian packages the tests and benchmarks use: ffmpeg (torchcodec links its libraries; the re-encode benchmark
# runs its command line), Mesa's EGL for MuJoCo's offscreen rendering on the CPU, and chromium, the headless
# browser the report test looks at the page with.
DEBS := ffmpeg libegl1 libegl-mesa0 libgl1-mesa-dri chromium
system:
	missing=$$(for p in $(DEBS); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	[ -z "$$missing" ] || (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing)

test: $(BIN)/.installed system
	$(BIN)/ruff check .
	$(BIN)/pytest -q

bench: $(BIN)/.installed system
	$(BIN)/python -m bench.reencode
	$(BIN)/python -m bench.catalog
	$(BIN)/python -m bench.frame_access
	$(BIN)/python -m bench.sim
	$(BIN)/python -m bench.train
	$(BIN)/python -m bench.eval
	$(BIN)/python -m bench.robot

# does the policy learn? (about 2 h: demonstrations, a 60 CPU-minute budget beside the privileged ablation on the
# other core, 240 sim trials); the workspace is kept for bench-dagger
LEARNING_HOME ?= .bench-learning
bench-learning: $(BIN)/.installed system
	$(BIN)/python -m bench.learning --privileged --episodes 300 --home $(LEARNING_HOME) --plot $(LEARNING_HOME)/learning.png

# does a DAgger round improve it? (after bench-learning, from its checkpoint nearest 40 % success)
bench-dagger: $(BIN)/.installed system
	$(BIN)/python -m bench.dagger --home $(LEARNING_HOME)

# ABC-VLA's three connectors on the same data, seeds and CPU budget (about 30 min at the defaults)
bench-vla: $(BIN)/.installed system
	$(BIN)/python -m bench.vla_connectors
