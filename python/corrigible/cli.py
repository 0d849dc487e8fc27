"""The `corrigible` command."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys


def _example(args: argparse.Namespace) -> int:
    from . import example

    print("corrigible example: loading the Panda and solving ...", file=sys.stderr)
    results = example.run()
    if args.json:
        print(json.dumps([dataclasses.asdict(r) for r in results], indent=2))
    else:
        print(example.format_report(results))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="corrigible",
        description="Learn from physical corrections; detect when the robot's features cannot explain them.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    ex = sub.add_parser(
        "example", help="run Algorithm 1's detect-and-update step on the Panda (headless)"
    )
    ex.add_argument("--json", action="store_true", help="print the results as JSON")
    ex.set_defaults(func=_example)
    args = parser.parse_args(argv)
    from .errors import Error

    try:
        return args.func(args)
    except Error as e:
        print(f"corrigible: error: {type(e).__name__}: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
