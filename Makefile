# proteus-edge: every target bootstraps what it needs on a fresh machine.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
EXTRAS := train,sim,mavlink,oak,test
PYTEST_ARGS ?=
# No wheel cache: torch's CUDA wheels are ~5 GB, and a cached copy beside the installed one
# adds gigabytes to what a clean install writes (a CI run once failed on a full disk).
PIP_FLAGS ?= --no-cache-dir

.PHONY: venv sysdeps test test-py test-c test-arm64 fuzz demo bench clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q $(PIP_FLAGS) --upgrade pip
	@# setuptools notes every editable install of a package-dir layout; nothing to act on here
	PYTHONWARNINGS="ignore:Editable installation" $(BIN)/python -m pip install -q $(PIP_FLAGS) -e '.[$(EXTRAS)]'
	@touch $@

# Debian packages the tests use for real: sshd + rsync (flashing over SSH), cmake + ninja (C),
# clang (the parser's libFuzzer test), systemd-analyze (the unit's verify and sandbox score),
# arm-none-eabi-gcc + newlib (the C decoder's Cortex-M footprint test). cmd:pkg[,pkg...]
SYSDEPS := sshd:openssh-server rsync:rsync cmake:cmake ninja:ninja-build clang:clang \
           systemd-analyze:systemd arm-none-eabi-gcc:gcc-arm-none-eabi,libnewlib-arm-none-eabi
sysdeps:
	@missing=""; for d in $(SYSDEPS); do cmd=$${d%%:*}; pkg=$${d#*:}; \
	  command -v $$cmd >/dev/null 2>&1 || [ -x /usr/sbin/$$cmd ] || missing="$$missing $$(echo $$pkg | tr , ' ')"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then echo "installing:$$missing"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; \
	  else echo "missing system packages:$$missing (run: sudo apt-get install$$missing)"; exit 1; fi; \
	fi

test: sysdeps test-c test-py

test-py: venv
	$(BIN)/python -m pytest $(PYTEST_ARGS)

# The portable C decoder of the firmware bridge, built with warnings as errors and sanitizers;
# ctest also fuzzes the parser for 10 s (and fails where clang cannot build the fuzz target) and
# cross-builds it for Cortex-M0+/M4 against its footprint budget.
test-c: sysdeps
	cmake -S firmware_bridge/c -B build/firmware_bridge -G Ninja -DCMAKE_BUILD_TYPE=Debug >/dev/null
	cmake --build build/firmware_bridge
	ctest --test-dir build/firmware_bridge --output-on-failure

# The bundle under an aarch64 Python, numpy, ONNX Runtime and OpenCV (PyPI's wheels) through
# qemu user-mode emulation, in an arm64 root from Debian's packages cached in .cache/arm64-root:
# the selftest and its parity with x86 (tools/arm64_parity.py), report in build/arm64/.
# Not part of `make test`: needs root and, the first time, Debian's mirror and PyPI.
# ARM64_BUNDLE=DIR [ARM64_KEY=PUB] checks that bundle too (into build/arm64/bundle).
test-arm64: venv
	@command -v qemu-aarch64-static >/dev/null 2>&1 && command -v mmdebstrap >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then echo "installing: qemu-user-static mmdebstrap"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
	      qemu-user-static mmdebstrap >/dev/null; \
	  else echo "missing: qemu-user-static mmdebstrap (run: sudo apt-get install" \
	    "qemu-user-static mmdebstrap)"; exit 1; fi; }
	$(BIN)/python tools/arm64_parity.py setup
	PROTEUS_ARM64=build/arm64 $(BIN)/python -m pytest -q -m slow tests/deploy/test_parity.py
	@if [ -n "$(ARM64_BUNDLE)" ]; then $(BIN)/python tools/arm64_parity.py run "$(ARM64_BUNDLE)" \
	  build/arm64/bundle $(if $(ARM64_KEY),--key "$(ARM64_KEY)"); fi

# libFuzzer on the C parser for FUZZ_SECONDS (installs clang if missing); JSON report in
# build/firmware_bridge_fuzz/fuzz-report.json.
FUZZ_SECONDS ?= 60
fuzz:
	@command -v clang >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then echo "installing: clang"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq clang >/dev/null; \
	  else echo "clang is missing (run: sudo apt-get install clang)"; exit 1; fi; }
	cmake -S firmware_bridge/c -B build/firmware_bridge_fuzz -G Ninja -DCMAKE_BUILD_TYPE=Debug >/dev/null
	cmake --build build/firmware_bridge_fuzz --target fuzz_build test_proteus_fb
	firmware_bridge/c/fuzz/run.sh build/firmware_bridge_fuzz $(FUZZ_SECONDS)

# The whole job on the sample vessel; the vessel and trained models are cached in .cache/.
demo: venv
	$(BIN)/proteus-edge demo --preset demo --out demo-out --cache .cache --json demo-out/demo.json

bench: venv
	@mkdir -p bench/results
	@for b in bench/*.py; do echo "== $$b"; $(BIN)/python $$b --json bench/results/$$(basename $$b .py).json || exit 1; done

clean:
	rm -rf build .pytest_cache
