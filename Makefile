# The two commands of the README. Each one sets up what it needs (idempotent), then runs.
PY := .venv/bin/python

.PHONY: setup demo test bench

setup:
	bash scripts/setup.sh

# FORGE-Tree (DF+MCTD) against the Diffusion Policy baseline on StackCube, shipped checkpoints.
# One torch thread: the head is small, and more threads than free cores made planning ~10x slower.
demo: setup
	OMP_NUM_THREADS=1 $(PY) recipes/evaluate.py env_id=StackCube-v1 episodes=6 variants=[diffusion_policy,mctd] budgets=[1,16] heads.mctd=full_sequence out_dir=results/demo

test: setup
	$(PY) -m pytest -q

bench: setup
	for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done
