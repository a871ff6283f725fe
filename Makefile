# Two commands for a newcomer: `make demo` and `make test`.
# Both create .venv and install the project with its test extra when the venv
# is missing or pyproject.toml changed since the last install.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test install browser clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/gcs demo

# The dashboard's page tests drive Debian's chromium (Playwright's own browser download needs
# the internet). As root (CI) it is installed when missing; otherwise this says how, and the
# page tests skip (they fail under CI=true).
browser:
	@if command -v chromium >/dev/null 2>&1; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
		apt-get install -y chromium || { apt-get update && apt-get install -y chromium; }; \
	else \
		echo "make test: the dashboard page tests need chromium: sudo apt-get install -y chromium"; \
	fi

test: $(STAMP) browser
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -n 3 --dist loadgroup

clean:
	rm -rf $(VENV) runs .pytest_cache
