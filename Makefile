# gamps — set-up, tests, reproductions and benchmarks. Every target installs what it needs.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
GAMPS  := $(BIN)/gamps

.PHONY: install test test-slow table1 figure2 figure1 figure3-minigolf bench bench-quick clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -c constraints.txt -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)  ## create .venv and install gamps with its pinned dependencies

test: $(STAMP)  ## the default test suite (what CI runs)
	$(BIN)/python -m pytest -q

test-slow: $(STAMP)  ## the tests marked slow
	$(BIN)/python -m pytest -q -m slow

table1: $(STAMP)  ## reproduce Table 1 stage by stage into ./gamps-results
	$(GAMPS) collect --experiment table1
	$(GAMPS) fit-model --experiment table1 --weighting ml
	$(GAMPS) fit-model --experiment table1 --weighting gamps
	$(GAMPS) evaluate-gradient --experiment table1
	$(GAMPS) report table1 --experiment table1
	$(GAMPS) report table1 --experiment table1 --format markdown > gamps-results/table1.md

figure2: $(STAMP)  ## regenerate Figure 2 from scratch (fresh store under gamps-results/figure2)
	rm -rf gamps-results/figure2
	$(GAMPS) --home gamps-results/figure2 train --experiment figure2 --workers 2
	$(GAMPS) --home gamps-results/figure2 report curves --experiment figure2 --out figures

figure3-minigolf: $(STAMP)  ## regenerate Figure 3 (left) from scratch (fresh store under gamps-results/figure3-minigolf)
	rm -rf gamps-results/figure3-minigolf
	$(GAMPS) --home gamps-results/figure3-minigolf train --experiment figure3-minigolf --workers 2
	$(GAMPS) --home gamps-results/figure3-minigolf report curves --experiment figure3-minigolf --out figures

figure1: $(STAMP)  ## Figure 1b/1c: empirical vs GAMPS weight heatmaps
	$(GAMPS) collect gridworld --n 1000 --seed 0
	$(GAMPS) report weights --n 1000 --out figures

bench: $(STAMP)  ## timings of the protocols; prints them and saves gamps-results/bench.json
	$(BIN)/python -m gamps_cli.bench --out gamps-results/bench.json

bench-quick: $(STAMP)  ## the benchmarks without the long grids
	$(BIN)/python -m gamps_cli.bench --quick --skip-cli --out gamps-results/bench-quick.json

clean:
	rm -rf $(VENV) gamps-results .pytest_cache
