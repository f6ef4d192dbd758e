# The two commands of the README. Each one sets up what it needs (idempotent), then runs.
PY := .venv/bin/python

.PHONY: setup demo test bench

setup:
	bash scripts/setup.sh

# FORGE-Tree (DF+MCTD) against the Diffusion Policy baseline on StackCube, shipped checkpoints.
# One torch thread: the head is small, and more threads than free cores made planning ~10x slower.
demo: setup
	OMP_NUM_THREADS=1 $(PY) recipes/evaluate.py env_id=StackCube-v1 episodes=6 variants=[diffusion_policy,mctd] budgets=[1,16] heads.mctd=full_sequence \
		policy.diffusion_policy_eta=1.0 policy.refine_steps=15 policy.refine_rate=0.02 policy.refine_mode=normalized \
		+ranking.predicates.tracking_gain=0.4 +ranking.predicates.on_top_horizontal_tolerance=0.01 out_dir=results/demo

test: setup
	$(PY) -m pytest -q

bench: setup
	for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done
