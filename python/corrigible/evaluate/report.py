"""The evaluation suite's report: per-scene result dicts in, an output folder out.

    summary = write_report(results, "out/eval-test", meta=meta)
    # out/eval-test/report.md, summary.json, regret.png, growth.png,
    # accuracy_by_push.png and confusion_<method>.png per diagnosing method

:func:`aggregate` computes the numbers (what ``summary.json`` holds besides
``meta``); :func:`write_report` renders them. Both are deterministic: results are
sorted by scene id first (workers finish in any order), JSON keys are sorted and
nothing time-dependent is added, so a fixed input gives byte-identical
``summary.json`` and ``report.md``.

This module imports only numpy, matplotlib and the standard library (nothing from
``corrigible._core``), so it can render results without the native module.
"""

from __future__ import annotations

import json
import math
import re
import statistics
from pathlib import Path
from typing import Any, Iterable, Optional

import numpy as np

#: Methods in the order the tables and plots list them; others follow sorted.
METHOD_ORDER = ("plain", "beta_adaptive", "always_learn", "repair", "oracle")
#: Scene families in table order; others follow sorted.
FAMILY_ORDER = ("aligned", "moved", "missing", "new_object")
#: True decisions (confusion rows) and verdict decisions (columns) always shown.
LABEL_ORDER = ("aligned", "misaligned", "missing")
VERDICT_ORDER = ("aligned", "misaligned", "missing", "ambiguous", "repair_failed")
HUMAN_ORDER = ("rational", "noisy")
#: Push-norm bins in Nm, [lo, hi); the last is open.
PUSH_EDGES = (0.0, 1.0, 3.0, 10.0, 30.0, math.inf)
PUSH_BINS = ("0-1", "1-3", "3-10", "10-30", ">=30")
#: Errors listed by name in the report and summary (all are counted).
MAX_LISTED_ERRORS = 20
#: Key for groups whose attribute is missing or not usable (no push norm, ...).
UNKNOWN = "unknown"
#: Column of a diagnosing method's entry that has no verdict (and no error).
NO_VERDICT = "none"

_PNG_DPI = 110
_MARKERS = ("o", "s", "^", "D", "v", "P", "X")


# ---------------------------------------------------------------- aggregates


def aggregate(results: list[dict]) -> dict:
    """The aggregates of `results` (per-scene dicts, see the module docstring of
    the suite) as nested dicts of plain numbers; shares and statistics of empty
    groups are None. Raises ValueError on empty or malformed input."""
    results = _validated(results)
    methods = _ordered({m for r in results for m in r["methods"]}, METHOD_ORDER)
    families = _ordered({_family(r) for r in results}, FAMILY_ORDER)
    entries = [(r["scene"], m, r["methods"].get(m)) for r in results for m in methods]
    # Absent methods (None or missing) are not entries; errors are listed, not aggregated.
    entries = [(s, m, e) for s, m, e in entries if e is not None]
    errors = [(s, m, e) for s, m, e in entries if _is_error(e)]
    ok = [(s, m, e) for s, m, e in entries if not _is_error(e)]
    diagnosing = [m for m in methods if any(mm == m and e.get("verdict") for _, mm, e in ok)]

    def cells(group_of, groups, cell, only: Iterable[str]) -> dict:
        return {
            g: {
                m: cell(
                    [e for s, mm, e in ok if mm == m and group_of(s) == g],
                    [s for s, mm, _ in ok if mm == m and group_of(s) == g],
                    sum(1 for s, mm, _ in errors if mm == m and group_of(s) == g),
                )
                for m in only
            }
            for g in groups
        }

    push_groups = list(PUSH_BINS) + (
        [UNKNOWN] if any(_push_bin(r["scene"]) == UNKNOWN for r in results) else []
    )
    humans = _ordered({_human(r["scene"]) for r in results}, HUMAN_ORDER)
    a1 = _ordered({_assumption1(r["scene"]) for r in results}, ("true", "false"))
    sensed = _ordered({_sensed(r["scene"]) for r in results}, ("exact", "sensed"))
    robots = sorted({_str(r["scene"].get("robot")) for r in results})
    return {
        "n_results": len(results),
        "methods": methods,
        "diagnosing_methods": diagnosing,
        "families": families,
        "counts": {
            "family": _count(_family(r) for r in results),
            "split": _count(_str(r["scene"].get("split")) for r in results),
            "robot": _count(_str(r["scene"].get("robot")) for r in results),
            "human": _count(_human(r["scene"]) for r in results),
            "assumption1": _count(_assumption1(r["scene"]) for r in results),
            "pushes": _count(_sensed(r["scene"]) for r in results),
            "label": _count(_label_decision(r["scene"]) for r in results),
            "push_bin": _count(_push_bin(r["scene"]) for r in results),
        },
        "by_family": cells(lambda s: _str(s.get("family")), families, _full_cell, methods),
        "overall": {
            m: _full_cell(
                [e for _, mm, e in ok if mm == m],
                [s for s, mm, _ in ok if mm == m],
                sum(1 for _, mm, _ in errors if mm == m),
            )
            for m in methods
        },
        "push_bins": {"labels": push_groups, "edges_nm": [e for e in PUSH_EDGES if e != math.inf]},
        "by_push": cells(_push_bin, push_groups, _verdict_cell, diagnosing),
        "by_human": cells(_human, humans, _verdict_cell, diagnosing),
        "by_assumption1": cells(_assumption1, a1, _verdict_cell, diagnosing),
        "by_pushes": cells(_sensed, sensed, _verdict_cell, diagnosing),
        "by_robot": cells(lambda s: _str(s.get("robot")), robots, _verdict_cell, diagnosing),
        "confusion": {m: _confusion([(s, e) for s, mm, e in ok if mm == m]) for m in diagnosing},
        "targets": _targets(ok, methods),
        "growth": {m: _growth([e for _, mm, e in ok if mm == m]) for m in methods},
        # Scenes where a diagnosing method got no push it could learn from
        # (simulated sensing rejected every one: the arm touched the world or
        # a joint it feels sat at a limit); their verdict is unknown, not wrong.
        "no_usable_push": {
            m: sorted(
                _str(s.get("id"))
                for s, mm, e in ok
                if mm == m and e.get("n_corrections") == 0 and e.get("right") is None
            )
            for m in diagnosing
        },
        "errors": {
            "count": len(errors),
            "by_method": _count(m for _, m, _ in errors),
            "listed": [
                {"scene": _str(s.get("id")), "method": m, "message": _error_text(e)}
                for s, m, e in errors[:MAX_LISTED_ERRORS]
            ],
        },
    }


