# Set-up and the two entry points. `make demo` and `make test` each install what they need into .venv first.
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: demo test bench bench-learning system

$(BIN)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first: the CPU 2.13.0 wheel on this disk; the project's range then installs nothing more for it
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev]'
	touch $@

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
	$(BIN)/python -m bench.frame_access
	$(BIN)/python -m bench.sim
	$(BIN)/python -m bench.train
	$(BIN)/python -m bench.eval
	$(BIN)/python -m bench.dagger

# does the policy learn? (about 1.5 h: demonstrations, a 60 CPU-minute training budget, 80 sim trials)
bench-learning: $(BIN)/.installed system
	$(BIN)/python -m bench.learning
