# Two entry points for a fresh machine: `make demo` and `make test` (see README.md).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP_RUN   := $(VENV)/.installed-runtime
STAMP_TRAIN := $(VENV)/.installed-train

.PHONY: demo test bench mutation clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(STAMP_RUN): pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q -e .
	touch $@

$(STAMP_TRAIN): pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q -e '.[train,dev,sim]'
	touch $@ $(STAMP_RUN)

## demo: install the runtime (no torch) and run the main job on the embedded default
demo: $(STAMP_RUN)
	$(BIN)/deepmp-edge demo --out out/demo

## test: install runtime + training, test and simulator (MuJoCo) extras, print the quick benchmarks, run the whole test suite
test: $(STAMP_TRAIN)
	$(BIN)/deepmp-edge bench latency --quick --out out/bench-quick
	$(BIN)/deepmp-edge bench accuracy --quick --out out/bench-quick
	$(BIN)/python -m pytest -q tests

## bench: the quick benchmarks CI prints
bench: $(STAMP_TRAIN)
	$(BIN)/deepmp-edge bench latency --quick
	$(BIN)/deepmp-edge bench accuracy --quick

## mutation: mutation testing of the safety rules and the gate with mutmut (long, not in CI), writes
## benchmarks/results/mutation.md. Default: the recorded sample (117 mutants of verify/start/gate, the
## safety and gate rule tests); all of safety/: make mutation MUTATION_SCOPE= (many hours on 2 cores)
MUTATION_SCOPE ?= --files verify.py start.py gate.py --tests tests/safety/test_safety_rules.py tests/safety/test_gate_rules.py \
	--mutants $$(cat benchmarks/results/mutation-sample.txt)
mutation: $(STAMP_TRAIN)
	$(BIN)/python benchmarks/mutation.py --fuzz --jobs 4 $(MUTATION_SCOPE) $(MUTATION_ARGS)

clean:
	rm -rf $(VENV) out .pytest_cache
