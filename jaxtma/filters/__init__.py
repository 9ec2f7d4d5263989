"""Filters as values: the UKF (with its batch-last kernel), the EKF and the IMM.

Each filter is a hashable ``NamedTuple`` of static configuration with the small protocol of
:class:`jaxtma.filters.base.Filter`; drivers receive one. :class:`Vmapped` wraps any filter so
that its batched methods ``vmap`` the readable per-trajectory ``run`` (``Vmapped(UKF())`` is the
reference of the UKF's fast kernel).
"""

from jaxtma.filters.base import Estimates, Filter, StepInfo, Vmapped
from jaxtma.filters.ekf import EKF
from jaxtma.filters.imm import IMM
from jaxtma.filters.ukf import UKF

#: The filter classes, for serialisation (``"filter": "ukf"`` in a params JSON).
FILTER_CLASSES = (UKF, EKF, IMM)

__all__ = ["Filter", "UKF", "EKF", "IMM", "Vmapped", "Estimates", "StepInfo", "FILTER_CLASSES"]
