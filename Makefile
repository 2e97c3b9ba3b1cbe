# Two commands for a fresh Debian 12 machine: `make demo` and `make test`.
VENV   ?= .venv
PY     := $(VENV)/bin/python
# `make test`: every extra, so the OAK and journald code paths are tested too (tests/packaging checks
# they are there). `make demo`: only what the demo runs (the workstation's build and the device's daemon).
EXTRAS      ?= setup,dev,device,oak,journald,train
DEMO_EXTRAS ?= setup,device
comma  := ,
stamp   = $(VENV)/.bootstrap-$(subst $(comma),-,$(1))
DEMO_OUT ?= .cache/demo

.PHONY: demo test test-wallclock lint bench clean kicad-models

$(call stamp,$(EXTRAS)) $(call stamp,$(DEMO_EXTRAS)): pyproject.toml scripts/bootstrap.sh
	bash scripts/bootstrap.sh $(VENV) $(subst -,$(comma),$(patsubst $(VENV)/.bootstrap-%,%,$@))
	touch $@

demo: $(call stamp,$(DEMO_EXTRAS))
	$(PY) -m setup_tools.demo.insertion_demo --out $(DEMO_OUT)

test: $(call stamp,$(EXTRAS))
	$(PY) -m ruff check .
	PINSPECT_EXTRAS=$(EXTRAS) $(PY) -m pytest -q -m "not wallclock"

# the tests that assert wall-clock bounds: run them where the machine is quiet
test-wallclock: $(call stamp,$(EXTRAS))
	PINSPECT_EXTRAS=$(EXTRAS) $(PY) -m pytest -q -m wallclock

lint: $(call stamp,$(EXTRAS))
	$(PY) -m ruff check .

bench: $(call stamp,$(EXTRAS))
	$(PY) benchmarks/bench_simulate.py

# KiCad's 3-D models (Debian kicad-packages3d, ~380 MB): the pin network's training and test data.
kicad-models:
	@if dpkg-query -W -f='$${Status}' kicad-packages3d 2>/dev/null | grep -q "install ok installed"; then \
	  echo "kicad-packages3d is installed: /usr/share/kicad/3dmodels"; \
	elif [ "$$(id -u)" = 0 ]; then \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends kicad-packages3d; \
	else \
	  echo "install the KiCad models with: sudo apt-get install kicad-packages3d" >&2; exit 1; \
	fi

clean:
	rm -rf .cache $(VENV)
