"""The learner role: SAC and PPO on trajectory chunks, publishing policy weights."""
