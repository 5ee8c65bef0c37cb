# Two commands do all set-up on a machine that has only Python 3 (3.10-3.13) and pip:
#   make demo   - venv, install, replay the bundled (synthetic) reference trip, print the
#                 energy table, write out/reference_trip.png and out/reference_report.json
#   make test   - venv, install, run the whole test suite
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-$(shell cat requirements.txt requirements-test.txt setup.py | cksum | cut -d' ' -f1)

.PHONY: demo test bench venv clean

$(STAMP): requirements.txt requirements-test.txt setup.py
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements-test.txt
	rm -f $(VENV)/.installed-*
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	@mkdir -p out
	$(PY) -m busenergy_ros replay bags/reference_trip --params config/estimator.yaml \
	    --report out/reference_report.json --plot out/reference_trip.png

test: $(STAMP)
	$(PY) -m pytest

bench: $(STAMP)
	@for b in bench/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) out build install log .pytest_cache
