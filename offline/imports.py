"""``pbrl offline import minari|labels``: bring the field's data into pbrl logs.

    pbrl offline import minari PATH --out LOG.mcap        # a local Minari data set folder
    pbrl offline import labels FILE --log LOG.mcap        # Uni-RLHF JSON/pickle, or CSV labels

The result is an ordinary pbrl log: every offline command, ``pbrl report`` and ``pbrl replay``
read it as they read a recorded run.
"""

from __future__ import annotations

import importlib
import sys

KINDS = {
    "minari": ("offline.import_minari", "a local Minari data set folder -> a new pbrl log"),
    "labels": ("offline.import_labels", "preference labels (Uni-RLHF JSON/pickle, CSV) -> queries and labels in a log"),
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in KINDS:
        lines = [f"  pbrl offline import {k:<7} {text}" for k, (_, text) in KINDS.items()]
        print(__doc__.strip() + "\n\n" + "\n".join(lines), file=sys.stderr if argv else sys.stdout)
        return 0 if not argv or argv[0] in ("-h", "--help") else 2
    module = importlib.import_module(KINDS[argv[0]][0])
    return module.main(argv[1:])
