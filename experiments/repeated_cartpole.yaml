# The thesis's Repeated CartPole (§6.5): 50 copies of one pair join the 50 candidates of every
# acquisition. Uniform acquisition asks the copies about half the time; an acquisition function
# with good uncertainty estimates asks the pair once and then never again, because a label on it
# teaches nothing new. The reward service counts it: repeat_pair/asked, repeat_pair/asked_again,
# repeat_pair/fraction in its metrics (metrics/reward-service in the log).
#
#   pbrl sweep experiments/repeated_cartpole.yaml
#   pbrl sweep report runs/sweeps/repeated_cartpole --threshold 475
#
# Quick size: 4 seeds (the thesis: 20). The thesis found BALD unharmed and uniform much worse.
name: repeated_cartpole
base:
  local: {env: CartPole-v1, method: prefppo, steps: 40000, budget: 40}
  labeler: {label_reward: failure}
  reward_service:
    repeat_pair: 50
    state_only: true
    segment_length: 5
    short_tail: pad
    acquisition_size: 1
    oversampling: 50
    first_round_steps: 1024
    round_every_steps: 512
    budget_per_round: 1
  learner:
    eval_every_steps: 1024
    eval_episodes: 10
    ppo: {rollout_steps: 1024, minibatch_size: 256, epochs: 4, entropy_coeff: 0.01, lr: 2.5e-4}
grid:
  reward_service.acquisition: [uniform, bald]
seeds: 4
