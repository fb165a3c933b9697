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

# compileall: an editable install writes no bytecode, and a shell with PYTHONDONTWRITEBYTECODE=1
# would compile every module from source at each cold start (issue 12: ~0.3-1 s of `plan`)
$(STAMP_RUN): pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q -e .
	$(BIN)/python -m compileall -q deepmp_edge safety export
	touch $@

$(STAMP_TRAIN): pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q -e '.[train,dev,sim]'
	$(BIN)/python -m compileall -q deepmp_edge safety export
	touch $@ $(STAMP_RUN)

## demo: install the runtime (no torch) and run the main job on the embedded default
demo: $(STAMP_RUN)
	$(BIN)/deepmp-edge demo --out out/demo

## test: install runtime + training, test and simulator (MuJoCo) extras, print the quick benchmarks, run the whole test suite
## on TEST_WORKERS pytest-xdist processes (the CI box's 2 cores; --dist loadfile keeps a file's module fixtures in
## one worker; tests/conftest.py shares the generated datasets between workers and caps torch threads per worker)
TEST_WORKERS ?= 2
test: $(STAMP_TRAIN)
	$(BIN)/deepmp-edge bench latency --quick --out out/bench-quick
	$(BIN)/deepmp-edge bench accuracy --quick --out out/bench-quick
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile tests

## bench: the quick benchmarks CI prints
bench: $(STAMP_TRAIN)
	$(BIN)/deepmp-edge bench latency --quick
	$(BIN)/deepmp-edge bench accuracy --quick

## mutation: mutation testing of safety/ with mutmut (long, not in CI: about an hour on 2 shared cores): a seeded
## random sample of 300 mutants stratified over every rule file of safety/ (score estimated per file and overall
## with 95 % Wilson CIs), 2 workers, timeouts re-run, plus the property tests' case counts; writes
## benchmarks/results/mutation.md. The design's defaults are in benchmarks/mutation.py; e.g.
## make mutation MUTATION_ARGS='--sample 600 --census gate.looser_fields'
mutation: $(STAMP_TRAIN)
	$(BIN)/python benchmarks/mutation.py --fuzz $(MUTATION_ARGS)

clean:
	rm -rf $(VENV) out .pytest_cache
