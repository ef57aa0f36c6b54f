"""Study files: which settings a sweep runs, how often, and which metrics it reports.

A study (TOML) names fixed :class:`sim.batch.Setting` fields in ``[base]`` and, in each
``[[group]]``, axes whose cartesian product (in the order the axes are written) gives that
group's settings; the study is the groups one after another. Axis and base names are the
Setting's field names, read from the dataclass itself, so a field added there (``reading``,
say) is a study axis with no change here; values are checked against the field's type and
then by ``Setting`` itself. ``t_back`` (and any float field) takes ``"inf"``; ``t_back`` also
``"dynamic"`` (eq. 31-33). The paper's Section 6.1 study is ``deploy/studies/paper.toml`` (``--study paper``).
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import math
import sys
import typing
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from pheromone.errors import PheromoneError
from protocol.config import ConfigError, describe_validation_error, load_document
from sim.batch import RunResult, Setting

#: Where the studies shipped with pheronet are: ``deploy/studies`` of a source checkout (an
#: editable install), and the copy pip installs under ``<prefix>/share/pheronet/studies``
#: (pyproject's ``data-files``) for any other install.
SHIPPED_STUDY_DIRS = (Path(__file__).resolve().parent.parent / "deploy" / "studies",
                      Path(sys.prefix) / "share" / "pheronet" / "studies")

#: The study ``swarm-sim sweep`` runs without ``--study``: Section 6.1, Figures 6, 8 and 9.
PAPER_STUDY = "paper"

#: RunResult fields that are not metrics (identity and maps).
_NOT_METRICS = {"setting", "rep", "seed", "visits", "network"}


class StudyError(ConfigError):
    """A study file that cannot be run; the message names the field and the value."""


def study_path(study: str) -> Path:
    """``--study``: a study file, or the name of a study shipped with pheronet (``paper``,
    ``laws``), found in :data:`SHIPPED_STUDY_DIRS`."""
    path = Path(study)
    if path.suffix or len(path.parts) > 1:
        return path
    for folder in SHIPPED_STUDY_DIRS:
        if (folder / f"{study}.toml").is_file():
            return folder / f"{study}.toml"
    names = sorted({p.stem for d in SHIPPED_STUDY_DIRS if d.is_dir() for p in d.glob("*.toml")})
    raise StudyError(f"study {study!r}: neither a file nor a shipped study "
                     f"(shipped: {', '.join(names) or 'none found'})")


@cache
def setting_fields() -> dict[str, Any]:
    """Setting field name -> its type (resolved annotation), in declaration order."""
    hints = typing.get_type_hints(Setting)
    return {f.name: hints[f.name] for f in dataclasses.fields(Setting)}


@cache
def required_fields() -> tuple[str, ...]:
    """Setting fields without a default: every study must give them in [base] or an axis."""
    return tuple(f.name for f in dataclasses.fields(Setting)
                 if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)


@cache
def metric_names() -> tuple[str, ...]:
    """The RunResult fields a study may report (coverage, mse, idleness, ...)."""
    return tuple(f.name for f in dataclasses.fields(RunResult) if f.name not in _NOT_METRICS)


@cache
def _adapter(name: str) -> TypeAdapter:
    return TypeAdapter(setting_fields()[name], config=ConfigDict(strict=True))


def _accepts_float(tp: Any) -> bool:
    return tp is float or float in typing.get_args(tp)


def coerce_value(name: str, value: Any) -> Any:
    """One study value for Setting field ``name``, typed as the field is (``"inf"`` for floats)."""
    if value == "inf" and _accepts_float(setting_fields()[name]):
        value = math.inf
    try:
        return _adapter(name).validate_python(value)
    except ValidationError as exc:
        msg = exc.errors()[0]["msg"]
        raise StudyError(f"{name}={value!r}: {msg}") from None


class StudySpec(BaseModel):
    """The file's structure; field names and values are checked by :func:`parse_study`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(min_length=1)
    description: str = ""
    reps: int = Field(10, ge=1, strict=True)
    seed: int = Field(0, strict=True)
    metrics: list[str] = Field(default_factory=lambda: ["coverage", "mse"], min_length=1)
    base: dict[str, Any] = Field(default_factory=dict)
    group: list[dict[str, list[Any]]] = Field(min_length=1)


@dataclass(frozen=True)
class Study:
    """A checked study: its settings in file order, the axes that vary, the raw spec."""

    name: str
    description: str
    reps: int
    seed: int
    metrics: tuple[str, ...]
    axes: tuple[str, ...]
    """Setting fields that are an axis of any group, in order of first appearance."""
    settings: tuple[Setting, ...]
    spec: dict
    """The document it was parsed from (after overrides): what ``--resume`` re-reads."""

    @property
    def runs(self) -> int:
        return len(self.settings) * self.reps


