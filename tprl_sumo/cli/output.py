"""How the `tprl` commands print results: one JSON object (`--json`) or `key: value` lines."""

from __future__ import annotations

import json
from typing import Any

__all__ = ["print_json", "emit"]


def print_json(obj: Any) -> None:
    """One JSON object on one line (what scripts parse)."""
    print(json.dumps(obj, indent=None, sort_keys=False))


def emit(res: dict[str, Any], as_json: bool) -> None:
    """A result dict as JSON or as `key: value` lines."""
    if as_json:
        print_json(res)
    else:
        for k, v in res.items():
            print(f"{k}: {v}")
