"""The car API: one narrow interface to the running car for every front-end.

    from rolle.car import Car, Refused, codes

The names are loaded on first use, so a client that needs only the codes
(`rolle pilot` on a laptop) does not load the car itself (onnxruntime and all).
"""

from __future__ import annotations

_NAMES = {
    "BusFault": "rolle.car.api",
    "Car": "rolle.car.api",
    "command_value": "rolle.car.api",
    "Session": "rolle.car.session",
    "Refused": "rolle.car.codes",
}

# A literal list, so that tools that read it without running it (type checkers, IDEs)
# see the names; `codes` is the submodule, found by `import *` as any submodule is.
__all__ = ["BusFault", "Car", "Refused", "Session", "codes", "command_value"]


def __getattr__(name: str):
    if name not in _NAMES:
        raise AttributeError(f"module 'rolle.car' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(_NAMES[name]), name)
