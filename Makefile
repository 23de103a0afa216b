# Every target sets up what it needs: the first run creates .venv from requirements/dev.txt,
# pinned by constraints.txt, and installs this package into it (editable).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.clidd-installed
PYTEST_ARGS ?=
export RMW_IMPLEMENTATION ?= rmw_fastrtps_cpp

.PHONY: venv test demo bench lint fuzz clean

venv: $(STAMP)

$(STAMP): requirements/dev.txt constraints.txt setup.py
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements/dev.txt -c constraints.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

# The suite starts many node processes side by side on as few as two cores: a short OpenMP
# spin lets them share the cores (clidd_ros/runtime.py, the soak figures in the README).
test: $(STAMP)
	GOMP_SPINCOUNT=$${GOMP_SPINCOUNT:-100} $(PY) -m pytest $(PYTEST_ARGS)

demo: $(STAMP)
	$(PY) -m clidd_ros.tools.demo

bench: $(STAMP)
	$(VENV)/bin/clidd-bench match --out docs/bench
	$(VENV)/bin/clidd-bench all --out docs/bench

# Coverage-guided fuzzing (atheris) of the image and PointCloud2 decoders, FUZZ_SECONDS per
# target, from the committed seeds in fuzz/corpus; new inputs and crashes go to FUZZ_WORK.
FUZZ_SECONDS ?= 600
FUZZ_WORK ?= /tmp/clidd-fuzz
fuzz: $(STAMP)
	$(PY) -m pip install --quiet -r requirements/fuzz.txt
	for target in image pointcloud; do \
		mkdir -p $(FUZZ_WORK)/$$target && \
		$(PY) fuzz/fuzz_$$target.py $(FUZZ_WORK)/$$target fuzz/corpus/$$target \
			-max_total_time=$(FUZZ_SECONDS) -artifact_prefix=$(FUZZ_WORK)/$$target- || exit 1; \
	done

lint: $(STAMP)
	$(VENV)/bin/ruff check clidd_ros msg_adapters test

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
