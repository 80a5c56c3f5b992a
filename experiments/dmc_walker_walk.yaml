# The field's DeepMind Control benchmark (PEBBLE, SURF, RUNE, QPA, RIME report dmc:walker-walk with
# 1000 labels): PEBBLE and its successors against SAC on the true reward.
#
#   pbrl sweep experiments/dmc_walker_walk.yaml
#   pbrl sweep report runs/sweeps/dmc_walker_walk
#
# Quick size (this file, for a 2-core machine): 20,000 env steps, 100 labels, 2 seeds; it shows
# the runs work, not the papers' figures. Full size, the papers': local.steps: 500000,
# local.budget: 1000, seeds: 10 (500,000 SAC updates a run: run it with --cluster on more hosts).
name: dmc_walker_walk
base:
  local: {env: dmc:walker-walk, steps: 20000, budget: 100}
  learner: {eval_every_steps: 5000, eval_episodes: 3}
settings:
  pebble: {local.method: pebble}
  surf: {local.method: surf}
  rune: {local.method: rune}
  qpa: {local.method: qpa}
  rime: {local.method: rime}
  sac-true-reward: {local.method: sac}
seeds: 2
