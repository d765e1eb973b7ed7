# The README's two commands: `make demo` (main job on built-in defaults) and `make test`.
.PHONY: setup demo test test-all

setup:
	bash scripts/setup.sh

demo: setup
	.venv/bin/python scripts/demo.py

# Fast suite (everything but the `slow` marker) plus the browser test; CI runs this.
test:
	bash scripts/setup.sh --browser --test-kernels
	.venv/bin/python -m pytest -m "not slow" -q

test-all:
	bash scripts/setup.sh --browser --test-kernels
	.venv/bin/python -m pytest -q

# Benchmarks are separate scripts (minutes each); their commands and results are in docs/benchmarks.md.
