# The thesis's §6.2: retraining the reward model from scratch after each acquisition against
# fine-tuning it, with uniform and BALD acquisition; rounds of 5 labels (acquisition size 5).
#
#   pbrl sweep experiments/thesis_cartpole_retrain.yaml
#   pbrl sweep report runs/sweeps/thesis_cartpole_retrain --threshold 475
#
# Quick size: 4 seeds (the thesis: 20). The thesis found retraining better for both.
name: thesis_cartpole_retrain
base:
  local: {env: CartPole-v1, method: prefppo, steps: 40000, budget: 40}
  labeler: {label_reward: failure}
  reward_service:
    state_only: true
    segment_length: 5
    short_tail: pad
    acquisition_size: 5
    oversampling: 10
    first_round_steps: 1024
    round_every_steps: 2560
    budget_per_round: 5
  learner:
    eval_every_steps: 1024
    eval_episodes: 10
    ppo: {rollout_steps: 1024, minibatch_size: 256, epochs: 4, entropy_coeff: 0.01, lr: 2.5e-4}
grid:
  reward_service.acquisition: [uniform, bald]
  reward_service.retrain: [scratch, finetune]
seeds: 4
