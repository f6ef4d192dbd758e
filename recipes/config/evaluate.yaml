# Evaluate FORGE-Tree variants against the Diffusion Policy baseline on one ManiSkill task.
#   python recipes/evaluate.py env_id=StackCube-v1 episodes=100 variants=[diffusion_policy,df,mctd] budgets=[1,4,16,64]
env_id: StackCube-v1
episodes: 20
seed: 100000              # evaluation seeds are seed, seed+1, ...; demos use seeds from 0 (disjoint)
max_steps: null           # null: the task spec's evaluation limit (about twice the demo length)
num_workers: 1            # > 1: a TorchRL ParallelEnv of that many ManiSkill envs
variants: [diffusion_policy, df, mctd]
budgets: [1, 4, 16]       # MCTD simulations per decision (used by the mctd* variants)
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
policy:                   # ForgeTreePolicy options shared by all variants
  n_exec: 32              # tokens executed per replan; 32 beat 8 and 16 on tuning seeds 50000+ (docs/results.md)
  commit_to_release: 4    # N: holding and the plan releases at token k >= n_exec, execute through k + N
                          # (a head that plans its release beyond n_exec never releases; docs/results.md)
  commit_to_goal: null    # N: the plan's goal relations are least at token k >= n_exec: execute through k + N
                          # (PegInsertionSide: plans push into the hole after token 32; docs/results.md, session 9)
  goal_progress: 0.01     # the least drop of the summed violation below token n_exec - 1's that commit_to_goal acts on
  hold_when_satisfied: true  # while every goal relation holds in the observed scene, hold the arm (hold_target;
                          # gripper open where the goal asks for a release); every variant alike.
                          # StackCube, DP eta 1, 50 paired episodes: success 13 vs 11 without, at the end
                          # 12 vs 0 (docs/results.md, session 6)
  hold_target: observed   # a hold sends the arm joints observed at its first step; last_action (session 6)
                          # kept a hand pressed on the placed cube, which then jittered, never static
  warm_start_level: 1000  # replan from pure noise: on PickCube tuning seeds 50000-50019 a whole-window MCTD
                          # sample succeeded 8/20 from fresh windows, 2/20 warm-started at 600 (docs/results.md)
  num_inference_steps: 32
  stride: 4
  eta: 1.0
  diffusion_policy_eta: 0.0  # the baseline's DDIM stochasticity (1.0: as stochastic as DF / MCTD's sampler)
  refine_steps: 0         # smoothed gradient steps on each guided plan after denoising (df, mctd; PartialDenoise)
  refine_rate: 0.1        # their step size, times the child's guidance weight
  refine_max_step: null   # the most one step moves any token entry (standardized); null: unbounded
  refine_mode: smoothed   # normalized: plain gradient steps whose largest entry moves by refine_rate
  max_children: 8
  meta_actions:           # MCTD grid (MetaActionSpace options; null: the library's segment grid)
    lengths: [64]         # whole-window edits from the frontier: the full-sequence head never saw a
    start_window: 0       # window part clean, part noisy, and segment-wise sampling cost it success
    strides: [4]
    guidance: [0.0, 1.0]
    temperatures: [1.0, 0.75, 0.5, 0.25]
  planner_options:        # further MCTDPlanner options
    widen: false          # true: once every (terminal) child is visited, draw a new batch, so a budget
                          # above the child count adds candidates instead of re-scoring the same 8
    fresh_noise: false    # true: children re-draw their pure-noise tokens (they differ even at eta 0)
  seed: 0
predicates:               # overrides of the task's planner tolerances (PredicateOptions; add others: +predicates.<name>=...)
  attach_rotation: true   # held objects turn with the plan's wrist (false: they only translate, as in sessions 1-9)
weights: {}               # overrides of the plan score's ScoreWeights, e.g. +weights.path=1.0
ranking:                  # what ranks MCTD's candidates (mctd, mctd_no_stage): the graph above with these
  predicates: {}          # overrides on top, e.g. +ranking.predicates.tracking_gain=0.4; its potential
  weights: {}             # still guides and refines. Both empty: the planner's graph ranks as it guides
hold_tolerances: planner  # what policy.hold_when_satisfied judges the goal with: the planner's tolerances
                          # (predicates) or the task's success ones (success: ManiSkill's own geometry)
success_hold_steps: 10
reseed_policy_each_episode: true  # the policy's generator restarts at every episode from its seed + policy.seed:
                          # runs that differ in one option are paired episode by episode, and a run split
                          # over seed ranges equals the whole run. false: one stream over all episodes
                          # (sessions 1-5 ran that way; docs/results.md)
reconfigure_each_episode: true  # rebuild the ManiSkill scene at every episode reset: without it an episode's
                          # dynamics depend on the episodes before it in the env (StackCube, docs/results.md,
                          # session 7), so split and paired runs were not exact. false: sessions 1-6
out_dir: results/${env_id}
video: false              # record the first episode of each run (needs rendering)
progress: true

hydra:
  run:
    dir: outputs/evaluate/${env_id}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
