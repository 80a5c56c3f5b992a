"""pbrl: distributed preference-based reinforcement learning over zenoh, logged to MCAP."""

__version__ = "0.1.0"
