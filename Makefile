# One install path for people and CI. Idempotent: a second `make install` does almost nothing.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
CORE_STAMP := $(VENV)/.installed-core
APT_PKGS := libosmesa6 libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 mosquitto openssl

.PHONY: install install-core sysdeps demo test test-fast test-avx2 lint format bench clean

install: sysdeps $(STAMP)

# what the demo needs: the package and its runtime dependencies (no Ray, TorchRL, server, tests)
install-core: sysdeps $(CORE_STAMP)

sysdeps:
	@missing=""; for p in $(APT_PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing >/dev/null; \
	fi

# --no-compile: no byte-compiling of every installed module (torch's alone are thousands, 45 s
# of an 80 s install here); Python compiles the ones a command imports, once, when it imports them
$(CORE_STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q --no-compile -c constraints.txt -e .
	touch $(CORE_STAMP)

$(STAMP): $(CORE_STAMP)
	$(BIN)/python -m pip install -q --no-compile -c constraints.txt -e ".[dev,distributed,serve,rl]"
	touch $(STAMP)

demo: install-core
	$(BIN)/qmarl demo

test: install
	$(BIN)/python -m pytest -q

# the physics-facing tests again on an emulated AVX2 machine (NumPy's AVX-512 loops off, OpenBLAS
# and Numba at Haswell: tests/cpu_profile.py), so that an AVX-512 machine sees an AVX2 one's bits
PHYSICS_TESTS := tests/test_jams.py tests/test_fleet.py tests/test_roundcache.py tests/test_cpu_independence.py
test-avx2: install
	$(BIN)/python tests/cpu_profile.py $(BIN)/python -m pytest -q $(PHYSICS_TESTS)

test-fast: install
	$(BIN)/python -m pytest -q -m "not slow"

lint: install
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

format: install
	$(BIN)/ruff format . && $(BIN)/ruff check --fix .

bench: install
	$(BIN)/python scripts/bench/bench_quantum.py
	$(BIN)/python scripts/bench/bench_env.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
