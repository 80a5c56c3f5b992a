"""Configuration shared by every process: how it joins the bus.

Every process command takes ``--mode``, ``--connect`` and ``--listen`` (repeatable), or the same
keys from a YAML file given with ``--config``; flags override the file.

    mode: client                     # peer | client | router
    connect: [tcp/10.0.0.1:7447]
    listen: []
    multicast_scouting: false
    zenoh_config: deploy/tls.json5   # optional: a full zenoh config file, for TLS and the like
    certs: runs/r1/certs             # optional: the run's certificates (pbrl certs); the process
                                     # joins over mutual TLS as <role>/<id> (deploy/SECURITY.md)
    max_message_bytes: 67108864      # larger messages are dropped by zenoh and refused by pbrl
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

import yaml

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
MODES = ("peer", "client", "router")


# dataclass field metadata: the value is an env spec, an id or a mapping (pbrl.envs), which
# from_dict passes on as it is and the config's __post_init__ turns into its key
ENV_SPEC = {"env_spec": True}


class ConfigError(ValueError):
    """A configuration that cannot work; the text names the key and what to do."""


@dataclass
class BusConfig:
    mode: str = "client"
    connect: list[str] = field(default_factory=lambda: [DEFAULT_ROUTER])
    listen: list[str] = field(default_factory=list)
    multicast_scouting: bool = False
    zenoh_config: str | None = None
    certs: str = ""   # a pbrl certs folder: TLS with this process's own certificate (ROLE/ID)
    # zenoh drops a message larger than this when it reassembles it (its own default is 1 GiB);
    # a subscriber also refuses a payload over it
    max_message_bytes: int = 64 << 20

    def __post_init__(self):
        if self.mode not in MODES:
            raise ConfigError(f"mode {self.mode!r} is not one of {', '.join(MODES)}")
        for key in ("connect", "listen"):
            value = getattr(self, key)
            if isinstance(value, str):
                setattr(self, key, [value])
            for endpoint in getattr(self, key):
                if "/" not in endpoint:
                    raise ConfigError(
                        f"{key} endpoint {endpoint!r} needs a protocol, e.g. tcp/127.0.0.1:7447"
                    )

    def to_zenoh_json(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "connect/endpoints": self.connect,
            "listen/endpoints": self.listen,
            "scouting/multicast/enabled": self.multicast_scouting,
            "transport/link/rx/max_message_size": self.max_message_bytes,
        }


def load_yaml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc.strerror}") from None
    try:
        data = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {path} is not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping of keys, not {type(data).__name__}")
    return data


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("bus (zenoh)")
    group.add_argument("--config", help="YAML file with mode/connect/listen and role settings")
    group.add_argument("--mode", choices=("peer", "client"), help="zenoh mode (default client)")
    group.add_argument(
        "--connect", action="append", metavar="ENDPOINT",
        help=f"endpoint to connect to, repeatable (default {DEFAULT_ROUTER})",
    )
    group.add_argument(
        "--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on, repeatable"
    )
    group.add_argument("--certs", metavar="DIR",
                       help="the run's certificates (pbrl certs): join over mutual TLS as ROLE/ID")


def bus_config_from_args(
    args: argparse.Namespace, mode: str | None = None, defaults: dict[str, Any] | None = None
) -> BusConfig:
    """BusConfig from ``defaults``, then the config file (if any), then flags."""
    file_values = load_yaml(args.config) if getattr(args, "config", None) else {}
    known = {f.name for f in fields(BusConfig)}
    values = dict(defaults or {})
    values.update({k: v for k, v in file_values.items() if k in known})
    for key in ("mode", "connect", "listen", "certs"):
        flag = getattr(args, key, None)
        if flag is not None:
            values[key] = flag
    if mode is not None:
        values["mode"] = mode
    return BusConfig(**values)


def from_dict(cls, values: dict[str, Any] | None, where: str):
    """Build a config dataclass from a mapping, refusing unknown keys and bad types; a field whose
    default is itself a dataclass is read from a nested mapping, a field marked ``ENV_SPEC`` is an
    env spec (an id or a mapping: pbrl.envs) that the config itself checks.

    ``where`` names the section in errors, e.g. "learner.sac"."""
    values = dict(values or {})
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ConfigError(
            f"unknown key(s) {', '.join(unknown)} in {where}; known keys: {', '.join(sorted(known))}"
        )
    defaults = cls()
    for name, value in values.items():
        default = getattr(defaults, name)
        if known[name].metadata.get("env_spec"):
            continue
        if is_dataclass(default):
            if not isinstance(value, dict):
                raise ConfigError(f"{where}.{name} must be a mapping of keys, not {value!r}")
            values[name] = from_dict(type(default), value, f"{where}.{name}")
        else:
            values[name] = _coerce(value, default, f"{where}.{name}")
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _coerce(value: Any, default: Any, where: str) -> Any:
    if default is None or value is None:
        return value
    kind = type(default)
    if kind is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{where} must be true or false, not {value!r}")
    if kind in (int, float):
        if isinstance(value, bool):
            raise ConfigError(f"{where} must be a number, not {value!r}")
        try:
            number = float(value) if kind is float else value
            if kind is int:
                if isinstance(value, float) and not value.is_integer():
                    raise ValueError
                number = int(float(value)) if isinstance(value, str) else int(value)
            return number
        except (TypeError, ValueError):
            raise ConfigError(f"{where} must be {'an integer' if kind is int else 'a number'}, "
                              f"not {value!r}") from None
    if kind in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} must be a list, not {value!r}")
        return kind(value)
    if kind is str and not isinstance(value, str):
        raise ConfigError(f"{where} must be a string, not {value!r}")
    return value


def parse_overrides(pairs: list[str] | None) -> dict[str, Any]:
    """``["sac.lr=1e-3", "seed=3"]`` -> ``{"sac": {"lr": "1e-3"}, "seed": "3"}`` (YAML-parsed values)."""
    out: dict[str, Any] = {}
    for pair in pairs or []:
        key, sep, raw = pair.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set {pair!r}: expected KEY=VALUE, e.g. --set sac.lr=1e-3")
        node = out
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = yaml.safe_load(raw)
    return out


def merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    """Deep merge of two nested mappings; ``extra`` wins."""
    out = dict(base)
    for k, v in extra.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out
