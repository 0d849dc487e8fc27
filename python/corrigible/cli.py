"""The `corrigible` command."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys


def _progress(quiet: bool):
    if quiet:
        return None
    return lambda msg: print(f"  .. {msg}", file=sys.stderr, flush=True)


def _example(args: argparse.Namespace) -> int:
    from . import example

    print("corrigible example: loading the Panda and solving ...", file=sys.stderr)
    results = example.run()
    if args.json:
        print(json.dumps([dataclasses.asdict(r) for r in results], indent=2))
    else:
        print(example.format_report(results))
    return 0


def _scenarios(args: argparse.Namespace) -> int:
    from .scenario import bundled, parse

    for name, text in bundled().items():
        s = parse(text, name)
        first = s.description.split(". ")[0].rstrip(".") if s.description else ""
        print(f"{name:<18} {first}")
    return 0


def _run(args: argparse.Namespace) -> int:
    from .runner import format_report, run_scenario
    from .scenario import load

    scenario = load(args.scenario)
    say = _progress(args.json)
    if say:
        say(
            f"scenario '{scenario.name}': {'PyBullet GUI' if args.gui else 'headless'}"
            + ("" if not args.no_sim else ", no simulation (exact pushes)")
        )
    result = run_scenario(
        scenario, simulate=not args.no_sim, gui=args.gui, repair=not args.no_repair, progress=say
    )
    if args.json:
        print(json.dumps(result.to_json(), indent=2))
    else:
        print(format_report(scenario, result))
    return 0


#: The paper's experiment (Section V), in the order it tells it.
DEMO_SCENARIOS = ("vase", "laptop_moved", "missing_feature")


def _demo(args: argparse.Namespace) -> int:
    from .runner import format_report, run_scenario
    from .scenario import load

    say = _progress(args.json)
    results = {}
    for name in DEMO_SCENARIOS:
        scenario = load(name)
        if say:
            say(f"scenario '{scenario.name}' ...")
        results[name] = (
            scenario,
            run_scenario(scenario, simulate=not args.no_sim, repair=True, progress=say),
        )
    if args.json:
        print(json.dumps({n: r.to_json() for n, (_, r) in results.items()}, indent=2))
        return 0
    for scenario, result in results.values():
        print(format_report(scenario, result))
        print()
    print(
        f"{'scenario':<18} {'beta-hat':>9} {'decision':>11} {'repaired':>16} {'beta after':>11}"
        f" {'true cost':>10} {'after':>8}"
    )
    for name, (_, r) in results.items():
        c = r.corrections[0] if r.corrections else None
        if c is None:
            print(f"{name:<18} (no correction)")
            continue
        x = c.extra
        fixed = ", ".join(x.get("realigned", []) + x.get("learned", [])) or "-"
        after = x.get("beta_after")
        print(
            f"{name:<18} {x.get('beta_detected', c.beta):9.4g} {x.get('decision', '-'):>11} "
            f"{fixed:>16} {after if after is None else format(after, '.4g'):>11} "
            f"{r.true_cost_before:10.4f} {r.true_cost_after:8.4f}"
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="corrigible",
        description="Learn from physical corrections; detect when the robot's features cannot "
        "explain them.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    ex = sub.add_parser("example", help="Algorithm 1's detect-and-update step on the Panda")
    ex.add_argument("--json", action="store_true", help="print the results as JSON")
    ex.set_defaults(func=_example)
    sc = sub.add_parser("scenarios", help="list the bundled scenarios")
    sc.set_defaults(func=_scenarios)
    run = sub.add_parser("run", help="run Algorithm 1 on a scenario (a bundled name or a file)")
    run.add_argument("scenario", help="bundled scenario name (see `corrigible scenarios`) or path")
    run.add_argument("--json", action="store_true", help="print one JSON object")
    run.add_argument("--gui", action="store_true", help="show the PyBullet GUI")
    run.add_argument(
        "--no-sim",
        action="store_true",
        help="skip PyBullet: use the human's exact push instead of sensed torques",
    )
    run.add_argument(
        "--no-repair",
        action="store_true",
        help="Algorithm 1 only: no diagnosis, realignment or feature learning",
    )
    run.set_defaults(func=_run)
    demo = sub.add_parser("demo", help="the paper's experiment on the bundled scenarios (headless)")
    demo.add_argument("--json", action="store_true", help="print one JSON object")
    demo.add_argument("--no-sim", action="store_true", help="skip PyBullet (exact pushes)")
    demo.set_defaults(func=_demo)
    args = parser.parse_args(argv)
    from .errors import Error

    try:
        return args.func(args)
    except Error as e:
        print(f"corrigible: error: {type(e).__name__}: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
