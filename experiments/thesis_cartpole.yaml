# The active-reward-modelling thesis's CartPole (§6.1-6.4): labels needed to solve CartPole-v1
# (eval return >= 475 over 10 episodes) with each acquisition function, acquisition size 1 and
# the reward model retrained from scratch after every label (its Algorithm 4).
#
#   pbrl sweep experiments/thesis_cartpole.yaml
#   pbrl sweep report runs/sweeps/thesis_cartpole --threshold 475
#
# Labels come one per 512 env steps from step 1,024 (40 by step 21,000) while PPO trains on the
# newest reward model; a run's "labels to solve" are the labels the reward service held at its
# first evaluation with a mean return >= 475 (10 episodes), and more than 40 if it never had one.
# bench/thesis.py reads the sweep and prints the median per function. (The thesis retrained its
# agent to convergence after each round instead; labels all asked at the start, before the
# agent has any experience, were measured not to work here: BENCHMARKS.md.)
#
# Quick size (this file): 40,000 env steps, 5 seeds. The thesis's: 20 seeds (`seeds: 20`); it
# solved CartPole with about 30 labels and found no acquisition function better than uniform.
name: thesis_cartpole
base:
  local: {env: CartPole-v1, method: prefppo, steps: 40000, budget: 40}
  labeler:
    label_reward: failure        # the thesis's synthetic annotator: 0 a step, -1 on failure
  reward_service:
    state_only: true             # failure is a property of the state
    segment_length: 5
    short_tail: pad              # keep each episode's last (failing) steps in the pool
    acquisition_size: 1
    oversampling: 50             # the thesis's 10 m_i candidates for rounds of m_i = 5
    retrain: scratch
    first_round_steps: 1024
    round_every_steps: 512
    budget_per_round: 1
  learner:
    eval_every_steps: 1024
    eval_episodes: 10
    ppo: {rollout_steps: 1024, minibatch_size: 256, epochs: 4, entropy_coeff: 0.01, lr: 2.5e-4}
grid:
  reward_service.acquisition: [uniform, bald, entropy, variation_ratio, disagreement]
settings:
  # the zero-label control: a fixed untrained reward model. CartPole's episodes end when the pole
  # falls, so any reward that is positive where the pole is up teaches balancing: what a
  # preference run shows is what it gets beyond this
  zero-label: {local.reward: untrained}
seeds: 5
