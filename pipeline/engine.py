"""The stage engine: one way to run a pipeline stage over the units of a project.

A stage (:mod:`thermocal.pipeline.stages`) is a :class:`Stage`: its **key
function** (``plan``: for every unit, a key hashing exactly what the unit's
outputs depend on, the outputs, and the job to run when they are stale), its
**job function** (one unit; picklable, it runs in a worker process or on a
Dask worker and writes its files whole: written to a temporary name, then
renamed) and its **outputs** (what ``--prune`` may remove).  The engine does
the rest, the same for every stage:

* the state file ``<stage folder>/.thermocal-state.json`` (per unit the key of
  its outputs; the content digests of input files, :mod:`thermocal.pipeline.digest`,
  cached on size + mtime);
* skip-if-fresh: a unit is recomputed only when its key changed, an output is
  missing, or ``--force``;
* running the stale units' jobs: serially, in a process pool or on a Dask
  cluster (:class:`thermocal.pipeline.parallel.UnitPool`, one for a whole run);
  a unit that fails is reported with its reason and skipped, the others complete;
* commit: the keys of the units computed are recorded, the failed units'
  forgotten (a failed unit keeps its previous outputs and is retried next run);
* pruning: outputs of units the run did not see are kept, and removed (with their
  state) only with ``--prune``, each path listed (docs/data-safety.md);
* ``last_run: {computed, skipped, failed, removed}`` saved in the state.

``calibrate`` runs the per-unit stages of one unit in one worker task
(:mod:`thermocal.pipeline.onepass`) and hands what it computed to the engine
as ``done`` (already written; recorded, reported as computed, not redone).
"""
from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from thermocal.acquisition.samples import write_json_atomic

from .digest import cache_entry, entry_matches

STATE_NAME = ".thermocal-state.json"


# ============================================================================ layout & state
class Layout:
    """Paths of one project: raw recordings, validation recordings, outputs."""

    def __init__(self, raw="data/raw", validation="data/validation", out="out"):
        self.raw, self.validation, self.out = Path(raw), Path(validation), Path(out)

    def __getattr__(self, name):  # out sub-folders: samples, cal, validate, …
        if name == "report_data":
            return self.out / "report-data"
        if name in ("samples", "cal", "validate", "tables", "firmware", "reports", "plots",
                    "fleet", "metrics"):
            return self.out / name
        raise AttributeError(name)


def key_hash(*parts) -> str:
    """The key of a unit's outputs: SHA-256 of what they depend on (JSON, sorted keys)."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


class State:
    """Per-unit input keys of one stage's outputs (``<dir>/.thermocal-state.json``)."""

    def __init__(self, folder: Path, stage: str):
        self.path = Path(folder) / STATE_NAME
        self.stage = stage
        try:
            self.data = json.loads(self.path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            self.data = {}
        self.data.setdefault("units", {})
        self.data.setdefault("files", {})
        self.data["stage"] = stage

    def key(self, unit: str) -> str | None:
        """The key recorded for a unit's outputs (None: never computed or failed)."""
        return self.data["units"].get(unit, {}).get("key")

    def fresh(self, unit: str, key: str, outputs: list[Path], force: bool = False) -> bool:
        return (not force and self.key(unit) == key and all(p.exists() for p in outputs))

    def set(self, unit: str, key: str) -> None:
        self.data["units"][unit] = {"key": key}

    def drop(self, unit: str) -> None:
        self.data["units"].pop(unit, None)

    def file_digest(self, path: Path) -> str:
        """The content digest of a file, cached on its size, times and inode
        (:func:`~thermocal.pipeline.digest.entry_matches`)."""
        d = self.cached_digest(path)
        if d is None:
            entry = cache_entry(path, self.was(path))
            self.data["files"][str(path)] = entry
            d = entry[2]
        return d

    def cached_digest(self, path: Path) -> str | None:
        """The cached digest of a file when its stat is the cached one
        (:func:`~thermocal.pipeline.digest.entry_matches`), else None (the file is not
        read)."""
        c = self.data["files"].get(str(path))
        return c[2] if entry_matches(c, path.stat()) else None

    def was(self, path: Path) -> str | None:
        """The digest cached for a path whatever its size and mtime now (None: none)."""
        c = self.data["files"].get(str(path))
        return c[2] if c else None

    def save(self, computed, skipped, failed: dict, removed=()) -> None:
        self.data["last_run"] = {"computed": sorted(computed), "skipped": sorted(skipped),
                                 "failed": dict(sorted(failed.items())),
                                 "removed": sorted(removed)}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.path, self.data)

    @property
    def failed(self) -> dict:
        return (self.data.get("last_run") or {}).get("failed", {})


