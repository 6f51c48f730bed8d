# geo_relight: `make demo` and `make test` are all a newcomer needs on a fresh Debian machine.
VENV    ?= .venv
PYTHON  ?= python3
PY      := $(VENV)/bin/python
# Open3D needs libusb; off-screen VTK (pyvista) needs GL/EGL; OpenMP for Open3D/OpenCV.
SYSLIBS := libusb-1.0-0 libgl1 libegl1 libgomp1

.PHONY: help venv sysdeps demo test bench lint clean

help:
	@echo "make demo   - create .venv, install, run the whole pipeline on the synthetic default scene (demo_out/)"
	@echo "make test   - create .venv, install, run the test suite"
	@echo "make bench  - benchmarks and report pictures (benchmarks/out/REPORT.md)"
	@echo "make venv   - only create .venv and install geo_relight into it"
	@echo "make lint   - ruff"

sysdeps:
	@missing=""; \
	for p in $(SYSLIBS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	$(PYTHON) -c "import ensurepip, venv" >/dev/null 2>&1 || missing="$$missing python3-venv"; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then \
	    echo "installing system packages:$$missing"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing; \
	  else \
	    echo "geo_relight needs these Debian packages:$$missing"; \
	    echo "install them with: sudo apt-get install$$missing"; exit 1; \
	  fi; \
	fi

$(VENV)/.installed: pyproject.toml
	@$(MAKE) --no-print-directory sysdeps
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[dev]'
	@# an editable install leaves our own modules uncompiled, and with PYTHONDONTWRITEBYTECODE=1 every
	@# process would compile them again at start-up
	$(PY) -m compileall -q geo_relight viewers
	@touch $@

venv: $(VENV)/.installed
	@$(MAKE) --no-print-directory sysdeps

demo: venv
	$(PY) -m geo_relight demo --out demo_out

test: venv
	$(PY) -m pytest -q

bench: venv
	$(PY) -m benchmarks.run_all

lint: venv
	$(VENV)/bin/ruff check geo_relight tests benchmarks data_scripts viewers

clean:
	rm -rf demo_out benchmarks/out .pytest_cache
