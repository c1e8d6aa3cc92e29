# Two commands do everything on a fresh clone: `make demo` and `make test`.
# Both create .venv (if missing) and install the project with the extras they need.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
EXTRAS ?= all
STAMP := $(VENV)/.installed-$(EXTRAS)

export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
export TOKENIZERS_PARALLELISM ?= false

.PHONY: install test test-slow test-gpu lint demo bench clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip

CLIENT := packages/pointact-client

# the client distribution first: pointact depends on pointact-client, which is this repository's, not PyPI's
INSTALL_INPUTS := pyproject.toml constraints.txt $(CLIENT)/pyproject.toml
install_extras = $(PIP) install -q -c constraints.txt torch==2.13.0 && \
	$(PIP) install -q -c constraints.txt -e $(CLIENT) && \
	$(PIP) install -q -c constraints.txt -e ".[$(1)]"

$(STAMP): $(INSTALL_INPUTS) | $(PY)
	$(call install_extras,$(EXTRAS))
	touch $(STAMP)

# `make demo` installs only the extras it needs (~20 s less on a fresh clone than `all`), nothing
# when an up-to-date `all` install is there already
DEMO_EXTRAS := data,sim,train,viz
DEMO_STAMP := $(VENV)/.installed-demo

$(DEMO_STAMP): $(INSTALL_INPUTS) | $(PY)
	if [ "$(EXTRAS)" = all ] && $(foreach f,$(INSTALL_INPUTS),[ $(STAMP) -nt $(f) ] &&) true; then :; \
	else $(call install_extras,$(DEMO_EXTRAS)); fi
	touch $(DEMO_STAMP)

install: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -m "not slow and not gpu" -q --durations=15

test-slow: $(STAMP)
	$(PY) -m pytest -m "slow" -q

# `make test-gpu`: the tests marked `gpu` (the PTv3 reference fixture, batch invariance and a
# deterministic sparse-conv backward on CUDA; the VLM on CUDA), then benchmarks/gpu_check.sh (the CUDA
# benchmarks; JSON + markdown under $$OUT_DIR, default benchmarks/results/gpu_check). Neither `make
# test` nor `make test-slow` selects them. Without a CUDA device it says so, the gpu tests skip and
# the benchmarks do not run (exit 0).
test-gpu: $(STAMP)
	@if $(PY) -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)"; then \
		$(PY) -m pytest -m gpu -q -rs && PYTHON=$(PY) benchmarks/gpu_check.sh; \
	else \
		echo "test-gpu: no CUDA device visible to $(PY): the gpu tests skip, benchmarks/gpu_check.sh does not run"; \
		$(PY) -m pytest -m gpu -q -rs; \
	fi

lint: $(STAMP)
	$(PY) -m ruff check src tests benchmarks packages

demo: $(DEMO_STAMP)
	$(PY) -m pointact.cli.main demo

bench: $(STAMP)
	$(PY) benchmarks/ptv3_encoder.py
	$(PY) benchmarks/ptv3_floor.py
	$(PY) benchmarks/policy.py
	$(PY) benchmarks/preprocess.py
	$(PY) benchmarks/vlm_backbone.py
	$(PY) benchmarks/serve.py
	$(PY) benchmarks/render.py

clean:
	rm -rf $(VENV) build *.egg-info
