# The field's Meta-World benchmark (metaworld:button-press-v3 with 5000 labels, as PEBBLE, SURF, QPA and RIME
# report it): success rate of PEBBLE and its successors against SAC on the true reward.
#
#   pbrl sweep experiments/metaworld_button_press.yaml
#   pbrl sweep report runs/sweeps/metaworld_button_press
#
# Quick size (this file, for a 2-core machine): 20,000 env steps, 200 labels, 2 seeds; it shows
# the runs work, not the papers' figures. Full size, the papers': local.steps: 1000000,
# local.budget: 5000, seeds: 10.
name: metaworld_button_press
base:
  local: {env: metaworld:button-press-v3, steps: 20000, budget: 200}
  learner: {eval_every_steps: 5000, eval_episodes: 3}
settings:
  pebble: {local.method: pebble}
  surf: {local.method: surf}
  qpa: {local.method: qpa}
  rime: {local.method: rime}
  sac-true-reward: {local.method: sac}
seeds: 2
