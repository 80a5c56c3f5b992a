# The thesis's lava gridworld (§6.8, pbrl/LavaGrid-v0: 4x4, start top-left, goal bottom-left, lava
# beside it): single-step clips (segment length 1), the oracle labelling by the env's +1/-1, and
# random acquisition against mean std (disagreement), BALD and variation ratios with acquisition
# size 1, and BALD with size 10. The thesis found the active functions (but variation ratios)
# better than random: only ~1% of a random policy's steps reach the goal, and uniform pairs rarely
# contain one. Solved: mean return > 0.95 (the env and a deterministic policy are deterministic,
# so one evaluation episode is all 100 of the thesis's).
#
#   pbrl sweep experiments/thesis_lava_gridworld.yaml
#   pbrl sweep report runs/sweeps/thesis_lava_gridworld --threshold 0.95
#
# Quick size: 20,000 env steps, 40 labels, 5 seeds (the thesis: 3 seeds).
name: thesis_lava_gridworld
base:
  local: {env: pbrl/LavaGrid-v0, method: prefppo, steps: 20000, budget: 40}
  reward_service:
    segment_length: 1
    acquisition_size: 1
    oversampling: 50
    first_round_steps: 512
    round_every_steps: 256
    budget_per_round: 1
  learner:
    eval_every_steps: 512
    eval_episodes: 1
    ppo: {rollout_steps: 512, minibatch_size: 128, epochs: 4, entropy_coeff: 0.01, lr: 2.5e-4}
settings:
  uniform: {reward_service.acquisition: uniform}
  mean_std: {reward_service.acquisition: disagreement}
  bald: {reward_service.acquisition: bald}
  variation_ratio: {reward_service.acquisition: variation_ratio}
  bald-size10: {reward_service.acquisition: bald, reward_service.acquisition_size: 10,
                reward_service.round_every_steps: 2560, reward_service.budget_per_round: 10}
  # the zero-label control: a fixed untrained reward model. The goal and the lava both end an
  # episode, so a reward that is negative everywhere sends the agent to the nearer of the two:
  # a run can "solve" without learning what the goal is
  zero-label: {local.reward: untrained}
seeds: 5