#: The method the evaluation-suite issue sets targets for, and the bars.
TARGET_METHOD = "repair"
TARGET_RIGHT = 0.95  # right verdicts, rational humans, in every push bin
TARGET_MISALIGNED_REGRET = 0.10  # median regret against the oracle on misaligned cases
TARGET_SECONDS_PER_1000 = 600.0  # a sweep of 1,000 scenes on this 2-core machine
TARGET_BASELINES = ("plain", "beta_adaptive", "always_learn", "paper_beta")


def _targets(ok: list, methods: list[str]) -> dict:
    """The numbers the issue's targets are read from (for TARGET_METHOD): right
    verdicts of rational and noisy humans overall and per push bin, features
    added where an object moved against always_learn's, and median regrets of
    every method, overall and on misaligned cases. {} without the method."""
    if TARGET_METHOD not in methods:
        return {}

    def of(m, keep=lambda s: True):
        return [(s, e) for s, mm, e in ok if mm == m and keep(s)]

    def right_share(pairs):
        rights = [e.get("right") for _, e in pairs if e.get("right") is not None]
        return _share(sum(1 for r in rights if r), len(rights))

    def misaligned(s):
        return _label_decision(s) == "misaligned"

    def moved(s):  # misaligned because an object moved (a new object's copy is no growth)
        return misaligned(s) and _str(s.get("family")) != "new_object"

    def median_regret(pairs):
        xs = [float(e["regret"]) for _, e in pairs if _finite(e.get("regret"))]
        return statistics.median(xs) if xs else None

    out: dict = {"method": TARGET_METHOD, "right": {}, "right_by_push": {}}
    for h in ("rational", "noisy"):
        pairs = of(TARGET_METHOD, lambda s, h=h: _human(s) == h)
        out["right"][h] = right_share(pairs)
        out["right_by_push"][h] = {
            b: right_share([(s, e) for s, e in pairs if _push_bin(s) == b]) for b in PUSH_BINS
        }
    out["features_added_moved"] = {
        m: _mean(e.get("features_added") for _, e in of(m, moved))
        for m in (TARGET_METHOD, "always_learn")
        if m in methods
    }
    out["median_regret"] = {m: median_regret(of(m)) for m in methods if m != "oracle"}
    out["median_regret_misaligned"] = {
        m: median_regret(of(m, misaligned)) for m in methods if m != "oracle"
    }
    return out


