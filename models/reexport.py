"""Export a model `rolle train` wrote again with this RollE's exporter: the same weights and
metadata in the current graph form (see rolle.train.model.for_export), checked against
torch before the file is written. An older model then runs as fast as a new one.

    python models/reexport.py OLD.onnx NEW.onnx    (needs rolle[train])
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    args = argv if argv is not None else sys.argv[1:]
    if len(args) != 2:
        print("usage: python models/reexport.py OLD.onnx NEW.onnx", file=sys.stderr)
        return 2
    from rolle.train.export import reexport

    src, dst = args
    if not Path(src).is_file():
        print(f"error: {src} does not exist", file=sys.stderr)
        return 2
    try:
        diff = reexport(src, dst)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {dst}: outputs within {diff:.1e} of {src}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
