# Two commands set everything up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# Usage analytics stay off: rerun's viewer/CLI is told `analytics disable` at install, and its
# SDK's own performance telemetry is off by environment.
export TELEMETRY_ENABLED := false

.PHONY: test demo venv clean csharp-test

venv: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	@$(BIN)/python -m pip install -q --upgrade pip
	@$(BIN)/python -m pip install -q -e ".[test]"
	@$(BIN)/rerun analytics disable >/dev/null 2>&1 || true
	@touch $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q
	@$(MAKE) --no-print-directory csharp-test

csharp-test:
	@if command -v mcs >/dev/null 2>&1 && command -v mono >/dev/null 2>&1 && [ -x unity_bridge/unity/Tests/run-mono.sh ]; then \
		unity_bridge/unity/Tests/run-mono.sh; \
	else \
		echo "C# tests SKIPPED: mono (mcs) is not installed here; .ci/run installs it (apt-get install mono-mcs libnewtonsoft-json-cil-dev nunit-console libnunit-cil-dev)."; \
	fi

demo: $(STAMP)
	$(BIN)/comanip demo

clean:
	rm -rf $(VENV) build *.egg-info
