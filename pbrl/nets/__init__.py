"""The networks several roles share: the policy, the reward models, PEBBLE's state-entropy reward."""

# reward_service.model -> the module whose RewardModel subclass registers that kind: the registry
# (pbrl.nets.reward_models) imports them the first time it is read, and this table is light, so
# the config side checks a name without torch. A new kind is its file and its line here.
REWARD_MODELS = {"mlp": "pbrl.nets.reward", "transformer": "pbrl.nets.preference_transformer"}
