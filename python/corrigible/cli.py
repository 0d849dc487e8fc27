"""The `corrigible` command.

Bad input (a malformed scenario or calibration file, a count out of range) and
an output path that cannot be written end the command with one line on stderr,
``corrigible: error: ...``, and exit code 2, never a traceback. Output paths
are checked before the work starts. Anything else (a bug) keeps its traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

#: Most scenes per family `corrigible evaluate --n` accepts.
MAX_SCENES = 100_000
#: Most local worker processes `corrigible evaluate --workers` starts.
MAX_WORKERS = 256


def _count(value, flag: str, lo: int, hi: int) -> int:
    """`value` of option `flag` if lo <= value <= hi, else ParameterError."""
    from .errors import ParameterError

    if not lo <= value <= hi:
        raise ParameterError(f"{flag}: must be between {lo} and {hi}, got {value}")
    return value


def _writable_file(path: str, flag: str = "--out") -> None:
    """Check an output file before the work whose result it will hold."""
    from ._files import check_writable_file

    check_writable_file(path, flag)


def _writable_folder(path: str) -> None:
    """Check an output folder (it may not exist yet) before the work."""
    from ._files import check_writable_folder

    check_writable_folder(path, "--out")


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
    if args.model is not None:
        scenario = dataclasses.replace(scenario, learner_model=args.model)
    if args.seed is not None:
        scenario = dataclasses.replace(scenario, seed=_count(args.seed, "--seed", 0, 2**63 - 1))
    if args.interactive:
        from .errors import ParameterError
        from .interactive import Session
        from .runner import make_scene

        if not args.gui:
            raise ParameterError("--interactive: needs --gui (the arm is dragged with the mouse)")
        with make_scene(scenario, gui=True) as scene:
            Session(scenario, scene).run()
        return 0
    # Output paths are checked before the work whose results they will hold.
    if args.out is not None:
        _writable_folder(args.out)
        Path(args.out).mkdir(parents=True, exist_ok=True)  # --save may point into it
    if args.save is not None:
        _writable_file(args.save, "--save")
    say = _progress(args.json or args.quiet)
    if say:
        say(
            f"scenario '{scenario.name}': {'PyBullet GUI' if args.gui else 'headless'}"
            + ("" if not args.no_sim else ", no simulation (exact pushes)")
        )
    result = run_scenario(
        scenario,
        simulate=not args.no_sim,
        gui=args.gui,
        repair=not args.no_repair,
        progress=say,
        relevance=_relevance(args, scenario.learner_model),
        diagnosis=args.diagnosis,
        model=_share_model(args),
        gui_hold=args.gui_hold,
        ask=args.ask,
    )
    if args.save is not None:
        from . import persist

        persist.save(result.learner, args.save, urdf=scenario.urdf, ee_link=scenario.ee_link)
        if say:
            say(f"learner saved to {args.save} (corrigible.persist.load reads it)")
    if args.out is not None:
        written = _demo_figures({scenario.name: (scenario, result)}, args.out, say)
        if say:
            for path in written.get(scenario.name, []):
                say(f"wrote {path}")
    if args.json:
        print(json.dumps(result.to_json(), indent=2))
    else:
        print(format_report(scenario, result))
    return 0


#: The paper's experiment (Section V), in the order it tells it.
DEMO_SCENARIOS = ("vase", "laptop_moved", "missing_feature")


def _demo(args: argparse.Namespace) -> int:
    from .figures import format_table, table
    from .runner import run_scenario
    from .scenario import load

    _writable_folder(args.out)
    # The robot's features are the scenario's (frozen analytic copies in the
    # bundled ones), as `run` has them; --model learned trains them from traces
    # in the training layout first (FERL), which the moved-laptop case does not
    # survive (README, known limits).
    scenarios = [load(name) for name in DEMO_SCENARIOS]
    if args.model is not None:
        scenarios = [dataclasses.replace(s, learner_model=args.model) for s in scenarios]
    # The calibration is read once, before the first scenario runs.
    relevance = {m: _relevance(args, m) for m in {s.learner_model for s in scenarios}}
    say = _progress(args.json)
    results = {}
    for name, scenario in zip(DEMO_SCENARIOS, scenarios):
        if say:
            say(f"scenario '{scenario.name}' ...")
        results[name] = (
            scenario,
            run_scenario(
                scenario,
                simulate=not args.no_sim,
                repair=True,
                progress=say,
                relevance=relevance[scenario.learner_model],
                # The paper's procedure and its table (beta_Delta per feature);
                # `corrigible run` decides by the explained share instead.
                diagnosis="beta",
            ),
        )
    figures = _demo_figures(results, args.out, say)
    if args.json:
        out = {
            n: {**r.to_json(), "table": table(r), "figures": [str(f) for f in figures.get(n, [])]}
            for n, (_, r) in results.items()
        }
        print(json.dumps(out, indent=2))
        return 0
    for scenario, result in results.values():
        moved = [o.name for o in scenario.objects if o.moved]
        print(
            f"== {scenario.name}: objects moved since training: {', '.join(moved) or 'none'}; "
            f"robot's features: {', '.join(scenario.learner_features)}; human's: "
            f"{', '.join(f.name for f in scenario.features)}"
        )
        print(format_table(result))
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
            f"{fixed:>16} {'-' if after is None else format(after, '.4g'):>11} "
            f"{r.true_cost_before:10.4f} {r.true_cost_after:8.4f}"
        )
    if figures:
        print()
        print(f"figures ({args.out}):")
        for paths in figures.values():
            for f in paths:
                print(f"  {f}")
    return 0


def _demo_figures(results: dict, out: str, say) -> dict:
    """{scenario: [PNG paths]} written by corrigible.figures; {} without matplotlib."""
    try:
        from .figures import write_figures

        written = {}
        for name, (_, r) in results.items():
            if say:
                say(f"figures of '{name}' ...")
            written[name] = write_figures(r, out, name)
        return written
    except ImportError as e:
        print(f"corrigible demo: no figures: {e}", file=sys.stderr)
        return {}


def _relevance(args: argparse.Namespace, learner_model: str):
    """The RelevanceModel of `--calibration FILE`, or None (the built-in one);
    refused when it was fitted for other features than `learner_model`."""
    if getattr(args, "calibration", None) is None:
        return None
    from .calibrate import Calibration

    return Calibration.load(args.calibration).relevance_model_for(learner_model)


def _share_model(args: argparse.Namespace):
    """The ShareModel of `--share-model FILE`, or None (the built-in one)."""
    if getattr(args, "share_model", None) is None:
        return None
    from .errors import ParameterError
    from .evaluate.calibrate import load_model

    try:
        return load_model(args.share_model)
    except RecursionError:
        raise ParameterError(f"share model '{args.share_model}': nested too deeply") from None


def _calibrate(args: argparse.Namespace) -> int:
    from .calibrate import DEFAULT_SCENARIOS, calibrate, format_report
    from .errors import ParameterError
    from .scenario import MAX_CORRECTIONS

    _count(args.n, "--n", 1, MAX_CORRECTIONS)
    if args.seed < 0:
        raise ParameterError(f"--seed: must be a non-negative integer, got {args.seed}")
    _writable_file(args.out)
    if args.share:
        from .evaluate.calibrate import calibrate_share, save

        print(
            f"corrigible calibrate --share: the first pushes of {args.n} dev scenes per family",
            file=sys.stderr,
        )
        doc = calibrate_share(args.n)
        m = doc["model"]
        print(
            f"P(E = 1 | share): threshold {m['threshold']:.4f}, width {m['width']:.4f} "
            f"({doc['samples']['positive']} explained and {doc['samples']['negative']} "
            f"competing pushes; {doc['positive_below_threshold']:.1%} of the explained "
            f"below it, {doc['negative_above_threshold']:.1%} of the competitors above)"
        )
        save(doc, args.out)
        print(f"wrote {args.out}  (use it with run/evaluate --share-model {args.out})")
        return 0
    names = args.scenarios or list(DEFAULT_SCENARIOS)
    print(
        f"corrigible calibrate: simulating {args.n} corrections per class on {', '.join(names)}",
        file=sys.stderr,
    )
    options = {} if args.rationality is None else {"rationality": args.rationality}
    cal = calibrate(
        names,
        n=args.n,
        seed=args.seed,
        irrelevant=args.irrelevant,
        learner_model=args.model,
        **options,
    )
    print(format_report(cal))
    cal.save(args.out)
    print(f"wrote {args.out}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from .evaluate import run_sweep

    if args.n is not None:
        _count(args.n, "--n", 1, MAX_SCENES)
    if args.workers is not None:
        _count(args.workers, "--workers", 1, MAX_WORKERS)
    _writable_folder(args.out)
    model = None
    if args.threshold is not None or args.min_relative_activity is not None or args.share_model:
        from .diagnosis import ShareModel

        base = _share_model(args) or ShareModel()
        model = {
            **base.to_json(),
            **({"threshold": args.threshold} if args.threshold is not None else {}),
            **(
                {"min_relative_activity": args.min_relative_activity}
                if args.min_relative_activity is not None
                else {}
            ),
        }
    try:
        summary = run_sweep(
            args.out,
            families=args.families.split(",") if args.families else None,
            n=args.n,
            methods=args.methods.split(",") if args.methods else None,
            split=args.split,
            preset=args.preset,
            workers=args.workers,
            ray=args.ray,
            teacher=args.teacher,
            model=model,
            features=args.features,
            quiet=args.quiet,
            command="corrigible " + " ".join(sys.argv[1:]),
        )
    except ValueError as e:
        print(f"corrigible: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(summary, indent=1, sort_keys=True))
    else:
        overall = summary.get("overall", {})
        for m, cell in sorted(overall.items()):
            if cell and cell.get("right_share") is not None:
                print(f"{m:<14} right verdicts {cell['right_share']:.1%} of {cell['verdicts']}")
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
    run.add_argument("--quiet", action="store_true", help="no progress output on stderr")
    run.add_argument("--seed", type=int, help="the scenario's random seed (default: its own)")
    run.add_argument(
        "--out", metavar="DIR", help="write the run's figures (PNG) to DIR (needs matplotlib)"
    )
    run.add_argument(
        "--save",
        metavar="FILE",
        help="save the learner as the run left it (corrigible.persist.load reads it)",
    )
    run.add_argument("--gui", action="store_true", help="show the PyBullet GUI")
    run.add_argument(
        "--interactive",
        action="store_true",
        help="with --gui: drag the arm (a spring, at most 30 N); each push is learned from and "
        "the arm replans; keys: n next object, arrows or i/j/k/l, u/o move it, r reset, q quit",
    )
    run.add_argument(
        "--gui-hold",
        type=float,
        default=None,
        metavar="SECONDS",
        help="with --gui: close the window after SECONDS at the end (default: wait until closed)",
    )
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
    run.add_argument(
        "--calibration", metavar="FILE", help="use the P(beta | E) fitted by `corrigible calibrate`"
    )
    run.add_argument(
        "--diagnosis",
        choices=("share", "beta"),
        default="share",
        help="Algorithm 2's decision: the explained share, on every push (default; does not "
        "depend on the push' size) or the paper's beta-hat / beta_Delta after a low beta-hat",
    )
    run.add_argument(
        "--model",
        choices=("learned", "frozen"),
        default=None,
        help="the robot's features: learned from traces in training or frozen analytic "
        "copies (default: the scenario's)",
    )
    run.add_argument(
        "--share-model",
        metavar="FILE",
        help="the share model fitted by `corrigible calibrate --share` (default: built in)",
    )
    run.add_argument(
        "--ask",
        action="store_true",
        help="when a verdict is ambiguous, or still unsure once the pushes run out, the "
        "simulated human chooses among the explanations (share diagnosis only)",
    )
    run.set_defaults(func=_run)
    demo = sub.add_parser("demo", help="the paper's experiment on the bundled scenarios (headless)")
    demo.add_argument("--json", action="store_true", help="print one JSON object")
    demo.add_argument("--no-sim", action="store_true", help="skip PyBullet (exact pushes)")
    demo.add_argument(
        "--out",
        default="corrigible-demo",
        metavar="DIR",
        help="where to write the figures (PNG; default: ./corrigible-demo)",
    )
    demo.add_argument(
        "--calibration", metavar="FILE", help="use the P(beta | E) fitted by `corrigible calibrate`"
    )
    demo.add_argument(
        "--model",
        choices=("learned", "frozen"),
        default=None,
        help="the robot's features: learned from traces in training or frozen analytic "
        "copies (default: the scenario's, as `run`; frozen in the bundled ones)",
    )
    demo.set_defaults(func=_demo)
    cal = sub.add_parser(
        "calibrate",
        help="fit P(beta | E) to simulated relevant and irrelevant corrections (threshold)",
    )
    cal.add_argument(
        "scenarios", nargs="*", metavar="SCENARIO", help="bundled names or paths (default: 3)"
    )
    cal.add_argument(
        "--n", type=int, default=50, help="corrections per class and scenario (at most 10000)"
    )
    cal.add_argument("--seed", type=int, default=0, help="random seed")
    cal.add_argument(
        "--model",
        choices=("frozen", "learned"),
        default="frozen",
        help="the robot's features to fit for: frozen analytic copies (default; what `run` "
        "and `demo` use on the bundled scenarios) or learned networks (`--model learned`; slower)",
    )
    cal.add_argument(
        "--out", default="calibration.json", metavar="FILE", help="where to write the JSON"
    )
    cal.add_argument("--rationality", type=float, default=None, help="the human's Boltzmann beta_H")
    cal.add_argument(
        "--irrelevant",
        choices=("auto", "features", "random"),
        default="auto",
        help="source of irrelevant corrections (see corrigible.calibrate)",
    )
    cal.add_argument(
        "--share",
        action="store_true",
        help="fit the share model P(E = 1 | share) of the default diagnosis instead, on the "
        "dev seeds of the generated families (--n scenes per family)",
    )
    cal.set_defaults(func=_calibrate)
    ev = sub.add_parser(
        "evaluate",
        help="the methods measured over generated scenes (report, plots, JSON in --out)",
    )
    ev.add_argument("--out", required=True, metavar="DIR", help="output folder (resumable)")
    ev.add_argument(
        "--preset",
        choices=("tiny", "small", "full"),
        default="small",
        help="tiny: 1 scene per family, 3 methods (CI); small: 25 per family (a few minutes); "
        "full: 250 per family (the benchmark)",
    )
    ev.add_argument("--families", help="comma-separated (default: all: aligned,moved,...)")
    ev.add_argument("--n", type=int, help="scenes per family (default: the preset's)")
    ev.add_argument("--methods", help="comma-separated (default: the preset's; oracle always)")
    ev.add_argument(
        "--split",
        choices=("dev", "test"),
        default="dev",
        help="dev seeds (constants may be chosen on them) or the disjoint test seeds",
    )
    ev.add_argument("--workers", type=int, help="local processes (default: all cores)")
    ev.add_argument(
        "--ray", metavar="ADDR", help="run on a Ray cluster: 'auto', an address, or 'local'"
    )
    ev.add_argument(
        "--teacher",
        choices=("exact", "ferl"),
        default="exact",
        help="who teaches a missing feature: the human's exact feature (default, measures "
        "the diagnosis) or FERL from traces (slow)",
    )
    ev.add_argument(
        "--features",
        choices=("frozen", "learned"),
        default="frozen",
        help="the robot's features: frozen analytic copies at the training positions "
        "(default) or learned from traces in the training layout (FERL; slower)",
    )
    ev.add_argument(
        "--threshold", type=float, help="the ShareModel threshold (default: ShareModel.threshold)"
    )
    ev.add_argument(
        "--min-relative-activity",
        type=float,
        help="the ShareModel floor of a touched feature (its value near the push over its largest)",
    )
    ev.add_argument("--share-model", metavar="FILE", help="from `corrigible calibrate --share`")
    ev.add_argument("--json", action="store_true", help="print the summary as JSON")
    ev.add_argument("--quiet", action="store_true", help="no progress output")
    ev.set_defaults(func=_evaluate)
    args = parser.parse_args(argv)
    from .errors import Error

    try:
        return args.func(args)
    except Error as e:
        print(f"corrigible: error: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a file the command reads or writes, not a bug of ours
        where = f" '{e.filename}'" if e.filename else ""
        print(f"corrigible: error: {type(e).__name__}:{where} {e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("corrigible: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
