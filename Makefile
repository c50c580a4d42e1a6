# Two commands do all set-up by themselves: `make demo` and `make test`.
# The first run creates .venv/ with a Python >= 3.12 and installs the project (a few minutes);
# later runs reuse it and start in seconds.
PY := .venv/bin/python
export PYTHONUNBUFFERED := 1

.PHONY: setup demo test test-quick lint lock clean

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

lock: setup  # pin constraints.txt to this environment (after a deliberate upgrade)
	{ grep '^#' constraints.txt; $(PY) -m pip freeze --exclude-editable; } > constraints.txt.new && mv constraints.txt.new constraints.txt

clean:
	rm -rf outputs .pytest_cache .ruff_cache
