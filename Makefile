# Glissando: set-up, tests, demo and benchmarks. `make demo` and `make test` work on a fresh clone.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
STAMP  := $(VENV)/.installed
DEB_PACKAGES := libegl1 libgl1-mesa-dri chromium chromium-driver

.PHONY: setup test lint pytest demo reproduce bench clean

setup: $(STAMP)

# Debian packages: headless EGL rendering (libegl1, libgl1-mesa-dri) and the browser the page and
# app tests drive (chromium, chromium-driver); installed only when missing (needs root + apt).
.deb-check:
	@missing=""; for p in $(DEB_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
	    echo "installing Debian packages:$$missing"; apt-get update -qq && apt-get install -y -qq $$missing; \
	  else echo "note: Debian packages$$missing missing: without EGL the renderer falls back to embree, without chromium the browser tests skip"; fi; \
	fi

$(STAMP): pyproject.toml constraints.txt
	@$(MAKE) --no-print-directory .deb-check
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q -c constraints.txt -e ".[dev,export,app]"
	@touch $(STAMP)

lint: setup
	$(VENV)/bin/ruff check src tests benchmarks tools
	$(VENV)/bin/ruff format --check src tests benchmarks tools

pytest: setup
	$(VENV)/bin/pytest -q -n 2 --dist loadgroup

test: lint pytest

demo: setup
	$(VENV)/bin/glissando demo --out runs/demo

# The paper's ablations on the synthetic benchmark (docs/reproduction.md): hours on a CPU;
# resumable, finished runs skipped; records in docs/reproduction/, tables in docs/results.md.
reproduce: setup
	$(VENV)/bin/glissando reproduce --out runs/reproduce --doc docs/results.md

bench: setup
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
