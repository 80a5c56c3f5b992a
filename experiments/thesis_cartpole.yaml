# The active-reward-modelling thesis's CartPole (§6.1-6.4): labels needed to solve CartPole-v1
# (eval return >= 475 over 10 episodes) with each acquisition function, acquisition size 1 and
# the reward model retrained from scratch after every label (its Algorithm 4).
#
#   pbrl sweep experiments/thesis_cartpole.yaml
#   pbrl sweep report runs/sweeps/thesis_cartpole --threshold 475
#
# As the thesis counts it, the labels a run needs are the fewest after which the agent, trained
# on the reward model they give, solves the task: so each acquisition function runs with a
# budget of 10 and of 20 labels, all asked early (one per 256 env steps from step 1,024: all 20
# by step 6,000), and the agent then trains on to 30,000 steps. A seed needs <= 10 labels if its
# 10-label run solves (eval return >= 475 at any evaluation), <= 20 if its 20-label run does,
# more otherwise. bench/thesis_cartpole.py reads the sweep and prints the median per function.
#
# Quick size (this file): 5 seeds. The thesis's: 20 seeds (`seeds: 20`), budgets up to 100; it
# solved CartPole with about 30 labels and found no acquisition function better than uniform.
name: thesis_cartpole
base:
  local: {env: CartPole-v1, method: prefppo, steps: 30000, budget: 20}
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
    round_every_steps: 256
    budget_per_round: 1
  learner:
    eval_every_steps: 1024
    eval_episodes: 10
    ppo: {rollout_steps: 1024, minibatch_size: 256, epochs: 4, entropy_coeff: 0.01, lr: 2.5e-4}
grid:
  reward_service.acquisition: [uniform, bald, entropy, variation_ratio, disagreement]
  local.budget: [10, 20]
settings:
  # the zero-label control: a fixed untrained reward model. CartPole's episodes end when the pole
  # falls, so any reward that is positive where the pole is up teaches balancing: what a
  # preference run shows is what it gets beyond this
  zero-label: {local.reward: untrained}
seeds: 5
