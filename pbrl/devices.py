"""The torch device a role computes on: ``device: auto|cpu|cuda|cuda:N`` in its config.

``auto`` is CUDA when torch sees a GPU, else the CPU. A name torch cannot use here (``cuda`` on a
machine without one, ``cuda:3`` on a machine with two) is refused with the reason, before the role
starts, rather than failing at the first tensor.
"""

from __future__ import annotations

import re

from pbrl.config import ConfigError

_NAME = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


def check(name: str, where: str = "device") -> str:
    """``name`` if it is a device name pbrl takes (without importing torch), else ConfigError."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ConfigError(f"{where} {name!r} must be auto, cpu, cuda or cuda:N")
    return name


def resolve(name: str, where: str = "device"):
    """The torch.device for a checked name on this machine."""
    import torch

    check(name, where)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"{where} {name!r}: torch sees no CUDA device on this machine "
                              "(use auto or cpu)")
        index = device.index or 0
        if index >= torch.cuda.device_count():
            raise ConfigError(f"{where} {name!r}: this machine has {torch.cuda.device_count()} "
                              "CUDA device(s)")
    return device
