# The two commands of the README: `make demo` and `make test`. Both create the virtual
# environment and install everything on first use, so a fresh machine needs only Python 3.10+.
# `make lint` checks style and types (ruff, mypy; configured in pyproject.toml).
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

# The browser tests (extra browser-test) drive Debian's chromium: Playwright's own browser
# download needs the internet, which a plant's machines and CI do not have.
# A C compiler and Python's headers build the cusum method's kernel
# (service/loopwatch/core/_innovation.c) as the package installs: Debian's where they are missing.
HAS_HEADERS := python3 -c "import os, sysconfig; raise SystemExit(not os.path.exists(os.path.join(sysconfig.get_paths()['include'], 'Python.h')))"
$(STAMP): pyproject.toml service/loopwatch/core/_innovation.c
	command -v cc >/dev/null || (apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y gcc libc6-dev)
	$(HAS_HEADERS) || (apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y python3-dev)
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,plots,lint,opcua,parquet,web,browser-test]'
	command -v chromium >/dev/null || (apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y chromium)
	touch $(STAMP)

.PHONY: demo test test-fast lint bench install
install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/loopwatch demo --out demo-out

test: $(STAMP)
	$(PY) -m pytest -q

# the pure tests only: no Zenoh session, no process of its own, none over about 5 s
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not zenoh and not slow"

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

bench: $(STAMP)
	$(PY) -m pip install --quiet -e '.[bench]'
	$(PY) benchmarks/bench_detector.py
	$(PY) benchmarks/bench_daemon.py
