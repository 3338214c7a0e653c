# The two commands a new user runs: `make run` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install run test bench clean

install: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[test]'
	@# Mitsuba's LLVM variants need a libLLVM that lowers llvm.maximum (LLVM >= 16); Debian 12 ships 15.
	@if ls /usr/lib/*/libLLVM-19.so* >/dev/null 2>&1 || ls /usr/lib/llvm-19/lib/libLLVM* >/dev/null 2>&1; then :; \
	elif command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19 >/dev/null) \
	  || echo "craternav: could not install libllvm19; rendering falls back to Mitsuba's slower scalar variant"; \
	else echo "craternav: libllvm19 not installed (needs apt and root); rendering falls back to Mitsuba's slower scalar variant"; fi
	@touch $(STAMP)

run: install
	$(BIN)/craternav run scenes/default.toml --out out/default

test: install
	$(BIN)/python -m pytest -q

# bench_detect scores the default run's rendered frames: render them first on a clean tree.
bench: install
	@test -f out/default/summary.json || $(MAKE) run
	@set -e; for f in benchmarks/bench_*.py; do echo "== $$f"; $(BIN)/python $$f; done

clean:
	rm -rf $(VENV) out build *.egg-info .pytest_cache
