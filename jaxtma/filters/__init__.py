"""Filters as values: the UKF (with its batch-last kernel), the EKF, the IMM and the turn models.

Each filter is a hashable ``NamedTuple`` of static configuration with the contract of
:mod:`jaxtma.filters.base` (:class:`Filter`, the algorithm; :class:`Driven`, what drivers may
ask of it); drivers receive one. The modules: ``base`` (the contract and its outputs),
``scaffold`` (the single-model Kalman step with the detector, :class:`DetectorFilter`, that the
UKF and the EKF subclass), ``drivers`` (the scan, streaming and batching drivers, the defaults
:class:`ReferenceFilter` and :class:`Vmapped`), ``ukf`` / ``fast_ukf`` / ``ekf`` /
``imm``, and the coordinated-turn filters of issue 16, ``ct_ukf`` (:class:`CTUKF`) and
``mixed_imm`` (:class:`MixedIMM`, CV and CT modes), and ``known_turn`` (:class:`KnownTurnUKF`,
the UKF told the true turn rate: the clairvoyant turn bound, not a filter one could field, so
not in :data:`FILTER_CLASSES`).
:class:`Vmapped` wraps any filter so that its batched methods ``vmap`` the readable
per-trajectory ``run`` (``Vmapped(UKF())`` is the reference of the UKF's fast kernel).

:data:`FILTER_CLASSES` lists the classes a filter's name (``"filter": "ukf"`` in a params JSON,
``--filter ukf`` on the command line) may stand for; :func:`register` adds one.
"""

from typing import Any

from jaxtma.filters.base import Driven, Estimates, Filter, StepInfo
from jaxtma.filters.ct_ukf import CTUKF
from jaxtma.filters.drivers import ReferenceFilter, Vmapped
from jaxtma.filters.ekf import EKF
from jaxtma.filters.imm import IMM
from jaxtma.filters.known_turn import KnownTurnUKF
from jaxtma.filters.mixed_imm import MixedIMM
from jaxtma.filters.scaffold import DetectorFilter
from jaxtma.filters.ukf import UKF

#: The filter classes by which a name is read (serialisation and the CLI's ``--filter``); the
#: shipped three, the turn models, then those added by :func:`register`.
FILTER_CLASSES: list[Any] = [UKF, EKF, IMM, CTUKF, MixedIMM]


def register(cls: type) -> type:
    """Make a filter class known by its ``kind`` to params files and the CLI; returns ``cls``.

    Usable as a class decorator. The class needs ``kind``, ``schema`` and ``config_options``
    (see :class:`jaxtma.filters.base.Driven`; README, "Adding a filter"). Registering the
    same class twice is a no-op.

    Raises:
        ValueError: if ``cls`` lacks one of those, or another class holds its ``kind``.
    """
    missing = [name for name in ("kind", "schema", "config_options") if not hasattr(cls, name)]
    if missing:
        raise ValueError(f"filter class {cls.__name__} has no {', '.join(missing)}")
    entry: Any = cls
    kind = entry.kind
    for known in FILTER_CLASSES:
        if known is cls:
            return cls
        if known.kind == kind:
            raise ValueError(f"filter kind {kind!r} is {known.__name__}'s already")
    FILTER_CLASSES.append(cls)
    return cls


__all__ = [
    "Filter",
    "Driven",
    "UKF",
    "EKF",
    "IMM",
    "CTUKF",
    "MixedIMM",
    "KnownTurnUKF",
    "DetectorFilter",
    "ReferenceFilter",
    "Vmapped",
    "Estimates",
    "StepInfo",
    "FILTER_CLASSES",
    "register",
]
