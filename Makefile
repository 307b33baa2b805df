# Everything a fresh machine needs: `make demo` and `make test` both install first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test test-all lint clean

$(STAMP): pyproject.toml constraints.txt
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -c constraints.txt torch==2.13.0
	$(BIN)/pip install -q -c constraints.txt -e '.[train,dev,cluster]'
	touch $(STAMP)

install: $(STAMP)

# The headline: the diagonal gait over the appearing-peg course with the shipped certified
# networks (lockstep, ~4 min here); report.json and the plots land in runs/demo.
demo: install
	$(BIN)/ultraslow run --scenario pegs --policy nn --out runs/demo
	@echo "demo: report and plots in runs/demo (report.json, trajectories_3d.png, com_error.png, placement.png)"

# The README's picture: the CoM and feet of the last `make demo` (about 100 kB).
docs/demo.png: runs/demo/trajectories_3d.png
	cp runs/demo/trajectories_3d.png docs/demo.png

test: install
	$(BIN)/python -m pytest -q

test-all: install
	$(BIN)/python -m pytest -q -m ''

lint: install
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) runs .pytest_cache
