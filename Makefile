# Two commands do all set-up by themselves: `make demo` and `make test`.
# The first run creates .venv/ with a Python >= 3.12 and installs the project (a few minutes);
# later runs reuse it and start in seconds.
PY := .venv/bin/python
export PYTHONUNBUFFERED := 1

.PHONY: setup demo test test-quick lint clean

setup:
	@./scripts/setup_env.sh

demo: setup
	$(PY) -m lerobot_sfm.cli demo --out outputs/demo

test: setup
	$(PY) -m pytest

test-quick: setup
	$(PY) -m pytest -m "not slow"

lint: setup
	$(PY) -m ruff check . && $(PY) -m ruff format --check .

clean:
	rm -rf outputs .pytest_cache .ruff_cache
