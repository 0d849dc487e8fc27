"""MkDocs hook: the scenario reference (docs/scenarios.md) generated from the parser.

The parser (corrigible.scenario.parse) reads every field through a small `_Table`
helper. This hook traces those reads while parsing the bundled scenarios, and
renders each field with the type and default the parser itself asked for, and the
allowed values of `_one_of` checks. Descriptions come from DESCRIPTIONS below: a
field the parser reads that has no description, or a description of a field the
parser does not read, fails the build. So the page cannot drift from the parser.

`[[features]]` tables are read by the core, which also lists each kind's fields
(corrigible._core.feature_kinds(), from rust/features/spec.rs): their rows come
from that list, so a new kind documents itself.
"""

from __future__ import annotations

import re
from contextlib import contextmanager

import numpy as np

PLACEHOLDER = "<!-- scenario-fields -->"

#: One line per field: (table, field) -> what it means. Tables: "" (top level),
#: "robot", "deformation", "objects", "learner", "human", "policy", "planner".
DESCRIPTIONS = {
    ("", "name"): "The scenario's name (shown by `corrigible scenarios`).",
    ("", "description"): "One paragraph on what happens and what the robot should do.",
    ("", "seed"): "Seed of the run's random numbers (the noisy human, training).",
    ("", "robot"): "The `[robot]` table.",
    ("", "deformation"): "The `[deformation]` table.",
    ("", "objects"): "The `[[objects]]` array of tables.",
    ("", "features"): "The `[[features]]` array of tables: the human's true features.",
    ("", "learner"): "The `[learner]` table.",
    ("", "human"): "The `[human]` table.",
    ("", "policy"): "The `[policy]` table (the paper's rule, `--diagnosis beta`).",
    ("", "planner"): "The `[planner]` table.",
    ("robot", "urdf"): "The arm's URDF: a path (relative to the working directory), "
    "else looked up inside pybullet_data.",
    ("robot", "ee_link"): "The end-effector link the features and pushes refer to.",
    ("robot", "start"): "Start as an end-effector position [x, y, z] (m), solved by IK. "
    "Give exactly one of `start` and `start_q`.",
    ("robot", "start_q"): "Start as a joint configuration (rad), one value per joint.",
    ("robot", "goal"): "Goal as an end-effector position [x, y, z] (m).",
    ("robot", "goal_q"): "Goal as a joint configuration (rad).",
    ("robot", "orientation"): "End-effector orientation kept by IK at start and goal; "
    "`free` for position only.",
    ("robot", "waypoints"): "Waypoints T of every plan (8 to 1,000).",
    ("deformation", "mu"): "mu of xi_H = xi_R + mu A^-1 U_H.",
    ("deformation", "window"): "Waypoints moved on each side of the push (1 to waypoints - 2).",
    ("deformation", "form"): "`windowed`, or `whole` (the deformation spans the trajectory; "
    "`window` is then ignored).",
    ("objects", "name"): "The object's name, referred to by features.",
    ("objects", "shape"): "How it is drawn and simulated.",
    ("objects", "train"): "Where it stood while the robot learned [x, y, z] (m); "
    "leave out for an object new at test time.",
    ("objects", "test"): "Where it stands now; leave out when it has not moved.",
    ("objects", "size"): "Box: [x, y, z] half-extents; cylinder: [radius, height, 0]; sphere: "
    "[radius, ...] (m), as the simulator and the collision model build them. Defaults by shape.",
    ("learner", "features"): "The features the robot has (names from `[[features]]`); "
    "default: all of them.",
    ("learner", "model"): "`frozen`: exact analytic copies at the training positions; "
    "`learned`: networks trained in the training layout (FERL).",
    ("learner", "identities"): "`unknown`: the robot sees positions but not which object is which.",
    ("learner", "initial"): "`given`: the weights below; `irl`: offline IRL on demonstrations.",
    ("learner", "demonstrations"): 'Demonstrations for `initial = "irl"`.',
    ("learner", "inputs"): "The parts of the task state learned features read.",
    ("learner", "theta"): "Initial weights {feature: weight}; unlisted features weigh 1.",
    ("learner", "alpha"): "Learning rate alpha of the weight update.",
    ("learner", "effort"): "The robot's model of the human's effort lambda in beta-hat; "
    "default: the human's.",
    ("human", "theta"): "The human's true weights {feature: weight}; unlisted features weigh 0.",
    ("human", "effort"): "lambda: the human's effort weight (torques in Nm).",
    ("human", "rationality"): "Boltzmann rationality of noisy pushes; default: rational.",
    ("human", "push"): "`force` at the end effector (J^T F) or any joint `torque`.",
    ("human", "corrections"): "How many pushes the human gives (0 to 10,000).",
    ("human", "one_feature_at_a_time"): "Each push about one feature only (the paper's "
    "Assumption 1).",
    ("policy", "threshold"): "P(E = 1 | beta) at or above which a beta counts as explaining.",
    ("policy", "risk"): "`strict` demands a higher level before tying a feature to a moved object.",
    ("policy", "max_tied"): "How many features may be tied to one moved object; default: any.",
    ("planner", "smoothness"): "Weight of the smoothness term of the planner's cost.",
    ("planner", "collisions"): (
        "Plan clear of the table and the objects where they stand now (default true)."
    ),
    ("planner", "margin"): "Distance (m) every link keeps from the table and the objects; 0.02.",
    ("planner", "joint_margin"): "How far (rad) plans stay inside the joint limits; 0.05.",
}

