# One entry point. `make test` installs what the tests need (into the current Python) and runs the quick suite.
PYTHON ?= python3
PIP = $(PYTHON) -m pip
# The oldest torch this project supports (pyproject.toml says the same); installed only where no torch is.
TORCH_OLDEST ?= 2.13.0
NATTEN_VERSION ?= 0.21.7
PYTEST_ARGS ?=
WHEEL_DIR ?= dist

.PHONY: test test-all deps install compile-check wheel test-cuda demo bench clean

# The quick suite: every op and backend on small shapes, the model, the trainer and the CLI.
test: deps
	$(PYTHON) -m pytest -m "not slow" $(PYTEST_ARGS)

# Everything, the `slow` sweeps included (every autotuning tile, the fuzz counts, the long trainer runs).
test-all: deps
	$(PYTHON) -m pytest $(PYTEST_ARGS)

# Unpinned packages come in at their newest release where they are missing. torch is only installed where
# none is (a GPU machine keeps its CUDA build); natten is built from its source distribution without its
# compiled library, so on the CPU it runs through torch's flex attention.
deps:
	$(PYTHON) -c "import torch" 2>/dev/null || $(PIP) install -q torch==$(TORCH_OLDEST)
	$(PIP) install -q setuptools wheel numpy pytest pytest-benchmark hypothesis triton safetensors pillow tqdm pyyaml matplotlib
	$(PYTHON) -c "import natten" 2>/dev/null || $(PIP) install -q --no-deps --no-build-isolation natten==$(NATTEN_VERSION)
	$(MAKE) install PYTHON=$(PYTHON)

# Editable, against the torch of this environment: compiles surge_ops._C where torch is a CUDA build and
# nvcc is found (else says why and installs the Triton/torch package).
install:
	$(PIP) install -q --no-deps --no-build-isolation -e .

# Compiles every CUDA source for sm_90 and sm_80 without linking, against this environment's torch headers
# and with the C++ standard they require: a syntax and template check for machines with nvcc but no GPU.
compile-check:
	$(PYTHON) tools/compile_check.py

# The package as a wheel (pip's isolated build: the Triton/torch package, no CUDA extension), checked to
# hold every file of surge and surge_ops.
wheel:
	rm -f $(WHEEL_DIR)/surge-*.whl
	$(PIP) wheel -q --no-deps -w $(WHEEL_DIR) .
	$(PYTHON) tools/check_wheel.py $(WHEEL_DIR)/surge-*.whl

test-cuda: deps
	$(PYTHON) -m pytest -m cuda $(PYTEST_ARGS)

demo: deps
	$(PYTHON) -m surge.demo

bench:
	bash benchmarks/gpu_suite.sh

clean:
	rm -rf build dist *.egg-info surge_ops/_C*.so surge_ops/_build_info.py
