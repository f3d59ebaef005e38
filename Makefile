# ctx — every target works on a fresh machine: it creates .venv and installs what it needs.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
# two pytest-xdist workers: much of the suite waits on subprocesses (Celery workers, ctx serve,
# timeouts of the fault tests), so two files at a time fill the 2 cores of the CI machine
PYTEST_WORKERS ?= 2
PYTEST_ARGS ?= --durations=25 -n $(PYTEST_WORKERS)

.PHONY: install browser demo demo-synthetic test lint bench clean screenshots

$(STAMP): pyproject.toml
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch first, pinned: the CPU build; a looser pin pulls a multi-GB CUDA build.
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

install: $(STAMP)

# The dashboard's browser tests drive Debian's chromium (never a browser downloaded by
# Playwright; CTX_TEST_CHROMIUM names another). Installed here when missing and we are root.
CHROMIUM := $(or $(CTX_TEST_CHROMIUM),/usr/bin/chromium)
browser:
	@if [ -x "$(CHROMIUM)" ]; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo "installing Debian's chromium for the dashboard's browser tests"; \
	  apt-get update -qq && apt-get install -y -qq --no-install-recommends chromium >/dev/null; \
	else \
	  echo "$(CHROMIUM) is missing, so the dashboard's browser tests will skip (fail under CI=true): sudo apt-get install --no-install-recommends chromium"; \
	fi

demo: install
	$(VENV)/bin/ctx run examples/quickstart.yaml --out runs/quickstart

demo-synthetic: install
	$(PY) examples/demo_synthetic.py

test: install browser
	$(PY) -m pytest $(PYTEST_ARGS)

# The README's dashboard screenshots, taken by the browser tests (a plain test run keeps them
# in a temporary directory).
screenshots: install browser
	CTX_SCREENSHOTS=docs/screenshots $(PY) -m pytest tests/test_dashboard.py

lint: install
	$(VENV)/bin/ruff check .

bench: install
	@for b in bench/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache *.egg-info
