# The two commands of the README: `make demo` and `make test`. Both bootstrap uv (into .tools/)
# and the project's virtual environment (.venv/) from nothing but python3 and pip.
UV_VERSION := 0.9.5
TOOLS := $(CURDIR)/.tools
UV := $(TOOLS)/bin/uv
export UV_PYTHON_DOWNLOADS := never
# Bytecode caching saves ~10 s of CPU per process (the devkit and sklearn imports).
unexport PYTHONDONTWRITEBYTECODE
export UV_PYTHON := $(shell command -v python3)

.PHONY: demo test test-all device-check env clean parity device-wheels

$(UV):
	python3 -m pip install --quiet --disable-pip-version-check --target $(TOOLS) uv==$(UV_VERSION)

.venv/.synced: pyproject.toml | $(UV)
	PYTHONPATH=$(TOOLS) $(UV) sync --quiet --extra test
	touch $@

env: .venv/.synced

demo: env
	.venv/bin/cftrack demo

# --durations=20: the 20 slowest tests at the end (CI runs this target: .ci/run).
test: env
	.venv/bin/python -m pytest -q -n 2 --dist loadgroup -m "not slow and not torch" --durations=20 tests

test-all: env
	.venv/bin/python -m pytest -q -n 2 --dist loadgroup -m "not torch" tests

# `cftrack bench device --quick` at CPU sizes (slow: left out of `make test`): run it before the
# device tool's one prepared command (BENCHMARKS.md, "device").
device-check: env
	.venv/bin/python -m pytest -q tests/benchmarks/test_device.py

clean:
	rm -rf .venv .tools runs

# The PyTorch checkpoint-import parity tests (tests/interop/test_torch_parity.py). torch is not a
# project dependency: the CPU wheel is installed into .venv on first use (pip's find-links hold it).
parity: env
	.venv/bin/python -c "import torch" 2>/dev/null || \
	  python3 -m pip --python .venv/bin/python install torch==2.13.0
	.venv/bin/python -c "import torch; print('parity against torch', torch.__version__)"
	.venv/bin/python -m pytest -q -m torch tests/interop/test_torch_parity.py

# The GPU machine's one prepared command (benchmarks/device.sh) runs on its own Python 3.12 with
# its JAX, flax, optax and orbax; the other dependencies travel as wheels in .whl (ignored).
DEVICE_WHEELS := grain==0.2.19 array-record==0.10.0 dm-tree==0.1.10 more-itertools==11.2.1 \
  nuscenes-devkit==1.2.0 pyquaternion==0.9.9 ml-collections==1.1.0 motmetrics==1.4.0 \
  xmltodict==1.1.1 tensorboardx==2.6.5 shapely==2.2.0 descartes==1.1.0 fire==0.7.1 \
  termcolor==3.4.0 pycocotools==2.0.11 cachetools==8.0.5 parameterized==0.9.0
device-wheels:
	python3 -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.12 \
	  --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_24_x86_64 \
	  --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -d .whl $(DEVICE_WHEELS)
