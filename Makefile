# Two commands for a fresh Debian 12 machine: `make demo` and `make test`.
VENV   ?= .venv
PY     := $(VENV)/bin/python
EXTRAS ?= setup,dev
comma  := ,
STAMP  := $(VENV)/.bootstrap-$(subst $(comma),-,$(EXTRAS))
DEMO_OUT ?= .cache/demo

.PHONY: demo test bench clean

$(STAMP): pyproject.toml scripts/bootstrap.sh
	bash scripts/bootstrap.sh $(VENV) $(EXTRAS)
	touch $@

demo: $(STAMP)
	$(PY) -m setup_tools.demo --out $(DEMO_OUT)

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) benchmarks/bench_simulate.py

clean:
	rm -rf .cache $(VENV)