def parse_study(doc: dict, source: str = "study") -> Study:
    """Check a study document and expand it; :class:`StudyError` names the bad field."""
    try:
        spec = StudySpec.model_validate(doc)
    except ValidationError as exc:
        raise StudyError(f"{source}: {describe_validation_error(exc)}") from None
    fields = setting_fields()
    known = ", ".join(fields)
    for m in spec.metrics:
        if m not in metric_names():
            raise StudyError(f"{source}: metrics={m!r}: not a metric (one of {', '.join(metric_names())})")
    base: dict[str, Any] = {}
    for k, v in spec.base.items():
        if k not in fields:
            raise StudyError(f"{source}: base.{k}: not a Setting field (one of {known})")
        try:
            base[k] = coerce_value(k, v)
        except StudyError as exc:
            raise StudyError(f"{source}: base.{exc}") from None
    axes: list[str] = []
    settings: list[Setting] = []
    seen: dict[str, int] = {}
    for gi, group in enumerate(spec.group, start=1):
        where = f"{source}: group {gi}"
        values: dict[str, list[Any]] = {}
        for k, vs in group.items():
            if k not in fields:
                raise StudyError(f"{where}: {k}: not a Setting field (one of {known})")
            if k in base:
                raise StudyError(f"{where}: {k}: both in [base] and an axis")
            if not vs:
                raise StudyError(f"{where}: {k}: an axis needs at least one value")
            try:
                values[k] = [coerce_value(k, v) for v in vs]
            except StudyError as exc:
                raise StudyError(f"{where}: {exc}") from None
            if k not in axes:
                axes.append(k)
        missing = [k for k in required_fields() if k not in base and k not in values]
        if missing:
            raise StudyError(f"{where}: {missing[0]}: missing (give it in [base] or as an axis)")
        for combo in itertools.product(*values.values()):
            try:
                s = Setting(**base, **dict(zip(values, combo, strict=True)))
            except PheromoneError as exc:
                raise StudyError(f"{where}: {exc}") from None
            if s.key() in seen:
                raise StudyError(f"{where}: {s.label} repeats a setting of group {seen[s.key()]}")
            seen[s.key()] = gi
            settings.append(s)
    return Study(name=spec.name, description=spec.description, reps=spec.reps, seed=spec.seed,
                 metrics=tuple(spec.metrics), axes=tuple(axes), settings=tuple(settings),
                 spec=copy.deepcopy(doc))


def load_study_document(path: Path) -> dict:
    """A study file as a document; a missing or unreadable file is a :class:`StudyError`."""
    try:
        return load_document(path)
    except ConfigError as exc:
        raise StudyError(str(exc)) from None


def load_study(study: str | Path) -> Study:
    """A study file, or a shipped study by name (:func:`study_path`)."""
    path = study_path(str(study))
    return parse_study(load_study_document(path), str(path))


def _laws_of(group: dict, base: dict) -> list:
    return list(group["law"]) if "law" in group else [base.get("law")]


def apply_overrides(
    doc: dict,
    *,
    robots: Sequence[int] | None = None,
    t_backs: Sequence[float] | None = None,
    laws: Sequence[str] | None = None,
    no_dynamic: bool = False,
    no_random: bool = False,
    fixed: dict[str, Any] | None = None,
    axes: dict[str, list[Any]] | None = None,
    reps: int | None = None,
    seed: int | None = None,
) -> dict:
    """The study with ``swarm-sim sweep``'s flags applied (a new document).

    ``robots`` replaces every robots axis; ``t_backs`` the fixed t_back values of every group
    that runs a law other than random (which ignores t_back), keeping ``"dynamic"`` unless
    ``no_dynamic``; ``laws`` replaces the non-random laws of every law axis; ``no_random``
    drops f_random; ``fixed`` sets Setting fields for every world (into [base], replacing any
    axis of that name); ``axes`` makes fields an axis of every group (``--readings``, say)."""
    doc = copy.deepcopy(doc)
    base = doc.setdefault("base", {})
    groups = doc.get("group", [])
    for k, v in (fixed or {}).items():
        base[k] = "inf" if isinstance(v, float) and math.isinf(v) else v
        for g in groups:
            g.pop(k, None)
    for k, vs in (axes or {}).items():
        base.pop(k, None)
        for g in groups:
            g[k] = list(vs)
    if reps is not None:
        doc["reps"] = reps
    if seed is not None:
        doc["seed"] = seed
    kept = []
    for g in groups:
        if robots is not None and "robots" in g:
            g["robots"] = list(robots)
        non_random = [law for law in _laws_of(g, base) if law != "random"]
        if laws is not None and "law" in g and non_random:
            g["law"] = [law for law in g["law"] if law == "random"] + list(laws)
        if "t_back" in g and non_random:
            tbs = g["t_back"]
            if t_backs is not None:
                tbs = ["inf" if math.isinf(t) else t for t in t_backs] + [t for t in tbs if t == "dynamic"]
            if no_dynamic:
                tbs = [t for t in tbs if t != "dynamic"]
            g["t_back"] = tbs
        if no_random and "law" in g:
            g["law"] = [law for law in g["law"] if law != "random"]
        if no_random and base.get("law") == "random":
            continue
        if all(g.get(k, [None]) for k in g):
            kept.append(g)
    doc["group"] = kept
    return doc
