VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo explore-demo test lint bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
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

bench: $(STAMP)
	$(VENV)/bin/aike bench paper

clean:
	rm -rf $(VENV) demo-out
