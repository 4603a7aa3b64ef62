# The two commands of the README: `make demo` (main job on the simulated cell) and `make test`.
# Both set up .venv/ first (tools/setup.sh), so they work on a fresh machine with only Python.
.PHONY: setup demo test bench-grasp

setup:
	bash tools/setup.sh

demo: setup
	.venv/bin/cell demo --png out/demo.png

test: setup
	.venv/bin/python -m pytest -q

bench-grasp: setup
	.venv/bin/cell bench grasp --objects ../shared/data/objects/ycb --demos ../shared/data/demos/dexycb --json out/bench_grasp_ycb.json