# ============================================================================ pruning
def remove_paths(paths: list[Path]) -> None:
    for p in paths:
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        elif p.exists():
            p.unlink()


def rel_path(p: Path, base: Path) -> str:
    try:
        return str(p.relative_to(base)) + ("/" if p.is_dir() else "")
    except ValueError:
        return str(p)


def stale_paths(folder: Path, keep: set, suffixes) -> list[Path]:
    """Files (and folders) in ``folder`` named after a unit or run not in ``keep``."""
    out = []
    if folder.exists():
        for p in sorted(folder.iterdir()):
            if p.name.startswith("."):
                continue
            name = p.name
            for s in suffixes:
                if name.endswith(s):
                    name = name[: -len(s)]
                    break
            else:
                if not p.is_dir():
                    continue
            if name not in keep:
                out.append(p)
    return out


def absent_units(folder: Path, state: State, keep: set, suffixes) -> list[str]:
    """Units or runs with outputs (or state) in ``folder`` that are not in ``keep``."""
    names = {u for u in state.data["units"] if u not in keep}
    for p in stale_paths(folder, keep, suffixes):
        name = p.name
        for s in suffixes:
            if name.endswith(s):
                name = name[: -len(s)]
        names.add(name)
    return sorted(names)


@dataclass(frozen=True)
class Outputs:
    """One kind of a stage's outputs, for ``--prune``.

    ``kind``: ``"state"`` — the stage's own folder: outputs named ``<unit><suffix>``
    (and sub-folders named after a unit) and the units' state; ``"files"`` — files
    ``<name><suffix>`` in another folder; ``"dirs"`` — sub-folders named after a unit.
    ``names(keep)`` maps the units kept to the file names kept (default: the same).
    """
    folder: Callable[[Layout], Path]
    suffixes: tuple = ()
    kind: str = "state"
    names: Callable[[set], set] | None = None

    def prune(self, lay: Layout, state: State, keep: set) -> list[str]:
        """Remove the outputs of units not in ``keep``; the paths removed (relative to out)."""
        folder = self.folder(lay)
        keep = self.names(keep) if self.names else keep
        if self.kind == "state":
            for unit in list(state.data["units"]):
                if unit not in keep:
                    state.drop(unit)
            gone = stale_paths(folder, keep, self.suffixes)
        elif self.kind == "dirs":
            gone = stale_paths(folder, keep, ())
        else:
            if not folder.exists():
                return []
            gone = [p for p in sorted(folder.glob(f"*{self.suffixes[0]}"))
                    if p.stem not in keep]
        names = [rel_path(p, lay.out) for p in gone]
        remove_paths(gone)
        return names


# ============================================================================ the engine
@dataclass
class Work:
    """One unit planned by a stage's key function: its key, its outputs, its job."""
    unit: str
    key: str
    outputs: list[Path]
    job: dict
    check: Callable[[], bool] | None = None   # extra freshness condition, asked when fresh


@dataclass
class Plan:
    """What a stage's key function found: the units' work and the units kept upstream."""
    work: list[Work]
    keep: set
    failed: dict = field(default_factory=dict)    # units that failed while planning
    removed: list = field(default_factory=list)   # outputs withdrawn while planning
    notes: list = field(default_factory=list)


