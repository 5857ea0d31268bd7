# Two commands do all the set-up on a fresh machine:
#   make demo   - the main job: the controller drives the emulated robot (two ODrive axes + plant) over the
#                 built-in virtual CAN bus, the paper's figure-eight, and prints a summary
#   make test   - lint, type-check and the test suite; then the SocketCAN tests inside a VM whose kernel has CAN
#                 (User-Mode Linux, else QEMU/TCG; set up once by ci.canvm, cached in ~/.cache/wmr-rt/vm)
# Also: make paper (the section-4 simulation, single vs ten models, with CSV and figures in out/), make bench.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# The wheels tests/test_install.py builds and installs the robot wheel from, offline (--no-index): `make wheelhouse`.
WHEELHOUSE ?= $(if $(WMR_RT_WHEELHOUSE),$(WMR_RT_WHEELHOUSE),$(HOME)/.cache/wmr-rt/wheelhouse)

.PHONY: demo paper test test-socketcan test-aarch64 arm64-heavy lint bench clean wheelhouse

# The controller (wmr-rt, the robot's distribution) and the harness (harness/: hil, firmware_model, tools, the
# development tools; editable only), both editable from this checkout.
$(STAMP): pyproject.toml harness/pyproject.toml harness/hatch_build.py
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e . -e './harness[dev]'
	touch $(STAMP)

# The root pyproject's build requirements and dependencies as wheels, under the lock the test takes: the one step of
# the robot-install test that needs an index (pip's configured ones); again only when pyproject.toml changed.
wheelhouse: $(VENV)/.wheelhouse
$(VENV)/.wheelhouse: pyproject.toml $(STAMP)
	mkdir -p $(WHEELHOUSE)
	flock $(WHEELHOUSE)/.lock $(BIN)/python -m pip download --quiet --only-binary :all: --dest $(WHEELHOUSE) \
		$$($(BIN)/python -c 'import tomllib; p = tomllib.load(open("pyproject.toml", "rb")); \
			print(" ".join(p["build-system"]["requires"] + p["project"]["dependencies"]))')
	touch $@

demo: $(STAMP)
	$(BIN)/wmr-rt demo

paper: $(STAMP)
	$(BIN)/wmr-rt sim paper-single paper-multi --csv out/paper.csv --plots out/

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

# Every stage runs whatever the one before it did, and each is reported: the exit status fails if any failed.
test: $(STAMP) $(VENV)/.wheelhouse
	@lint=0; host=0; vm=0; arm=0; \
	$(MAKE) --no-print-directory lint || lint=$$?; \
	$(BIN)/python -m pytest || host=$$?; \
	$(MAKE) --no-print-directory test-socketcan || vm=$$?; \
	$(MAKE) --no-print-directory test-aarch64 || arm=$$?; \
	word() { if [ "$$1" = 0 ]; then echo passed; else echo "FAILED (exit $$1)"; fi; }; \
	echo "make test: lint (ruff, mypy) $$(word $$lint); pytest $$(word $$host); SocketCAN in the CAN VM $$(word $$vm);" \
		"aarch64 (qemu-user) $$(word $$arm)"; \
	[ $$lint = 0 ] && [ $$host = 0 ] && [ $$vm = 0 ] && [ $$arm = 0 ]

# The tests marked socketcan, in a kernel with CAN and vcan0/vcan1 up; there a missing AF_CAN fails, never skips.
test-socketcan: $(STAMP)
	$(BIN)/python -m ci.canvm -- $(BIN)/python -m pytest -m socketcan -p no:cacheprovider

# aarch64: the unit tests, a 5 s lockstep demo and the allocation probe under Debian bookworm's arm64 CPython in
# qemu-user, set up without root by ci.arm64 (cached in ~/.cache/wmr-rt/aarch64; no network once cached).
# Deselected, each group with its reason (ci/arm64/selection.py): SocketCAN, host tooling, slow, real time.
# The demo's summary and the probe's counts must be the host's, line for line (less its wall time / gc counts).
test-aarch64: $(STAMP)
	@tests=0; demo=0; alloc=0; \
	$(BIN)/python -m ci.arm64 --shards 2 -- python -m pytest -p ci.arm64.selection -p no:cacheprovider || tests=$$?; \
	$(BIN)/python -m ci.arm64 --quiet --same-as-host --ignore '^wall time' \
		-- python -m wmr_rt.cli demo --duration 5 --log '' || demo=$$?; \
	$(BIN)/python -m ci.arm64 --quiet --same-as-host --ignore '^  gc collections' \
		-- python -m tools.alloc_probe --steps 2000 || alloc=$$?; \
	word() { if [ "$$1" = 0 ]; then echo passed; else echo "FAILED (exit $$1)"; fi; }; \
	echo "make test-aarch64: pytest $$(word $$tests); demo as on the host $$(word $$demo);" \
		"allocation counts as on the host $$(word $$alloc)"; \
	[ $$tests = 0 ] && [ $$demo = 0 ] && [ $$alloc = 0 ]

# Which tests of the aarch64 selection took the host >= 3 s (ci/arm64/heavy.json, read by the selection's slow
# group): the whole selection run on the host, measured. Rerun on a quiet machine when tests change much.
arm64-heavy: $(STAMP)
	$(BIN)/python -m ci.arm64.heavy --keep $(HOME)/.cache/wmr-rt/aarch64/measured.json

bench: $(STAMP)
	$(BIN)/python -m tools.bench_sim
	$(BIN)/python -m tools.alloc_probe
	$(BIN)/python -m tools.bench_bus

clean:
	rm -rf $(VENV) out build *.egg-info
