# MiniGrid's LavaGap (the standard version of the thesis's lava gridworld): PPO on a reward
# learned from the oracle's preferences, uniform against BALD acquisition, beside PPO on the true
# reward.
#
#   pbrl sweep experiments/minigrid_lavagap.yaml
#   pbrl sweep report runs/sweeps/minigrid_lavagap --threshold 0.9
#
# Quick size: MiniGrid-LavaGapS5-v0, 30,000 env steps, 100 labels, 3 seeds. Full size:
# MiniGrid-LavaGapS7-v0 (set local.env), 200,000 steps, 500 labels, 10 seeds.
name: minigrid_lavagap
base:
  local: {env: MiniGrid-LavaGapS5-v0, method: prefppo, steps: 30000, budget: 100}
  reward_service: {segment_length: 10, short_tail: pad, oversampling: 10}
  learner:
    eval_every_steps: 2048
    eval_episodes: 10
    ppo: {rollout_steps: 1024, minibatch_size: 256, epochs: 4, entropy_coeff: 0.01, lr: 2.5e-4}
settings:
  uniform: {reward_service.acquisition: uniform}
  bald: {reward_service.acquisition: bald}
  true-reward: {local.reward: env}
seeds: 3
