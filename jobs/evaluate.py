"""Deploy finished fits again: ``python jobs/evaluate.py --run RUN_ID | --checkpoint PATH
[--split test|validation] [--tasks 80,81] [--quality low,high] [--episodes N]``.

``--run`` takes an MLflow study run (every fit of it) or a train run (one fit). The fits' own config
says which dataset they deploy on (found in storage, or generated again); the table is printed in the
sweep's shape and logged as an ``eval`` run nested under the source run.
"""

from __future__ import annotations

import os

os.environ.setdefault("RAY_DEDUP_LOGS", "0")

import sys  # noqa: E402

from icprl.app import reevaluate  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    args = reevaluate.parser(__doc__).parse_args(argv)
    try:
        return reevaluate.run(args)
    except reevaluate.EvaluateError as e:
        print(f"evaluate.py: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
