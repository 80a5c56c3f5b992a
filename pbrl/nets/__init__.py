"""The networks several roles share: the policy, the reward models, PEBBLE's state-entropy reward."""