@dataclass
class Done:
    """Units a stage computed elsewhere (``calibrate``'s one pass): results and failures."""
    results: dict = field(default_factory=dict)
    failed: dict = field(default_factory=dict)
    files: dict = field(default_factory=dict)     # digest cache entries already computed
    inputs: dict | None = None                    # the inputs as listed there (ingest: the
                                                  # recordings by run), not listed again


@dataclass
class Options:
    """How a stage was asked to run: ``--force``, ``--prune``, what was done already."""
    force: bool = False
    prune: bool = False
    done: Done = field(default_factory=Done)

    def forced(self, unit: str) -> bool:
        """Recompute ``unit`` whatever its key (``--force``, unless this run did it already)."""
        return self.force and unit not in self.done.results

    def stale(self, state: "State", w: Work) -> bool:
        return not (state.fresh(w.unit, w.key, w.outputs, self.forced(w.unit))
                    and (w.check is None or w.check()))


@dataclass
class Stage:
    """A pipeline stage: its key function, its job function and its outputs.

    ``plan(lay, params, state, options)`` → :class:`Plan`; ``job(dict)`` → a dict with at
    least ``key``; ``outputs``: what ``--prune`` removes; ``finish(lay, params,
    results, plan)`` runs after commit and prune (stage-wide files) and returns
    notes; ``pool_from``: run in this process below this many stale units (light jobs).
    """
    name: str
    folder: Callable[[Layout], Path]
    plan: Callable[[Layout, dict, State, Options], Plan]
    job: Callable[[dict], dict]
    outputs: tuple[Outputs, ...]
    finish: Callable[[Layout, dict, dict, Plan], list] | None = None
    pool_from: int = 0


def run_jobs(func: Callable, jobs: list[dict], ex: dict, in_process: bool = False
             ) -> tuple[dict, dict]:
    """The jobs (each with ``unit``) on the run's executor: its pool, or a new one."""
    from .parallel import run_units

    key = lambda j: j["unit"]  # noqa: E731
    if in_process:
        return run_units(func, jobs, key=key, workers=1)
    if ex.get("pool") is not None:
        return ex["pool"].run(func, jobs, key=key)
    return run_units(func, jobs, key=key, workers=ex["workers"], scheduler=ex["scheduler"])


def run(stage: Stage, lay: Layout, params: dict, ex: dict, force: bool = False,
        prune: bool = False, done: Done | None = None) -> dict:
    """Run one stage over every unit its key function plans; see the module docstring."""
    opt = Options(force, prune, done or Done())
    state = State(stage.folder(lay), stage.name)
    state.data["files"].update(opt.done.files)
    for unit, r in opt.done.results.items():
        state.set(unit, r["key"])
    plan = stage.plan(lay, params, state, opt)
    jobs, skipped = [], []
    for w in plan.work:
        if w.unit in opt.done.failed:      # failed in this run already: not tried twice
            continue
        if w.unit in opt.done.results and opt.done.results[w.unit]["key"] == w.key:
            continue                       # computed in this run already (its outputs and
        if opt.stale(state, w):            # the stage-wide files are completed below)
            jobs.append({**w.job, "unit": w.unit, "key": w.key})
        else:
            skipped.append(w.unit)
    in_process = not ex.get("scheduler") and len(jobs) < stage.pool_from
    results, failed = run_jobs(stage.job, jobs, ex, in_process)
    results = {**{u: r for u, r in opt.done.results.items() if u not in results}, **results}
    failed = {**plan.failed, **opt.done.failed, **failed}
    for unit, r in results.items():        # commit: keys of what was computed
        state.set(unit, r["key"])
    for unit in failed:                    # the failed are retried next run
        state.drop(unit)
    removed = list(plan.removed)
    if prune:
        for o in stage.outputs:
            removed += o.prune(lay, state, plan.keep)
    notes = (stage.finish(lay, params, results, plan) if stage.finish else []) + plan.notes
    state.save(results, skipped, failed, removed)
    return {"computed": list(results), "skipped": skipped, "failed": failed,
            "removed": removed, "notes": notes}
