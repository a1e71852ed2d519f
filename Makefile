# Two commands do all set-up on a fresh machine: `make serve` and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# Where torch comes from. Empty: the configured index (pip.conf, find-links), which must hold the CPU build;
# where it serves torch's CUDA build by default (PyPI on Linux), the CPU index, as the Dockerfile does:
#   make test TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
TORCH_INDEX_URL ?=

.PHONY: install serve test lint

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	# The CPU build of torch first: any other spec pulls a multi-GB CUDA build.
	$(PY) -m pip install $(if $(TORCH_INDEX_URL),--index-url $(TORCH_INDEX_URL) )torch==2.13.0
	$(PY) -m pip install -e '.[dev,colmap]'
	$(PY) -m model.native --build
	touch $(STAMP)

install: $(STAMP)

serve: $(STAMP)
	$(VENV)/bin/corrmamba serve $(ARGS)

test: $(STAMP)
	$(PY) -m pytest -q $(ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check model service tests
