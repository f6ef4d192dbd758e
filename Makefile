# The two commands of the README. Each one sets up what it needs (idempotent), then runs.
PY := .venv/bin/python

.PHONY: setup demo test bench

setup:
	bash scripts/setup.sh

# FORGE-Tree (MCTD at budgets 1 and 16, guided by the scene graph, its candidates ranked by the shipped plan value)
# against the Diffusion Policy baseline (the same head's plain sampler) on PickCube, with the shipped ee100 head's
# settings (recipes/config/task/pick_cube_ee.yaml); 20 evaluation episodes each.
# One torch thread: the head is small, and more threads than free cores made planning ~10x slower.
demo: setup
	OMP_NUM_THREADS=1 $(PY) recipes/evaluate.py task=pick_cube_ee episodes=20 out_dir=results/demo

test: setup
	$(PY) -m pytest -q

bench: setup
	for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done
