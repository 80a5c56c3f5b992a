# The thesis's §6.3: BALD with acquisition size 1 against 10 (the reward model refitted between
# acquisitions either way). The thesis found size 10 worse: pairs individually informative,
# jointly redundant.
#
#   pbrl sweep experiments/thesis_cartpole_acquisition_size.yaml
#   pbrl sweep report runs/sweeps/thesis_cartpole_acquisition_size --threshold 475
#
# Quick size: 4 seeds (the thesis: 20 for size 10, 6 for size 1).
name: thesis_cartpole_acquisition_size
base:
  local: {env: CartPole-v1, method: prefppo, steps: 40000, budget: 40}
  labeler: {label_reward: failure}
  reward_service:
    acquisition: bald
    state_only: true
    segment_length: 5
    short_tail: pad
    oversampling: 10
    first_round_steps: 1024
    round_every_steps: 5120
    budget_per_round: 10
  learner:
    eval_every_steps: 1024
    eval_episodes: 10
    ppo: {rollout_steps: 1024, minibatch_size: 256, epochs: 4, entropy_coeff: 0.01, lr: 2.5e-4}
grid:
  reward_service.acquisition_size: [1, 10]
seeds: 4
