# facestudio: the only entry points a newcomer needs.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
APT_PACKAGES := mrcal python3-mrcal libegl1 libgl1-mesa-dri chromium chromium-driver libjs-three
DATASET ?= datasets/demo.yaml
# pytest-xdist workers (tests/conftest.py: they share one tiny run); the 15-minute budget is for 2 cores
TEST_WORKERS ?= 2

.PHONY: setup system-packages demo test bench report clean

setup: $(STAMP) system-packages

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[dev]'
	touch $@

# System packages via apt when root on Debian; otherwise print the command and go on.
system-packages:
	@missing=$$(for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	missing=$$(echo $$missing); \
	if [ -z "$$missing" ]; then exit 0; fi; \
	if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo "installing system packages: $$missing"; \
	  DEBIAN_FRONTEND=noninteractive apt-get install -y -q $$missing >/dev/null 2>&1 || \
	  { apt-get update -q >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -q $$missing; }; \
	else \
	  echo "facestudio: missing system packages; install them with: sudo apt-get install -y $$missing"; \
	fi

demo: setup
	$(BIN)/facestudio run --dataset $(DATASET)
	$(BIN)/facestudio report --dataset $(DATASET) --out report
	mkdir -p clips
	$(BIN)/facestudio animate --dataset $(DATASET) --text Italien --explain --out clips/italien.mp4 --export clips/italien
	@echo "QA report: report/index.html"
	@echo "clip of \"Italien\": clips/italien.mp4 (exports: clips/italien/)"

test: setup
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder

bench: setup
	$(BIN)/facestudio bench --json bench.json

report: setup
	$(BIN)/facestudio report --dataset $(DATASET) --out report

clean:
	rm -rf .facestudio report clips bench.json