def _validated(results: list[dict]) -> list[dict]:
    """`results` sorted by scene id, after checks that give a clear message."""
    if results is None or len(results) == 0:
        raise ValueError("evaluate.report: no results to report (the list is empty)")
    seen = set()
    for i, r in enumerate(results):
        if not isinstance(r, dict) or not isinstance(r.get("scene"), dict):
            raise ValueError(f"evaluate.report: result {i} has no 'scene' dict")
        if not isinstance(r.get("methods"), dict):
            raise ValueError(f"evaluate.report: result {i} has no 'methods' dict")
        sid = r["scene"].get("id")
        if sid is None:
            raise ValueError(f"evaluate.report: result {i} has no scene id")
        if sid in seen:
            raise ValueError(f"evaluate.report: scene id {sid!r} appears twice")
        seen.add(sid)
    return sorted(results, key=lambda r: str(r["scene"]["id"]))


def _verdict_cell(entries: list[dict], scenes: list[dict], n_errors: int) -> dict:
    """Verdict counts and shares of one group's entries (one method)."""
    right_known = [e["right"] for e in entries if e.get("right") is not None]
    pairs = [(e["verdict"], s) for e, s in zip(entries, scenes) if e.get("verdict")]
    decision_right = sum(1 for v, s in pairs if _str(v.get("decision")) == _label_decision(s))
    n_right = sum(1 for x in right_known if x)
    return {
        "n": len(entries),
        "errors": n_errors,
        "right": n_right,
        "right_known": len(right_known),
        "right_share": _share(n_right, len(right_known)),
        "verdicts": len(pairs),
        "decision_right": decision_right,
        "decision_share": _share(decision_right, len(pairs)),
    }


def _full_cell(entries: list[dict], scenes: list[dict], n_errors: int) -> dict:
    """The family-table cell: verdict shares, regret, features, queries, time."""
    out = _verdict_cell(entries, scenes, n_errors)
    regrets = [e.get("regret") for e in entries]
    finite = [float(x) for x in regrets if _finite(x)]
    q1, q3 = (float(q) for q in np.percentile(finite, [25, 75])) if finite else (None, None)
    ms = [
        1000.0 * float(e["seconds_per_correction"])
        for e in entries
        if _finite(e.get("seconds_per_correction"))
    ]
    out.update(
        {
            "regret_n": len(finite),
            # None/NaN regrets (no oracle, a failed solve) are left out but counted.
            "regret_excluded": len(regrets) - len(finite),
            "regret_median": statistics.median(finite) if finite else None,
            "regret_mean": statistics.fmean(finite) if finite else None,
            "regret_q1": q1,
            "regret_q3": q3,
            "features_added_mean": _mean(e.get("features_added") for e in entries),
            "queries_mean": _mean(e.get("queries") for e in entries),
            # Pushes the acted-on verdict rested on (repair.Diagnoser pools
            # repeats while unsure); scenes whose verdict never settled are
            # counted apart.
            "pushes_mean": _mean(e.get("pushes_to_verdict") for e in entries),
            "unsettled": sum(
                1 for e in entries if e.get("verdict") and e.get("pushes_to_verdict") is None
            ),
            "ms_per_correction_median": statistics.median(ms) if ms else None,
        }
    )
    return out


def _confusion(pairs: list[tuple[dict, dict]]) -> dict:
    """Counts of (true decision, verdict decision) over one method's entries."""
    cells: dict[str, dict[str, int]] = {}
    for scene, e in pairs:
        v = e.get("verdict")
        col = _str(v.get("decision")) if v else NO_VERDICT
        row = _label_decision(scene)
        cells.setdefault(row, {}).setdefault(col, 0)
        cells[row][col] += 1
    # The standard rows and columns always, so matrices of different methods line up.
    rows = _ordered(set(cells) | set(LABEL_ORDER), LABEL_ORDER)
    cols = _ordered({c for r in cells.values() for c in r} | set(VERDICT_ORDER), VERDICT_ORDER)
    return {
        "labels": rows,
        "verdicts": cols,
        "counts": {r: {c: cells.get(r, {}).get(c, 0) for c in cols} for r in rows},
        "n": len(pairs),
    }


def _growth(entries: list[dict]) -> dict:
    """Mean feature-set size after correction k (k = 1, 2, ...) and how many
    entries reached k; sequences differ in length, so n falls with k."""
    seqs = [e["features_per_correction"] for e in entries if e.get("features_per_correction")]
    depth = max((len(s) for s in seqs), default=0)
    mean, n = [], []
    for k in range(depth):
        vals = [float(s[k]) for s in seqs if len(s) > k and _finite(s[k])]
        mean.append(statistics.fmean(vals) if vals else None)
        n.append(len(vals))
    return {"mean": mean, "n": n}


# ---------------------------------------------------------------- scene fields


def _is_error(e: dict) -> bool:
    # An exception with an empty message still failed, so test for None, not falsiness.
    return e.get("error") is not None


def _error_text(e: dict) -> str:
    return str(e.get("error")) or "(no message)"


