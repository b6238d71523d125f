"""The catalogue: the thesis' numbers and the comparisons ``mjxrl reproduce`` runs, as data.

Two files of ``configs/reproduction`` hold everything: ``thesis.toml`` the thesis' published tables
and quoted claims (with line numbers), ``comparisons.toml`` the reproduction protocol (per
comparison its kind, envs, algos, env steps, evaluation interval, claims and notes). This module
reads them into ``Comparison`` records (``COMPARISONS``, in the file's order); it plans and runs
nothing (``runner``) and computes nothing (``report``).
"""

from __future__ import annotations

import functools
import tomllib
from dataclasses import dataclass, field
from typing import Any


def _read(name: str) -> dict[str, Any]:
    from importlib import resources

    return tomllib.loads(resources.files("mjxrl.configs").joinpath("reproduction", name).read_text())


@functools.cache
def thesis_data() -> dict[str, Any]:
    """``configs/reproduction/thesis.toml``: the thesis' tables and claims, with line numbers
    (read once per process; callers only read it)."""
    return _read("thesis.toml")


def thesis_table(data: dict[str, Any], table_id: str) -> dict[str, Any]:
    """Table ``table_id`` (e.g. ``"4.2"``) of ``data`` (``thesis_data()``); KeyError if absent."""
    for t in data.get("table", []):
        if t["id"] == table_id:
            return t
    raise KeyError(f"thesis.toml has no table {table_id!r}")


def thesis_claim(data: dict[str, Any], claim_id: str) -> dict[str, Any] | None:
    """The quoted claim ``claim_id`` of ``data`` (``thesis_data()``), or None."""
    return next((c for c in data.get("claim", []) if c["id"] == claim_id), None)


@functools.cache
def catalogue_data() -> dict[str, Any]:
    """``configs/reproduction/comparisons.toml`` as read (once per process; callers only read it)."""
    return _read("comparisons.toml")


#: Seeds per run in the thesis; a run with fewer is reported, but its verdicts are "not comparable".
THESIS_SEEDS: int = catalogue_data()["protocol"]["seeds"]
#: The chapter-3 claims compare each seed's mean return over its last ``FINAL_EVALS`` evaluations.
FINAL_EVALS: int = catalogue_data()["protocol"]["final_evals"]


@dataclass(frozen=True)
class Claim:
    """``a`` is claimed better than (``>``) or about equal to (``~``) ``b`` on ``env``."""

    text: str
    env: str  # env (or batch) the values are keyed by
    a: str  # algo, or "setting:metric"
    b: str
    relation: str = ">"


@dataclass(frozen=True)
class ClaimSpec:
    """A claim of the catalogue, not yet bound to an env: ``for_env`` makes the ``Claim``."""

    a: str
    b: str
    relation: str = ">"
    text: str = ""  # empty: "a better than b" / "a about equal to b"

    def for_env(self, env: str) -> Claim:
        """This claim on ``env``: its text prefixed with ``"<env>: "``."""
        word = "about equal to" if self.relation == "~" else "better than"
        text = self.text or f"{self.a} {word} {self.b}"
        return Claim(f"{env}: {text}", env, self.a, self.b, self.relation)


@dataclass
class Comparison:
    """One claim group of the thesis (a table or a figure), as ``comparisons.toml`` describes it.

    ``kind`` names the planner (``runner.PLANNERS``) and the summary (``report.SUMMARIES``) that
    turn it into jobs and a report section; ``settings`` holds that kind's own keys (e.g. a sweep
    grid). ``steps`` is in the thesis' env steps (None: read from ``table``)."""

    id: str
    kind: str
    title: str
    where: str  # thesis section / table / figure
    envs: tuple[str, ...]
    algos: tuple[str, ...] = ()
    default_envs: tuple[str, ...] = ()  # what runs without --envs; empty: all of envs
    steps: int | None = None
    eval_every: int = 5000  # train.eval_interval at the thesis' scale
    table: str = ""  # thesis.toml table id
    reference: str = ""  # the algo every claim of a table / offline comparison is about
    claims: tuple[ClaimSpec, ...] = ()
    extra: dict[str, tuple[str, ...]] = field(default_factory=dict)  # per algo: --set overrides
    note: str = ""
    settings: dict[str, Any] = field(default_factory=dict)


_COMMON = {f for f in Comparison.__dataclass_fields__ if f != "settings"}


def _comparison(raw: dict[str, Any]) -> Comparison:
    raw = dict(raw)
    settings = {k: raw.pop(k) for k in list(raw) if k not in _COMMON}
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in settings.items()}
    return Comparison(
        id=raw["id"],
        kind=raw["kind"],
        title=raw["title"],
        where=raw["where"],
        envs=tuple(raw["envs"]),
        algos=tuple(raw.get("algos", ())),
        default_envs=tuple(raw.get("default_envs", ())),
        steps=raw.get("steps"),
        eval_every=raw.get("eval_every", Comparison.eval_every),
        table=raw.get("table", ""),
        reference=raw.get("reference", ""),
        claims=tuple(ClaimSpec(**c) for c in raw.get("claims", ())),
        extra={a: tuple(s) for a, s in raw.get("extra", {}).items()},
        note=raw.get("note", "").format(**fields),
        settings=settings,
    )


#: The comparisons by id, in ``comparisons.toml``'s order.
COMPARISONS: dict[str, Comparison] = {
    c.id: c for c in (_comparison(raw) for raw in catalogue_data()["comparison"])
}