_TABLES = {
    "": "Top level",
    "robot": "[robot]",
    "deformation": "[deformation]",
    "objects": "[[objects]]",
    "features": "[[features]]",
    "learner": "[learner]",
    "human": "[human]",
    "policy": "[policy]",
    "planner": "[planner]",
}


@contextmanager
def _traced(module):
    """Record (table, field, method, type, default, check) of every read of _Table."""
    table = module._Table
    reads, depth = {}, [0]
    originals = {m: getattr(table, m) for m in ("get", "vector", "numbers", "weights", "tables")}
    originals["table"] = table.table

    def wrap(name):
        original = originals[name]

        def traced(self, key, *args, **kw):
            if depth[0] == 0:
                base = re.sub(r"\[\d+\]", "", self.where)
                reads.setdefault((base, key), []).append((name, args, kw))
            depth[0] += 1
            try:
                return original(self, key, *args, **kw)
            finally:
                depth[0] -= 1

        return traced

    for name in originals:
        setattr(table, name, wrap(name))
    try:
        yield reads
    finally:
        for name, original in originals.items():
            setattr(table, name, original)


def _describe_call(calls) -> tuple[str, str, str]:
    """(type, default, allowed values) from the parser's own call."""
    method, args, kw = calls[0]
    default = kw.get("default", args[-1] if method in ("vector", "numbers") and args else ...)
    allowed = ""
    if method == "get":
        kind = args[0] if args else kw.get("kind")
        kinds = kind if isinstance(kind, tuple) else (kind,)
        typ = " or ".join(
            {"str": "string", "int": "integer", "float": "number"}.get(k.__name__, k.__name__)
            for k in kinds
        )
        typ = typ.replace("bool", "boolean").replace("list", "array").replace("dict", "table")
        default = args[1] if len(args) > 1 else kw.get("default", ...)
        check = args[2] if len(args) > 2 else kw.get("check")
        cells = getattr(check, "__closure__", None) or ()
        names = getattr(getattr(check, "__code__", None), "co_freevars", ())
        for n, cell in zip(names, cells):
            if n == "listed":
                allowed = cell.cell_contents
        for n in getattr(getattr(check, "__code__", None), "co_names", ()):
            value = getattr(check, "__globals__", {}).get(n)
            if isinstance(value, tuple) and value and all(isinstance(x, str) for x in value):
                allowed = " or ".join(f"'{x}'" for x in value)
    elif method == "vector":
        typ = f"array of {args[0]} numbers"
        default = args[1] if len(args) > 1 else ...
    elif method == "numbers":
        typ = "array of numbers"
        default = args[0] if args else ...
    elif method == "weights":
        typ = "table of numbers"
        default = "{}"
    elif method == "tables":
        typ = "array of tables"
        default = "[]"
    else:  # table
        typ = "table"
        default = "{}" if (args and args[0] is not ...) or "default" in kw else ...
    return typ, _show(default), allowed