def _str(x: Any) -> str:
    return UNKNOWN if x is None else str(x)


def _family(r: dict) -> str:
    return _str(r["scene"].get("family"))


def _human(scene: dict) -> str:
    return _str(scene.get("human"))


def _assumption1(scene: dict) -> str:
    a = scene.get("assumption1")
    return UNKNOWN if a is None else ("true" if a else "false")


def _sensed(scene: dict) -> str:
    return "sensed" if scene.get("sensed") else "exact"


def _label_decision(scene: dict) -> str:
    label = scene.get("label") or {}
    return _str(label.get("decision"))


def _push_bin(scene: dict) -> str:
    p = scene.get("push_norm")
    if not _finite(p) or p < 0:
        return UNKNOWN
    for lo, hi, name in zip(PUSH_EDGES, PUSH_EDGES[1:], PUSH_BINS):
        if lo <= p < hi:
            return name
    return UNKNOWN  # pragma: no cover - the last bin is open


# ---------------------------------------------------------------- small helpers


def _finite(x: Any) -> bool:
    return (
        isinstance(x, (int, float, np.integer, np.floating))
        and not isinstance(x, bool)
        and math.isfinite(x)
    )


def _mean(xs: Iterable[Any]) -> Optional[float]:
    vals = [float(x) for x in xs if _finite(x)]
    return statistics.fmean(vals) if vals else None


def _share(k: int, n: int) -> Optional[float]:
    return k / n if n else None


