"""Out-of-tree code the reward service runs: ``reward_service.extensions``, a list of modules
(dotted names on the import path) or ``.py`` files (a path, relative ones from the working
directory), imported when the config is built and before the rest of it is checked, so that
what they register is there to be named: acquisition functions (reward_service.acquisition's
``register`` / ``register_score``) and fit methods (reward_service.fit_methods' ``register``).

    reward_service:
      extensions: [my_lab.acquisitions, experiments/confident.py]
      acquisition: confident

A module is imported once per process, whatever the number of configs naming it; a file is
imported as module ``pbrl_extension_<stem>_<hash of its path>``. An entry that cannot be imported
(missing, a syntax error, an exception while it runs) is a ConfigError naming it.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
from pathlib import Path
from types import ModuleType

from pbrl.config import ConfigError


def load(entries, key: str) -> list[ModuleType]:
    """Import each of ``entries`` (the config's ``key``), in order; returns the modules."""
    if not isinstance(entries, (list, tuple)):
        raise ConfigError(f"{key} must be a list of module names or .py files, not {entries!r}")
    return [_load_one(entry, key) for entry in entries]


def _load_one(entry, key: str) -> ModuleType:
    if not isinstance(entry, str) or not entry.strip():
        raise ConfigError(f"{key}: {entry!r} is not a module name or a .py file")
    try:
        return _import_file(Path(entry)) if entry.endswith(".py") else importlib.import_module(entry)
    except ConfigError as exc:
        raise ConfigError(f"{key}: {entry!r}: {exc}") from exc
    except Exception as exc:   # whatever importing it raised: ImportError, SyntaxError, its own
        raise ConfigError(f"{key}: {entry!r} could not be imported: {type(exc).__name__}: {exc}") from exc


def _import_file(path: Path) -> ModuleType:
    resolved = path.resolve()
    if not resolved.is_file():
        raise FileNotFoundError(f"no file {resolved}")
    digest = hashlib.sha1(str(resolved).encode()).hexdigest()[:12]
    name = f"pbrl_extension_{''.join(c if c.isalnum() else '_' for c in resolved.stem)}_{digest}"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, resolved)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module