def _show(v) -> str:
    if v is ...:
        return "**required**"
    if v is None:
        return "—"
    if isinstance(v, str):
        return v if v in ("{}", "[]") else f'`"{v}"`'
    if isinstance(v, bool):
        return f"`{str(v).lower()}`"
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, list):
        return "`[" + ", ".join(_show(x).strip("`") for x in v) + "]`"
    return f"`{v}`"


def reference() -> str:
    """The generated Markdown: one table per TOML table."""
    from corrigible import scenario

    with _traced(scenario) as reads:
        for text in scenario.bundled().values():
            scenario.parse(text)

    rows = {}
    for (table, key), calls in reads.items():
        rows.setdefault(table, []).append((key, calls))
    documented = set(DESCRIPTIONS)
    read = {(t, k) for t, items in rows.items() for k, _ in items}
    undocumented = sorted(read - documented)
    stale = sorted(documented - read)
    if undocumented or stale:
        raise RuntimeError(
            "docs/hooks/scenario_reference.py is out of step with corrigible.scenario: "
            f"fields read by the parser without a description: {undocumented}; "
            f"descriptions of fields the parser does not read: {stale}"
        )

    out = []
    for table, title in _TABLES.items():
        if table == "features":
            out += _features(scenario.FEATURE_KINDS)
            continue
        if table not in rows:
            continue
        out += _header(title)
        for key, calls in rows[table]:
            typ, default, allowed = _describe_call(calls)
            if len({_describe_call([c])[1] for c in calls}) > 1:
                default = "from the file"
            out.append(_row(key, typ, default, allowed, DESCRIPTIONS[(table, key)]))
        out.append("")
    for name, kind in sorted(scenario.FEATURE_KINDS.items()):
        out += _header(f'`kind = "{name}"`')
        for f in kind["fields"]:
            if not f["objects"]:  # object fields are the `objects` list
                out.append(_row(f["name"], f["type"], _show(f["default"]), "", f["meaning"]))
        out.append("")
    return "\n".join(out)


def _header(title: str) -> list[str]:
    return [
        f"### {title}",
        "",
        "| field | type | default | allowed | meaning |",
        "|---|---|---|---|---|",
    ]


def _row(key, typ, default, allowed, meaning) -> str:
    allowed = allowed.replace("'", "`")
    meaning = meaning.replace("|", r"\|")
    return f"| `{key}` | {typ} | {default} | {allowed} | {meaning} |"


def _features(kinds: dict) -> list[str]:
    """The fields every `[[features]]` table has; the core reads them."""
    counts = {1: "one", 2: "two different ones"}
    takes = [f"{counts[k['objects']]} for `{n}`" for n, k in kinds.items() if k["objects"]]
    rows = [
        (
            "name",
            "string",
            "**required**",
            "",
            "The feature's name, used in weights and `[learner] features`.",
        ),
        (
            "kind",
            "string",
            "**required**",
            " or ".join(f"'{n}'" for n in kinds),
            "What it measures; the kind's own fields follow.",
        ),
        (
            "objects",
            "array",
            "`[]`",
            "",
            f"The objects it refers to: {', '.join(takes)}, none otherwise.",
        ),
    ]
    return [*_header("[[features]]"), *(_row(*r) for r in rows), ""]


def on_page_markdown(markdown, page, config, files):
    if PLACEHOLDER in markdown:
        return markdown.replace(PLACEHOLDER, reference())
    return markdown
