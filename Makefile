# The README's two commands: `make demo` (main job on built-in defaults) and `make test`.
.PHONY: setup demo test test-all bench clean-demo

setup:
	bash scripts/setup.sh

demo: setup
	.venv/bin/python scripts/demo.py

# Fast suite (everything but the `slow` marker) plus the browser test; CI runs this.
test:
	bash scripts/setup.sh --browser
	.venv/bin/python -m pytest -m "not slow" -q

test-all:
	bash scripts/setup.sh --browser
	.venv/bin/python -m pytest -q

bench: setup
	.venv/bin/python -m bench.run_all
