# Role settings for a preference run on HalfCheetah-v5, read by every role of the cluster files
# (--config; each role reads its own section). The same sections work in `pbrl local --config`.
learner:
  algo: sac
  env: HalfCheetah-v5
  reward: model                 # the reward service's learned reward (PEBBLE relabeling)
  total_env_steps: 100000
  eval_every_steps: 10000
  sac: {learning_starts: 5000}
actor:
  env: HalfCheetah-v5
  num_envs: 1
  seed_steps: 2500              # per actor: two actors make the learner's 5000 random steps
reward_service:
  budget_total: 1000
  budget_per_round: 100
  round_every_steps: 7500
  acquisition: disagreement
labeler:
  teacher: oracle
