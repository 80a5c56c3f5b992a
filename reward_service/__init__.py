"""The reward-service role: ensemble reward model, prediction serving and query selection."""
