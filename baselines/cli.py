"""``formation-train``: training of the learned controllers (DLPC, PPO).

No trainer is available yet in this release; the command explains that and exits with status 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``formation-train``; returns the exit status."""
    parser = argparse.ArgumentParser(prog="formation-train", description=__doc__.splitlines()[0])
    parser.add_argument("trainer", nargs="?", help="trainer to run (none available yet)")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    name = f" {args.trainer!r}" if args.trainer else ""
    print(f"formation-train: error: trainer{name} is not available yet (DLPC and PPO trainers are "
          "planned)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
