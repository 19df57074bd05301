# The two commands of the README: `make demo` and `make test`.
# Both set up from nothing: .venv, mona (apt), torch CPU (local file) before the package.
PY := .venv/bin/python
PIP := .venv/bin/pip
STAMP := .venv/.dkl2prism-installed

.PHONY: demo test setup lint slow clean

$(STAMP): pyproject.toml
	@command -v mona >/dev/null 2>&1 || { echo "installing mona (apt-get)"; \
	  (apt-get update -qq && apt-get install -y -qq mona) >/dev/null || \
	  { echo "could not install mona: run 'apt-get install -y mona' as root"; exit 1; }; }
	@test -x $(PY) || python3 -m venv .venv
	$(PIP) install -q --upgrade pip >/dev/null 2>&1 || true
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -e ".[test,crosscheck,dask]"
	@touch $(STAMP)

setup: $(STAMP)

demo: setup
	$(PY) -m dkl2prism run specs/sys2d_phi2.toml --out runs/demo

lint: setup
	.venv/bin/ruff check dkl2prism tests benchmarks
	.venv/bin/mypy dkl2prism

test: setup lint
	$(PY) -m pytest -m "not slow" tests

slow: setup
	$(PY) -m pytest -m slow tests

clean:
	rm -rf runs .pytest_cache
