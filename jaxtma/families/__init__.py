"""Seeded scenario families: distributions over engagements for the Monte Carlo engine.

A family is a hashable callable ``family(key) -> Scenario`` with scalar leaves: pure, jit- and
vmap-friendly (the engine calls ``jax.vmap(family)(keys)``). Floating leaves have ``dtype``
(default: the default float, float64 when x64 is enabled); onsets are int32.

Families are data (:mod:`jaxtma.families.spec`): a family file (TOML or JSON) declares every
quantity as a fixed value or a distribution, :func:`load` reads one into a :class:`Spec` (a
hashable NamedTuple that is itself the family), and the shipped files
(``jaxtma/families/data/*.toml``, :data:`SHIPPED`) are found by name (:func:`resolve`):

* ``paper`` (alias ``mixed``, the family the tuner trains on): the paper's geometry jittered
  (Tables 2 and 4): range U(2000, 4000) m; bearing U(15, 75); elevation U(30, 60); course
  U(225, 285); speed U(8, 12) m/s; pitch 90. With probability ``maneuver_fraction`` (0.5) a
  turn: onset an integer U{floor(5T/12), ..., floor(7T/12)} (250..350 at T = 600), rate
  U(2, 4) deg/s, next course = course +- U(20, 50) (sign even odds). Observer at the origin,
  5 m/s, course 90, level, straight. Noise 10 m, 0.33, 0.33 deg (the paper's).
* ``scenario1``, ``scenario2``: the paper's Tables 2 and 4 (fixed; the key is ignored).
* ``two_leg``, ``zigzag``: examples with observer legs (a 60 deg leg change at sample 150; a
  five-leg zig-zag against a closing target).
* ``broad`` (Python, :mod:`jaxtma.families.broad_family`): the robustness family.
* ``a+b`` (:class:`Mixture`, :mod:`jaxtma.families.mixture`): each key draws from one of the
  named families (equal shares), for a setting that must serve several engagement plans.

They draw exactly (bit for bit, the same keys giving the same Scenario leaves) what the
historical ``Paper`` and ``Preset`` classes drew: the spec sampler consumes the uniforms in
their order (:data:`jaxtma.families.spec.CORE_SLOTS`).

Minimum range. A family keeps the true (noiseless) range above
:data:`jaxtma.scenario.MIN_RANGE_M` = 50 m over the run:

* the shipped files **by construction**: target and observer move level (pitch 90 deg, depth
  rate 0, or a dive smaller than the least vertical separation), so the vertical separation
  ``R cos E`` stays above 50 m (1000 m for ``paper``: ``2000 m * cos 60 deg``). A user's file
  makes no such promise (``max_samples`` is ``None``); :func:`true_min_range` checks one
  scenario.
* :class:`Broad`: **by vectorised resample-and-select**. Each key draws one motion (target
  and observer velocities, manoeuvres) and ``candidates`` (default 4) initial target
  positions; one ``lax.scan`` over the ``num_samples`` samples steps the exact noiseless
  relative motion (:func:`jaxtma.scenario.closest_ranges`) for all candidates at once, and the
  first candidate whose smallest range is at least ``MIN_RANGE_M + 1 m`` is kept. About 0.4 %
  of candidates fail (measured on 20,000), so all 4 fail practically never; if they do, the
  first candidate's initial range is raised to ``MIN_RANGE_M + 1 m +`` the largest relative
  displacement over the run, which the triangle inequality keeps valid. The guarantee covers
  runs of up to ``num_samples`` samples (``max_samples``); the engine refuses longer runs.

:class:`Broad` (robustness): each key is an *overhead pass* with probability 0.1, else
*general*.

* General: range logU(100, 50000) m; bearing U(-180, 180) (all round, across north);
  elevation U(5, 175); target speed U(0.5, 15) m/s, course U(-180, 180), pitch U(70, 110).
  With probability 0.5 a target manoeuvre: onset U{max(3, floor(0.15 T)), ..., floor(0.75 T)},
  a turn at U(0.5, 6) deg/s to course +- U(10, 179); with probability 0.3 also a speed change
  to U(0.5, 15) m/s at U(0.05, 0.5) m/s^2; with probability 0.2 a pitch change to U(70, 110)
  at U(0.2, 2) deg/s. Observer: speed U(0, 10) m/s, course U(-180, 180), horizontal; with
  probability 0.3 a turn at onset U{floor(0.1 T), ..., floor(0.8 T)}, rate U(0.5, 3) deg/s,
  to course +- U(20, 179).
* Overhead pass: target and observer straight and horizontal; target speed U(3, 15) m/s,
  observer speed U(0, 0.6) x target speed, observer course U(-180, 180); the horizontal
  relative motion (direction U(-180, 180)) passes the observer at time
  ``max(U(0.2, 0.8) T dt, 100 m / relative speed)`` with a horizontal miss distance of
  U(-0.03, 0.03) x the vertical separation, which is logU(60, min(2000, horizontal
  range / tan 5 deg)) m, above or below with even odds.
* Both: observer initial position x, y U(-5000, 5000) m, depth U(0, 500) m; noise
  sigma_range logU(3, 30) m, sigma_bearing and sigma_elevation logU(0.1, 1) deg each.

Random acceleration: a family states ``random_acceleration``: ``False`` means every scenario
it draws has ``sigma_accel == 0``, so the simulator may skip the acceleration draw
(:func:`random_acceleration`; the results are the same, and the engine checks the promise). A
spec states it from its ``target.sigma_accel`` (fixed 0: ``False``); a family without the
attribute is taken to draw random acceleration.

Keys: every draw of a family comes from its ``key``; a family never draws measurement noise
(the engine passes a separate key to the simulator).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from jaxtma.families.broad_family import MAX_RELATIVE_SPEED, RANGE_MARGIN_M, Broad
from jaxtma.families.mixture import Mixture
from jaxtma.families.spec import (
    Dist,
    Leg,
    Maneuver,
    Noise,
    Observer,
    Spec,
    Target,
    fixed,
    load,
    loads,
    parse,
    to_dict,
    to_toml,
)
from jaxtma.scenario import closest_ranges, true_min_range

__all__ = [
    "Mixture",
    "Spec",
    "Dist",
    "Target",
    "Maneuver",
    "Leg",
    "Observer",
    "Noise",
    "fixed",
    "load",
    "loads",
    "parse",
    "to_dict",
    "to_toml",
    "SHIPPED",
    "ALIASES",
    "shipped",
    "names",
    "resolve",
    "Preset",
    "Paper",
    "Broad",
    "scenario1",
    "scenario2",
    "paper",
    "broad",
    "mixed",
    "FAMILIES",
    "get_family",
    "by_name",
    "random_acceleration",
    "true_min_range",
    "closest_ranges",
    "MAX_RELATIVE_SPEED",
    "RANGE_MARGIN_M",
]

_DATA = resources.files("jaxtma.families") / "data"
#: Names of the shipped family files (``jaxtma/families/data/NAME.toml``).
SHIPPED = tuple(sorted(p.name[: -len(".toml")] for p in _DATA.iterdir()
                       if p.name.endswith(".toml")))  # fmt: skip
#: Other names of shipped families.
ALIASES = {"mixed": "paper"}
_PYTHON = {"broad": "robustness (Python): 100 m-50 km, all bearings, observer turns, overhead"}
_CACHE: dict[str, Spec] = {}


def random_acceleration(family) -> bool:
    """Whether ``family`` may draw scenarios with ``sigma_accel != 0`` (static).

    ``False`` only where the family states ``random_acceleration = False``: the simulator then
    skips the acceleration draw (:func:`jaxtma.batch_sim.simulate_batch`).

    Args:
        family: a scenario family (``key -> Scenario``; a :class:`Spec` or any callable).

    Returns:
        The flag (Python bool).
    """
    return bool(getattr(family, "random_acceleration", True))


def shipped(name: str) -> Spec:
    """The spec of a shipped family file (or alias), as the file states it.

    Args:
        name: a shipped family's name or alias (``"paper"``, ``"broad"``, ...).

    Returns:
        Its :class:`Spec`.

    Raises:
        ValueError: naming the shipped families.
    """
    name = ALIASES.get(name, name)
    if name not in SHIPPED:
        raise ValueError(f"family = {name!r}: allowed {', '.join(names())}")
    if name not in _CACHE:
        text = (_DATA / f"{name}.toml").read_text(encoding="utf-8")
        _CACHE[name] = loads(text, f"jaxtma/families/data/{name}.toml")
    return _CACHE[name]


def names() -> tuple[str, ...]:
    """Every family name :func:`resolve` accepts (shipped files, aliases, Python families)."""
    return tuple(sorted([*SHIPPED, *ALIASES, *_PYTHON]))


def describe() -> list[tuple[str, str]]:
    """``(name, one-line description)`` of every named family."""
    out = []
    for n in names():
        if n in ALIASES:
            out.append((n, f"alias of {ALIASES[n]} (the family the tuner trains on)"))
        elif n in _PYTHON:
            out.append((n, _PYTHON[n]))
        else:
            out.append((n, shipped(n).description))
    return out


def resolve(name_or_path, num_samples: int | None = None, dtype=None, *,
            maneuver_fraction: float | None = None):  # fmt: skip
    """A family from a name (:func:`names`) or the path of a family file (``.toml``/``.json``).

    Args:
        name_or_path: a shipped name, ``broad``, a path, or several of them joined by ``+``
            (``two_leg+zigzag``): a :class:`Mixture` drawing from each with equal weights.
        num_samples: run length (replaces the file's ``samples``; default: the file's, 600
            for ``broad``).
        dtype: floating dtype of the scenario leaves (default: the default float).
        maneuver_fraction: replaces the file's ``maneuver.fraction`` (``None``: keep it).

    Raises:
        ValueError: an unknown name that is no file, or a bad file (naming the key).
    """
    text = str(name_or_path)
    if "+" in text and not Path(text).exists():
        parts = [p.strip() for p in text.split("+")]
        if any(not p for p in parts):
            raise ValueError(f"family = {text!r}: an empty name in a mixture ('a+b')")
        components = tuple(
            resolve(p, num_samples, dtype, maneuver_fraction=maneuver_fraction) for p in parts
        )
        return Mixture(components, name=text).validate()
    if text == "broad":
        if maneuver_fraction is not None:
            raise ValueError("maneuver_fraction applies to family files, not to broad")
        return Broad(600 if num_samples is None else num_samples, dtype=dtype).validate()
    if text in SHIPPED or text in ALIASES:
        spec = shipped(text)
    elif text.endswith((".toml", ".json")) or Path(text).exists():
        spec = load(text)
    else:
        raise ValueError(
            f"family = {text!r}: allowed {', '.join(names())} or the path of a family file "
            "(.toml or .json)"
        )
    if num_samples is not None:
        spec = spec._replace(samples=num_samples)
    if maneuver_fraction is not None:
        spec = spec._replace(maneuver=spec.maneuver._replace(fraction=float(maneuver_fraction)))
    return spec._replace(dtype=dtype).validate()


def Paper(
    maneuver_fraction: float = 0.5,
    num_samples: int = 600,
    dtype=None,
    onset_window: tuple | None = None,
    observer_course_deg: float = 90.0,
) -> Spec:
    """The shipped ``paper`` spec with a manoeuvre fraction, run length and dtype.

    Kept for the historical ``Paper(...)`` constructor: ``onset_window`` ``(low, high)``
    fractions of the run replace the default 5/12..7/12 window, ``observer_course_deg`` the
    observer's course. Call ``.validate()`` (as before) to check the values.

    Args:
        maneuver_fraction: share of manoeuvring targets, [0, 1].
        num_samples: the run length ``T`` the onsets are drawn for.
        dtype: floating dtype of the drawn scenarios (``None``: the default float).
        onset_window: ``(low, high)`` fractions of the run for the manoeuvre onset.
        observer_course_deg: the observer's course (deg).

    Returns:
        The :class:`Spec` (not yet validated).
    """
    spec = shipped("paper")
    m = spec.maneuver._replace(fraction=maneuver_fraction)
    if onset_window is not None:
        m = m._replace(onset_fraction=tuple(onset_window))
    leg = spec.observer.legs[0]._replace(course=fixed(observer_course_deg))
    return spec._replace(samples=num_samples, dtype=dtype, maneuver=m,
                         observer=spec.observer._replace(legs=(leg,)))  # fmt: skip


def Preset(name: str = "scenario1", dtype=None) -> Spec:
    """A fixed paper preset (``"scenario1"`` or ``"scenario2"``), the shipped file's spec.

    Args:
        name: ``"scenario1"`` or ``"scenario2"``.
        dtype: floating dtype of the scenario (``None``: the default float).

    Returns:
        The :class:`Spec` of the fixed scenario.
    """
    if name not in ("scenario1", "scenario2"):
        raise ValueError(f"Preset name = {name!r}: allowed 'scenario1', 'scenario2'")
    return shipped(name)._replace(dtype=dtype)


def mixed(maneuver_fraction: float = 0.5, num_samples: int = 600, dtype=None) -> Spec:
    """Paper-like geometry with ``maneuver_fraction`` of manoeuvring targets (for tuning).

    Args:
        maneuver_fraction: share of manoeuvring targets, [0, 1].
        num_samples: the run length ``T``.
        dtype: floating dtype of the drawn scenarios (``None``: the default float).

    Returns:
        The :class:`Spec`.

    Raises:
        ValueError: if ``maneuver_fraction`` is outside [0, 1].
    """
    return Paper(maneuver_fraction, num_samples, dtype).validate()


scenario1 = Preset("scenario1")
scenario2 = Preset("scenario2")
paper = Paper()
broad = Broad()

#: Family constructors by name: ``FAMILIES[name](num_samples, dtype)``.
FAMILIES = {n: (lambda num_samples=600, dtype=None, _n=n: resolve(_n, num_samples, dtype))
            for n in names()}  # fmt: skip


def get_family(name: str, num_samples: int = 600, dtype=None, *, maneuver_fraction: float = 0.5):
    """A family by name or file path (:func:`resolve`).

    Args:
        name: a name of :func:`names` or the path of a family file.
        num_samples: run length (replaces the file's ``samples``).
        dtype: floating dtype of the scenario leaves (``None``: the default float).
        maneuver_fraction: fraction of manoeuvring scenarios, replacing ``paper``'s (and
            ``mixed``'s: the same family) ``maneuver.fraction``; ignored for other names.

    Returns:
        The family value (hashable, ``key -> Scenario``).

    Raises:
        ValueError: for an unknown name that is no file, or a bad family file.
    """
    mf = maneuver_fraction if str(name) in ("paper", "mixed") else None
    return resolve(name, num_samples, dtype, maneuver_fraction=mf)


by_name = get_family
