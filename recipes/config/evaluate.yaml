# Evaluate FORGE-Tree variants against the Diffusion Policy baseline on one ManiSkill task.
#   python recipes/evaluate.py task=stack_pyramid                      # the task's chosen settings
#   python recipes/evaluate.py env_id=PegInsertionSide-v1 episodes=8    # the same: env_id finds its task file
# Settings, lowest first: the library's defaults (policy.*, weights; print them with --cfg job), this file,
# the `evaluate:` block of the task's file (config/task/<task>.yaml), the command line. A key only a task file
# sets (its ranking, tolerances) takes a + on the command line: +ranking.dynamics.tracking_gain=0.3
defaults:
  - _library              # the library's defaults of policy.* and weights.*, stored by recipes/evaluate.py
  - _self_
  - task: null            # a task file; null: the one whose name is env_id

env_id: ${oc.select:task.name,StackCube-v1}  # the task file's task, or StackCube-v1
episodes: 20
seed: 100000              # evaluation seeds are seed, seed+1, ...; demos use seeds from 0 (disjoint)
max_steps: null           # null: the task spec's evaluation limit (about twice the demo length)
num_workers: 1            # > 1: a TorchRL ParallelEnv of that many ManiSkill envs
processes: 1              # > 1: episodes on that many Ray actors (one env and one policy each), the episodes of
                          # processes=1 seed by seed: not part of a run's identity (a run resumes with another).
                          # Needs reseed_policy_each_episode and reconfigure_each_episode; not with num_workers > 1
ray_address: null         # with processes > 1: a running Ray cluster to join (e.g. auto); null starts a local one
variants: [diffusion_policy, mctd]  # also df, mctd_no_scene_graph, mctd_no_stage, and MCTD's equal-compute
                          # baselines best_of_n / random_of_n (N: policy.search.candidates, null = MCTD's plan NFE)
budgets: [1, 16]          # MCTD simulations per decision (used by the mctd* variants; best_of_n runs once)
checkpoint_dir: checkpoints/${env_id}
checkpoints:              # trained head per training mode, relative to checkpoint_dir
  stage: df_stage.pt
  full_sequence: dp_full_sequence.pt
  random_all: df_random_all.pt
heads:                    # which head (a key of checkpoints) each variant plans with, e.g. heads.mctd=full_sequence
  diffusion_policy: full_sequence
  df: stage
  mctd: stage
  mctd_no_scene_graph: stage
  mctd_no_stage: random_all
  best_of_n: ${heads.mctd}    # the baselines sample the head MCTD searches with
  random_of_n: ${heads.mctd}
policy:                   # ForgeTreePolicy's option groups (forge_tree/modules/policy/options.py): execution,
                          # sampling, search; their values are the library's unless a task file or the
                          # command line changes them, e.g. policy.sampling.refine_steps=15
  seed: 0                 # the policy's generator (restarted at every episode, see reseed_policy_each_episode)
variant_policy: {}        # per variant, changes to policy on top of it, e.g. +variant_policy.diffusion_policy.sampling.eta=0.0
rules:                    # execution rules (forge_tree/modules/policy/rules.py), each its options or null (off);
                          # every variant alike. {}: the rule with the library's options
  commit_through_release: {}  # holding and the plan releases at token k >= n_exec: execute through k + extra
  commit_to_goal: null    # the plan's goal relations are least at token k >= n_exec: execute through k + extra
  hold_when_satisfied: {} # while every goal relation holds in the observed scene, hold the arm where it is
predicates: {}            # overrides of the task's planner tolerances (PredicateOptions: +predicates.<name>=...)
# weights: the plan score's term weights, the library's (DEFAULT_WEIGHTS) unless changed, e.g. weights.approach=10.0
dynamics: {}              # overrides of the task's rollout dynamics (RolloutDynamics: tracking_gain, drag_*)
ranking:                  # what ranks the candidates of mctd, mctd_no_stage and best_of_n: the planner's scorer
  predicates: {}          # with these overrides on top, e.g. +ranking.dynamics.tracking_gain=0.4; the planner's
  dynamics: {}            # scorer still guides and refines. All empty: the planner's scorer ranks as it guides
  weights: {}
  value: null             # or a PlanValue file (benchmarks/plan_value_ranking.py train), Q(context, plan) fitted
                          # on the policy's play-outs, instead of any scorer's return (not with the overrides)
success_hold_steps: 10
reseed_policy_each_episode: true  # the policy's generator restarts at every episode from its seed + policy.seed:
                          # runs that differ in one option are paired episode by episode, and a run split
                          # over seed ranges equals the whole run. false: one stream over all episodes
                          # (runs before commit 9a64437, 2026-12-16, ran that way; docs/results.md)
reconfigure_each_episode: true  # rebuild the ManiSkill scene at every episode reset: without it an episode's
                          # dynamics depend on the episodes before it in the env (StackCube, commit a1dd270),
                          # so split and paired runs were not exact. false: the runs before a1dd270 (2026-12-16)
out_dir: results/${env_id}
video: false              # record the first episode of each run (needs rendering)
progress: true

hydra:
  run:
    dir: outputs/evaluate/${env_id}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
