"""Launching: local mode, multi-machine launch and example cluster files."""