def _count(xs: Iterable[str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for x in xs:
        out[x] = out.get(x, 0) + 1
    return dict(sorted(out.items()))


def _ordered(names: set, preferred: Iterable[str]) -> list[str]:
    """The preferred names that occur, in that order, then the rest sorted."""
    pref = [p for p in preferred if p in names]
    return pref + sorted(n for n in names if n not in pref)


def _jsonable(x: Any) -> Any:
    """`x` with numpy scalars as Python numbers, tuples as lists, non-finite floats
    as None (strict JSON has no NaN) and keys as strings."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if x is None or isinstance(x, str):
        return x
    return str(x)


# ---------------------------------------------------------------- the report


def write_report(results: list[dict], out_dir, *, meta: dict) -> dict:
    """Write ``report.md``, ``summary.json`` and the PNG plots of `results` into
    `out_dir` (created if needed). `meta` describes the run (split, preset,
    n_scenes, rejections, seconds, workers, command, constants). Returns the
    summary: :func:`aggregate`'s dict plus ``"meta"``."""
    if not isinstance(meta, dict) or "split" not in meta:
        raise ValueError("write_report: meta must be a dict with at least 'split'")
    agg = aggregate(results)
    summary = {**agg, "meta": _jsonable(meta)}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures = _write_figures(agg, out)
    text = json.dumps(_jsonable(summary), sort_keys=True, indent=2, allow_nan=False)
    (out / "summary.json").write_text(text + "\n", encoding="utf-8")
    (out / "report.md").write_text(_markdown(agg, summary["meta"], figures), encoding="utf-8")
    return summary


def _split_banner(split: Any) -> str:
    s = str(split).lower()
    if s == "test":
        return (
            "> **Split: TEST.** This report shows the held-out TEST split; "
            "the constants below were chosen on dev, not on these seeds."
        )
    if s == "dev":
        return (
            "> **Split: DEV.** This report shows the DEV split — constants may have "
            "been chosen on these seeds, so expect the numbers to be optimistic."
        )
    return f"> **Split: {str(split).upper()}.** (neither dev nor test)"


def _markdown(agg: dict, meta: dict, figures: dict) -> str:
    split = meta.get("split")
    lines = [
        f"# Evaluation report: preset {_cell_text(meta.get('preset'))}, {str(split).upper()} split",
        "",
        _split_banner(split),
        "",
    ]
    lines += _run_section(agg, meta)
    lines += _targets_section(agg, meta)
    lines += _family_section(agg)
    lines += _accuracy_sections(agg)
    lines += _confusion_section(agg, figures)
    lines += _growth_section(agg, figures)
    lines += _error_section(agg)
    return "\n".join(lines).rstrip("\n") + "\n"


def _run_section(agg: dict, meta: dict) -> list[str]:
    n_meta = meta.get("n_scenes")
    lines = [
        "## Run",
        "",
        f"- split: **{_cell_text(meta.get('split'))}**",
        f"- preset: `{_cell_text(meta.get('preset'))}`",
        f"- scenes reported: {agg['n_results']} (meta n_scenes: {_cell_text(n_meta)})",
        f"- wall time: {_num(meta.get('seconds'))} s on {_cell_text(meta.get('workers'))} workers",
        f"- methods: {', '.join(agg['methods'])}",
    ]
    if isinstance(n_meta, int) and n_meta != agg["n_results"]:
        lines.append(f"- **note:** {n_meta - agg['n_results']} scene(s) of the run have no result")
    for m, ids in (agg.get("no_usable_push") or {}).items():
        if ids:
            lines.append(
                f"- **no usable push** for {m} in {len(ids)} scene(s) (sensing rejected every "
                f"push: a contact or a felt joint limit; left out of its shares): {', '.join(ids)}"
            )
    splits = agg["counts"]["split"]
    other = sum(v for k, v in splits.items() if k != str(meta.get("split")))
    if other:
        lines.append(
            f"- **warning:** {other} scene(s) have a split other than "
            f"{_cell_text(meta.get('split'))}: {_inline_counts(splits)}"
        )
    lines += ["", "Command:", "", "```", str(meta.get("command", "-")), "```", ""]
    # Counts in table order (bins by size, not alphabetically), as list items.
    order = {
        "family": agg["families"],
        "human": HUMAN_ORDER,
        "label": LABEL_ORDER,
        "push_bin": agg["push_bins"]["labels"],
    }
    lines += ["Scenes by:", ""]
    for k in ("family", "human", "robot", "assumption1", "pushes", "label", "push_bin"):
        counts = agg["counts"][k]
        ordered = {g: counts[g] for g in _ordered(set(counts), order.get(k, ()))}
        lines.append(f"- {k}: {_inline_counts(ordered)}")
    lines.append("")
    rejections = meta.get("rejections") or {}
    lines += ["Rejected while generating (per family):", ""]
    if rejections:
        lines += _table(
            ["family", "rejected"], [[k, _cell_text(v)] for k, v in sorted(rejections.items())]
        )
    else:
        lines.append("none")
    lines.append("")
    constants = meta.get("constants") or {}
    lines += ["Constants:", ""]
    if constants:
        lines += _table(
            ["name", "value"], [[f"`{k}`", _cell_text(v)] for k, v in sorted(constants.items())]
        )
    else:
        lines.append("none given")
    lines.append("")
    return lines


def _targets_section(agg: dict, meta: dict) -> list[str]:
    """The evaluation-suite issue's targets, measured here: met or missed, by how much."""
    t = agg.get("targets") or {}
    if not t:
        return []

    def pct(x):
        return "-" if x is None else f"{100 * x:.1f}%"

    def verdict(ok):
        return "-" if ok is None else ("met" if ok else "**missed**")

    rows = []
    for h in ("rational", "noisy"):
        bins = {b: v for b, v in t["right_by_push"][h].items() if v is not None}
        worst = min(bins.items(), key=lambda kv: kv[1]) if bins else None
        measured = f"{pct(t['right'][h])} overall" + (
            f"; lowest bin {worst[0]} Nm: {pct(worst[1])}" if worst else ""
        )
        ok = None if worst is None else worst[1] >= TARGET_RIGHT and t["right"][h] >= TARGET_RIGHT
        bar = f">= {100 * TARGET_RIGHT:.0f}% in every push bin"
        rows.append([f"right verdicts, {h} humans", bar, measured, verdict(ok)])
    fa = t.get("features_added_moved", {})
    mine, learn = fa.get(t["method"]), fa.get("always_learn")
    rows.append(
        [
            "features added where an object moved",
            "0 (always_learn adds one per move)",
            f"{_num(mine)} per scene" + ("" if learn is None else f" (always_learn {_num(learn)})"),
            verdict(None if mine is None else mine == 0),
        ]
    )
    regrets = t.get("median_regret", {})
    me = regrets.get(t["method"])
    # The baselines, not variants of the method itself (repair_ask asks the human).
    others = {m: r for m, r in regrets.items() if m in TARGET_BASELINES and r is not None}
    best_other = min(others.items(), key=lambda kv: kv[1]) if others else None
    rows.append(
        [
            "median regret against the baselines",
            "lower than every non-oracle baseline",
            f"{_num(me)}"
            + ("" if best_other is None else f" (best baseline {best_other[0]}: "
               f"{_num(best_other[1])})"),
            verdict(None if me is None or best_other is None else me < best_other[1]),
        ]
    )  # fmt: skip
    mis = t.get("median_regret_misaligned", {}).get(t["method"])
    rows.append(
        [
            "median regret on misaligned cases",
            f"<= {TARGET_MISALIGNED_REGRET:.2f} of the oracle's cost",
            _num(mis),
            verdict(None if mis is None else mis <= TARGET_MISALIGNED_REGRET),
        ]
    )
    # Only the scenes this invocation ran took its time (a resumed sweep skips the rest).
    seconds, n = meta.get("seconds"), meta.get("n_run", meta.get("n_scenes"))
    per_1000 = None
    if _finite(seconds) and isinstance(n, int) and n > 0:
        per_1000 = 1000.0 * float(seconds) / n
    rows.append(
        [
            "sweep time",
            f"1,000 scenes in under {TARGET_SECONDS_PER_1000 / 60:.0f} min (2 cores)",
            "-"
            if per_1000 is None
            else f"{per_1000:.0f} s per 1,000 scenes "
            f"({len(agg['methods'])} methods, {meta.get('workers', '?')} workers)",
            verdict(None if per_1000 is None else per_1000 < TARGET_SECONDS_PER_1000),
        ]
    )
    lines = ["## Targets", "", f"The evaluation-suite issue's targets, for `{t['method']}`.", ""]
    lines += _table(["target", "bar", "measured", ""], rows)
    return lines + [""]


def _family_section(agg: dict) -> list[str]:
    head = [
        "family",
        "method",
        "n",
        "right",
        "decision",
        "median regret",
        "mean regret",
        "features added",
        "queries",
        "pushes to verdict",
        "ms / correction",
    ]
    rows = []
    for fam in agg["families"] + ["all"]:
        group = agg["overall"] if fam == "all" else agg["by_family"][fam]
        for m in agg["methods"]:
            c = group[m]
            empty = c["n"] == 0
            rows.append(
                [
                    f"**{fam}**" if fam == "all" else fam,
                    m,
                    _n_text(c),
                    _share_text(c["right"], c["right_known"]),
                    _share_text(c["decision_right"], c["verdicts"]),
                    "-" if empty else _num(c["regret_median"]),
                    "-" if empty else _num(c["regret_mean"]),
                    "-" if empty else _num(c["features_added_mean"]),
                    "-" if empty else _num(c["queries_mean"]),
                    "-" if empty else _pushes_text(c),
                    "-" if empty else _num(c["ms_per_correction_median"]),
                ]
            )
    lines = [
        "## Results by family",
        "",
        "*right*: verdict decision and object/feature right (the `right` field); "
        "*decision*: verdict decision equals the label's. Regret is relative to the "
        "oracle's true cost. *pushes to verdict*: how many pushes the verdict the robot "
        "acted on rested on (it pools repeats while unsure; methods without a verdict "
        "show -), with the scenes whose verdict never settled in brackets (their last guess "
        "is scored). Errored entries are left out (see Errors).",
        "",
    ]
    lines += _table(head, rows)
    excluded = {m: agg["overall"][m]["regret_excluded"] for m in agg["methods"]}
    if any(excluded.values()):
        lines += [
            "",
            "Regret missing (None/NaN, left out of the regret columns): "
            + _inline_counts({m: v for m, v in excluded.items() if v}),
        ]
    lines += ["", "![median regret per family](regret.png)", ""]
    return lines


def _accuracy_sections(agg: dict) -> list[str]:
    diag = agg["diagnosing_methods"]
    if not diag:
        return ["## Verdict accuracy", "", "No method gave verdicts.", ""]
    parts = [
        (
            "## Verdict accuracy by push scale",
            "push norm (Nm)",  # no |u_H|: a pipe would split the column
            "by_push",
            agg["push_bins"]["labels"],
        ),
        ("## Verdict accuracy by human model", "human", "by_human", list(agg["by_human"])),
        (
            "## Verdict accuracy by assumption 1 (one feature per correction)",
            "assumption 1",
            "by_assumption1",
            list(agg["by_assumption1"]),
        ),
        (
            "## Verdict accuracy by pushes (exact, or sensed in PyBullet)",
            "pushes",
            "by_pushes",
            list(agg["by_pushes"]),
        ),
        ("## Verdict accuracy by robot", "robot", "by_robot", list(agg["by_robot"])),
    ]
    lines = []
    for title, key_name, key, groups in parts:
        head = [key_name] + [f"{m} {x}" for m in diag for x in ("n", "right")]
        rows = []
        for g in groups:
            row = [g]
            for m in diag:
                c = agg[key][g][m]
                row += [_n_text(c), _share_text(c["right"], c["right_known"])]
            rows.append(row)
        lines += [title, ""] + _table(head, rows) + [""]
        if key == "by_push":
            lines += ["![right share per push bin](accuracy_by_push.png)", ""]
    return lines


def _confusion_section(agg: dict, figures: dict) -> list[str]:
    lines = ["## Confusion matrices", "", "Rows: true decision; columns: verdict decision.", ""]
    if not agg["confusion"]:
        return lines + ["No method gave verdicts.", ""]
    for m, c in agg["confusion"].items():
        lines += [f"### {m} ({c['n']} entries)", ""]
        rows = [[r] + [str(c["counts"][r][v]) for v in c["verdicts"]] for r in c["labels"]]
        lines += _table(["label \\ verdict"] + c["verdicts"], rows) if rows else ["no entries"]
        if m in figures.get("confusion", {}):
            lines += ["", f"![confusion {m}]({figures['confusion'][m]})"]
        lines.append("")
    return lines


def _growth_section(agg: dict, figures: dict) -> list[str]:
    depth = max((len(g["mean"]) for g in agg["growth"].values()), default=0)
    lines = [
        "## Feature-set growth",
        "",
        "Mean size of the feature set after correction k (entries that reached k in brackets).",
        "",
    ]
    if depth == 0:
        return lines + ["No feature-set sizes recorded.", ""]
    rows = []
    for k in range(depth):
        row = [str(k + 1)]
        for m in agg["methods"]:
            g = agg["growth"][m]
            row.append(
                f"{_num(g['mean'][k])} ({g['n'][k]})" if k < len(g["mean"]) and g["n"][k] else "-"
            )
        rows.append(row)
    lines += _table(["k"] + agg["methods"], rows)
    lines += ["", "![feature-set growth](growth.png)", ""]
    return lines


def _error_section(agg: dict) -> list[str]:
    err = agg["errors"]
    lines = ["## Errors", "", f"{err['count']} entr{'y' if err['count'] == 1 else 'ies'} raised"]
    if not err["count"]:
        return lines[:-1] + ["No method raised.", ""]
    lines[-1] += f" ({_inline_counts(err['by_method'])})"
    if err["count"] > len(err["listed"]):
        lines[-1] += f"; the first {len(err['listed'])} by scene id:"
    lines.append("")
    lines += _table(
        ["scene", "method", "message"],
        [[e["scene"], e["method"], _cell_text(e["message"], 200)] for e in err["listed"]],
    )
    lines.append("")
    return lines


# ---------------------------------------------------------------- text helpers


def _table(head: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def _num(x: Any) -> str:
    if not _finite(x):
        return "-"
    return f"{float(x):.3g}"


def _pushes_text(c: dict) -> str:
    text = _num(c.get("pushes_mean"))
    return text + (f" ({c['unsettled']} unsettled)" if c.get("unsettled") else "")


def _n_text(c: dict) -> str:
    """A cell's n, with the errored entries (not in n) beside it."""
    return f"{c['n']} (+{c['errors']} err)" if c["errors"] else str(c["n"])


def _share_text(k: int, n: int) -> str:
    return "-" if not n else f"{100.0 * k / n:.1f}% ({k}/{n})"


def _cell_text(x: Any, limit: int = 120) -> str:
    """`x` as one Markdown table cell: no newlines or pipes, at most `limit` chars."""
    if x is None:
        return "-"
    s = " ".join(str(x).split()).replace("|", "\\|")
    return s if len(s) <= limit else s[: limit - 1] + "…"


def _inline_counts(counts: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in counts.items()) or "-"


# ---------------------------------------------------------------- figures


def _new_figure(figsize):
    # The Agg canvas directly, as corrigible.figures does: headless, and pyplot's
    # global figure list and backend are left alone (nothing to close or leak).
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> str:
    # No Software/date metadata, so the PNGs too are the same from run to run.
    fig.savefig(path, dpi=_PNG_DPI, metadata={"Software": None})
    fig.clear()
    return path.name


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "method"


def _write_figures(agg: dict, out: Path) -> dict:
    """Every plot of the report; returns {"confusion": {method: file}, ...}."""
    files: dict[str, Any] = {"confusion": {}}
    used = set()
    for m, c in agg["confusion"].items():
        name = f"confusion_{_slug(m)}.png"
        if name in used:  # two method names with the same slug: keep both plots
            name = f"confusion_{_slug(m)}_{len(used)}.png"
        used.add(name)
        files["confusion"][m] = _save(_confusion_figure(m, c), out / name)
    files["regret"] = _save(_regret_figure(agg), out / "regret.png")
    files["growth"] = _save(_growth_figure(agg), out / "growth.png")
    files["accuracy_by_push"] = _save(_push_figure(agg), out / "accuracy_by_push.png")
    return files


def _confusion_figure(method: str, c: dict):
    rows, cols = c["labels"], c["verdicts"]
    counts = np.array([[c["counts"][r][v] for v in cols] for r in rows], dtype=float)
    fig = _new_figure((1.2 + 1.1 * max(len(cols), 1), 1.2 + 0.8 * max(len(rows), 1)))
    ax = fig.add_subplot()
    if counts.size:
        ax.imshow(counts, cmap="Blues", vmin=0, vmax=max(counts.max(), 1))
        top = counts.max()
        for i in range(len(rows)):
            for j in range(len(cols)):
                v = int(counts[i, j])
                ax.text(
                    j,
                    i,
                    str(v),
                    ha="center",
                    va="center",
                    color="white" if top and v > 0.6 * top else "black",
                )
    ax.set_xticks(range(len(cols)), cols, rotation=30, ha="right")
    ax.set_yticks(range(len(rows)), rows)
    ax.set_xlabel("verdict decision")
    ax.set_ylabel("true decision")
    ax.set_title(f"{method}: {c['n']} entries")
    return fig


def _regret_figure(agg: dict):
    fams, methods = agg["families"], agg["methods"]
    fig = _new_figure((max(5.0, 1.4 * len(fams) + 2.5), 4.0))
    ax = fig.add_subplot()
    width = 0.8 / max(len(methods), 1)
    plotted = []
    for i, m in enumerate(methods):
        xs, med, lo, hi = [], [], [], []
        for j, f in enumerate(fams):
            c = agg["by_family"][f][m]
            if c["regret_median"] is None:
                continue
            xs.append(j - 0.4 + width * (i + 0.5))
            med.append(c["regret_median"])
            lo.append(c["regret_median"] - c["regret_q1"])
            hi.append(c["regret_q3"] - c["regret_median"])
            plotted += [c["regret_q1"], c["regret_median"], c["regret_q3"]]
        if xs:
            ax.errorbar(xs, med, yerr=[lo, hi], fmt="o", capsize=3, label=m)
    nonzero = [abs(v) for v in plotted if v != 0]
    # Regrets span decades (oracle at 0, a failed method at 10x): symlog keeps both readable.
    if nonzero and max(nonzero) / min(nonzero) > 100:
        ax.set_yscale("symlog", linthresh=max(min(nonzero), 1e-3))
    ax.axhline(0.0, color="0.6", lw=0.8)
    ax.set_xticks(range(len(fams)), fams)
    ax.set_xlim(-0.5, len(fams) - 0.5)  # autoscaling would centre a lone point off its tick
    ax.set_xlabel("scene family")
    ax.set_ylabel("regret (median, IQR bars)")
    if plotted:
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no regret values", transform=ax.transAxes, ha="center")
    return fig


def _growth_figure(agg: dict):
    fig = _new_figure((5.5, 4.0))
    ax = fig.add_subplot()
    drew = False
    for i, m in enumerate(agg["methods"]):
        g = agg["growth"][m]
        ks = [k + 1 for k, v in enumerate(g["mean"]) if v is not None]
        if ks:
            # Methods that never add features share one line: distinct markers and
            # dashes keep each visible.
            style = _MARKERS[i % len(_MARKERS)] + ("-", "--", ":", "-.")[i % 4]
            ax.plot(ks, [g["mean"][k - 1] for k in ks], style, label=m, alpha=0.85)
            drew = True
    ax.set_xlabel("correction k")
    ax.set_ylabel("mean feature-set size after k")
    if drew:
        ax.legend(fontsize=8)
        ax.xaxis.get_major_locator().set_params(integer=True)
    else:
        ax.text(0.5, 0.5, "no feature-set sizes", transform=ax.transAxes, ha="center")
    return fig


def _push_figure(agg: dict):
    bins, diag = agg["push_bins"]["labels"], agg["diagnosing_methods"]
    fig = _new_figure((max(5.5, 1.2 * len(bins) + 2.5), 4.0))
    ax = fig.add_subplot()
    width = 0.8 / max(len(diag), 1)
    for i, m in enumerate(diag):
        xs, ys, ns = [], [], []
        for j, b in enumerate(bins):
            c = agg["by_push"][b][m]
            if c["right_share"] is not None:
                xs.append(j - 0.4 + width * (i + 0.5))
                ys.append(c["right_share"])
                ns.append(c["right_known"])
        bars = ax.bar(xs, ys, width=width, label=m)
        for bar, n in zip(bars, ns):  # the n of each bar, since bins differ a lot in size
            ax.text(
                bar.get_x() + bar.get_width() / 2,
                bar.get_height(),
                f"{n}",
                ha="center",
                va="bottom",
                fontsize=7,
            )
    ax.set_xticks(range(len(bins)), bins)
    ax.set_xlim(-0.5, len(bins) - 0.5)
    ax.set_ylim(0, 1.1)
    ax.set_xlabel("push |u_H| (Nm)")
    ax.set_ylabel("share of right verdicts (n on bars)")
    if diag:
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no method gave verdicts", transform=ax.transAxes, ha="center")
    return fig
