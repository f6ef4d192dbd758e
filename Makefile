# The two commands of the README. Each one sets up what it needs (idempotent), then runs.
PY := .venv/bin/python

.PHONY: setup demo test bench

setup:
	bash scripts/setup.sh

# FORGE-Tree (DF+MCTD, budgets 1 and 16) against the Diffusion Policy baseline on StackCube, shipped checkpoints,
# with StackCube's chosen settings (recipes/config/task/stack_cube.yaml).
# One torch thread: the head is small, and more threads than free cores made planning ~10x slower.
demo: setup
	OMP_NUM_THREADS=1 $(PY) recipes/evaluate.py task=stack_cube episodes=6 out_dir=results/demo

test: setup
	$(PY) -m pytest -q

bench: setup
	for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done
