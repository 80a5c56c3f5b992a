"""The actor role: steps environments with the newest policy and publishes trajectory chunks."""
