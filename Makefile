VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
LOCK := requirements.lock
# uv only resolves the lock (make lock); installs use pip from the lock file, which also pins
# the build tools, so the project is installed without fetching anything unpinned.
UV_VERSION := 0.13.15

.PHONY: demo explore-demo test test-latest lint bench lock clean

# Every dependency at the version in $(LOCK); the project itself without resolving anything.
$(STAMP): pyproject.toml $(LOCK)
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r $(LOCK)
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/pike demo

explore-demo: $(STAMP)
	$(VENV)/bin/aike explore --world complex --out demo-out
	@echo "Pictures: demo-out/map.png and demo-out/acquisition.png; map: demo-out/map.yaml"

lint: $(STAMP)
	$(VENV)/bin/ruff check shared pike_server aike_agent tests benchmarks
	$(VENV)/bin/mypy

test: lint
	$(VENV)/bin/python -m pytest -q

# Refresh the lock from pyproject's ranges (the newest versions they allow, for Python 3.11+).
lock: $(STAMP)
	$(PY) -m pip install --quiet --disable-pip-version-check uv==$(UV_VERSION)
	printf 'setuptools>=77\nwheel\n' | $(VENV)/bin/uv pip compile pyproject.toml - --extra test \
		--universal --python-version 3.11 --no-header --quiet -o $(LOCK)
	@echo "$(LOCK) refreshed; run make test, then commit it"

# The suite against the newest versions pyproject allows, in a venv of its own.
test-latest:
	rm -rf .venv-latest
	python3 -m venv .venv-latest
	.venv-latest/bin/python -m pip install --quiet --disable-pip-version-check --upgrade -e '.[test]'
	.venv-latest/bin/ruff check shared pike_server aike_agent tests benchmarks
	.venv-latest/bin/mypy
	.venv-latest/bin/python -m pytest -q

bench: $(STAMP)
	$(VENV)/bin/aike bench paper

clean:
	rm -rf $(VENV) .venv-latest demo-out
