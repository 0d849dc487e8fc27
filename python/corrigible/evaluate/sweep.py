"""The sweep: every method on every generated scene, in parallel, resumable.

Each finished scene is written to ``OUT/scenes/<id>.json`` as soon as it is
done, so a rerun with the same arguments skips it. Scene results depend only
on (family, seed, split, methods, teacher, model): the same arguments give the
same files, bit for bit, except the timings under ``seconds_per_correction``.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from .methods import METHODS
from .scenes import FAMILIES, SPLITS

#: name -> (scenes per family, methods)
PRESETS = {
    "tiny": (1, ("beta_adaptive", "repair", "oracle")),
    "small": (25, METHODS),
    "full": (250, METHODS),
}


@dataclass
class Task:
    family: str
    seed: int
    split: str
    methods: tuple
    teacher: str
    model: dict | None
    features: str = "frozen"
    trace_end: float | None = None
    tail_margin: float = 0.0

    def settings(self) -> dict:
        """What a stored result must match to be reused by a rerun."""
        return {
            "teacher": self.teacher,
            "model": self.model,
            "features": self.features,
            "trace_end": self.trace_end,
            "tail_margin": self.tail_margin,
        }

    @property
    def id(self) -> str:
        return f"{self.family}-{self.split}-{self.seed:05d}"


def _run_task(task: Task) -> dict:
    from ..diagnosis import ShareModel
    from .methods import run_scene
    from .scenes import generate

    t0 = time.perf_counter()
    spec = generate(task.family, task.seed, task.split)
    model = ShareModel(**task.model) if task.model else None
    out = run_scene(
        spec,
        task.methods,
        teacher=task.teacher,
        model=model,
        features=task.features,
        trace_end=task.trace_end,
        tail_margin=task.tail_margin,
    )
    out["scene"]["rejections"] = spec.rejections
    out["settings"] = task.settings()
    out["seconds"] = time.perf_counter() - t0
    return out


def _pool_map(tasks: list[Task], workers: int, ray_address: str | None):
    """Results in completion order, from local processes or a Ray cluster."""
    if ray_address is not None:
        try:
            import ray
        except ImportError:
            from ..errors import ParameterError

            raise ParameterError(
                "--ray needs Ray: pip install 'corrigible[ray]' (or pip install ray)"
            ) from None
        if not ray.is_initialized():
            ray.init(address=None if ray_address == "local" else ray_address, log_to_driver=False)
        remote = ray.remote(_run_task)
        pending = [remote.remote(t) for t in tasks]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
        return
    if workers <= 1:
        for t in tasks:
            yield _run_task(t)
        return
    import multiprocessing as mp

    # Fresh interpreters: PyBullet and the native pools must not be forked mid-use.
    with mp.get_context("spawn").Pool(workers) as pool:
        yield from pool.imap_unordered(_run_task, tasks)


def _progress(done: int, total: int, t0: float, stream) -> None:
    el = time.perf_counter() - t0
    eta = el / done * (total - done) if done else float("nan")
    width = 30
    bar = "#" * int(width * done / max(total, 1))
    stream.write(
        f"\r  [{bar:<{width}}] {done}/{total} scenes, {el:5.0f} s, about {eta:4.0f} s left"
    )
    stream.flush()


def run_sweep(
    out: str | os.PathLike,
    *,
    families=FAMILIES,
    n: int | None = None,
    methods=None,
    split: str = "dev",
    preset: str = "small",
    workers: int | None = None,
    ray: str | None = None,
    teacher: str = "exact",
    model: dict | None = None,
    first_seed: int = 0,
    features: str = "frozen",
    trace_end: float | None = None,
    tail_margin: float = 0.0,
    quiet: bool = False,
    command: str = "",
) -> dict:
    """Run (or resume) a sweep into `out` and write its report; returns the
    summary (corrigible.evaluate.report.aggregate plus meta)."""
    from .._files import write_atomic
    from .report import write_report

    if preset not in PRESETS:
        raise ValueError(f"preset: unknown '{preset}' (known: {', '.join(PRESETS)})")
    if split not in SPLITS:
        raise ValueError(f"split: must be one of {tuple(SPLITS)}, got {split!r}")
    bad = [f for f in (families or ()) if f not in FAMILIES]
    if bad:
        raise ValueError(f"families: unknown {bad} (known: {', '.join(FAMILIES)})")
    families = tuple(FAMILIES if families is None else families)
    n_default, m_default = PRESETS[preset]
    n = n_default if n is None else int(n)
    if n < 1:
        raise ValueError(f"n: must be >= 1, got {n}")
    methods = tuple(m_default if methods is None else methods)
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ValueError(f"methods: unknown {bad} (known: {', '.join(METHODS)})")
    if "oracle" not in methods:
        methods = (*methods, "oracle")  # regret is measured against it
    workers = (os.cpu_count() or 1) if workers is None else max(1, int(workers))
    root = Path(out)
    scenes = root / "scenes"
    scenes.mkdir(parents=True, exist_ok=True)
    tasks = [
        Task(f, s, split, methods, teacher, model, features, trace_end, tail_margin)
        for f in families
        for s in range(first_seed, first_seed + n)
    ]
    results, todo = [], []
    for t in tasks:
        p = scenes / f"{t.id}.json"
        if p.exists():
            try:
                r = json.loads(p.read_text())
                if set(r["methods"]) >= set(methods) and r.get("settings") == t.settings():
                    results.append(r)
                    continue
            except (OSError, ValueError, KeyError):
                pass  # unreadable: run it again
        todo.append(t)
    say = (lambda s: None) if quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    say(
        f"corrigible evaluate: {len(tasks)} scenes ({len(results)} already done), "
        f"methods {', '.join(methods)}, split {split}, "
        f"{'ray ' + ray if ray else f'{workers} worker(s)'}"
    )
    t0 = time.perf_counter()
    for i, r in enumerate(_pool_map(todo, workers, ray), 1):
        # Atomic with a unique temporary name: a killed run never leaves half a
        # file behind, and two sweeps into one folder do not write one .tmp.
        write_atomic(scenes / f"{r['scene']['id']}.json", json.dumps(r, sort_keys=True, indent=1))
        results.append(r)
        if not quiet:
            _progress(i, len(todo), t0, sys.stderr)
    if todo and not quiet:
        sys.stderr.write("\n")
    rejections: dict = {}
    for r in results:
        fam = r["scene"]["family"]
        rejections[fam] = rejections.get(fam, 0) + sum(r["scene"].get("rejections", {}).values())
    from ..diagnosis import ShareModel

    meta = {
        "split": split,
        "preset": preset,
        "n_scenes": len(tasks),
        "rejections": rejections,
        "seconds": round(time.perf_counter() - t0, 1),
        "n_run": len(todo),  # scenes this invocation ran (the rest were resumed)
        "workers": workers if not ray else f"ray {ray}",
        "command": command,
        "teacher": teacher,
        "robot_features": features,
        "constants": (ShareModel(**model) if model else ShareModel()).to_json(),
    }
    summary = write_report(results, root, meta=meta)
    say(f"report: {root / 'report.md'}")
    return summary
