# cast-sim: `make demo` and `make test` each bootstrap .venv first.
VENV := .venv
PY := $(VENV)/bin/python
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: demo test bench venv clean

$(VENV)/.installed: pyproject.toml scripts/bootstrap.sh
	bash scripts/bootstrap.sh

venv: $(VENV)/.installed

demo: $(VENV)/.installed
	$(VENV)/bin/cast-sim demo --out demo_out

test: $(VENV)/.installed
	$(PY) -m pytest -q -p no:cacheprovider tests

bench: $(VENV)/.installed
	$(PY) -m pip install -q -e ".[bench]"   # obj2mjcf, the decompose comparison's baseline
	$(PY) -m benchmarks.run $(if $(QUICK),--quick,) $(if $(SPLIT),--split $(SPLIT),)
	$(PY) scripts/update_readme_bench.py

clean:
	rm -rf demo_out .pytest_cache
