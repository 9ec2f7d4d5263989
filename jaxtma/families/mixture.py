"""A mixture of families: each key draws one component family, then its scenario.

Tuning on one observer plan gives a setting for that plan; a setting for the engagements a
user will meet is tuned on a family that spans them. :class:`Mixture` makes such a family from
the ones already written, without a new file: ``Mixture((two_leg, zigzag))`` draws half of
its scenarios from each (or in the proportions of ``weights``), and the CLI takes the same as
``--family two_leg+zigzag`` (names or files, :func:`jaxtma.families.resolve`).

Keys. A key ``k`` picks its component with a uniform drawn from ``fold_in(k, PICK_SALT)`` and
hands ``k`` itself to the component, so the scenario of a key that picks component ``i`` is
exactly (bit for bit) the scenario that component draws alone from ``k``; a mixture of one
family is that family. Every component is evaluated for every key (the pick is a select, so
the mixture stays one vmap-friendly program); drawing a scenario is a small part of a run.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxtma.scenario import Scenario

__all__ = ["PICK_SALT", "Mixture"]

#: ``fold_in`` constant of the uniform that picks a key's component.
PICK_SALT = 0x0B1E7D


class Mixture(NamedTuple):
    """A family drawing each scenario from one of ``components``, picked with ``weights``.

    Attributes:
        components: the component families (hashable ``key -> Scenario`` values; specs,
            :class:`~jaxtma.families.Broad`, other mixtures), with the same run length and
            leaf dtypes.
        weights: one positive weight per component (normalised; ``None``: equal).
        name: the mixture's name (the CLI's ``a+b``).
    """

    components: tuple
    weights: tuple[float, ...] | None = None
    name: str = ""

    @property
    def probabilities(self) -> tuple[float, ...]:
        """The normalised weights (equal when ``weights`` is ``None``)."""
        w = self.weights or (1.0,) * len(self.components)
        total = float(sum(w))
        return tuple(float(x) / total for x in w)

    @property
    def random_acceleration(self) -> bool:
        """Whether any component may draw ``sigma_accel != 0``."""
        return any(bool(getattr(c, "random_acceleration", True)) for c in self.components)

    @property
    def max_samples(self):
        """The smallest of the components' ``max_samples`` (``None`` where none states one)."""
        limits = [getattr(c, "max_samples", None) for c in self.components]
        limits = [x for x in limits if x is not None]
        return min(limits) if limits else None

    @property
    def samples(self) -> int | None:
        """The components' common run length (``None`` where none states one)."""
        lengths = self._run_lengths()
        return lengths.pop() if len(lengths) == 1 else None

    def _run_lengths(self) -> set[int]:
        """The run lengths the components state (a spec's ``samples``, broad's ``num_samples``)."""
        found = (getattr(c, "samples", getattr(c, "num_samples", None)) for c in self.components)
        return {int(n) for n in found if n is not None}

    @property
    def description(self) -> str:
        """One line: the components and their shares."""
        parts = [
            f"{getattr(c, 'name', '') or type(c).__name__} {100 * p:.0f} %"
            for c, p in zip(self.components, self.probabilities, strict=True)
        ]
        return "mixture of " + ", ".join(parts)

    def validate(self) -> Mixture:
        """This mixture, its fields checked.

        Returns:
            ``self``.

        Raises:
            ValueError: no component, a component that is not a hashable callable, weights
                of another length or not positive finite numbers, or components with
                different run lengths.
        """
        if not isinstance(self.components, tuple) or not self.components:
            raise ValueError("components: allowed a non-empty tuple of families")
        for i, c in enumerate(self.components):
            if not callable(c):
                raise ValueError(f"components[{i}] = {c!r}: allowed a family (key -> Scenario)")
            try:
                hash(c)
            except TypeError:
                raise ValueError(f"components[{i}] is not hashable: allowed a family") from None
        if self.weights is not None:
            if not isinstance(self.weights, tuple) or len(self.weights) != len(self.components):
                raise ValueError(
                    f"weights = {self.weights!r}: allowed a tuple of {len(self.components)} "
                    "positive numbers (one per component)"
                )
            for i, w in enumerate(self.weights):
                ok = isinstance(w, (int, float)) and not isinstance(w, bool)
                if not (ok and math.isfinite(w) and w > 0):
                    raise ValueError(f"weights[{i}] = {w!r} is out of range: allowed (0, inf)")
        lengths = self._run_lengths()
        if len(lengths) > 1:
            raise ValueError(
                f"components have different run lengths {sorted(lengths)}: allowed one "
                "(resolve them with the same num_samples)"
            )
        return self

    def __call__(self, key) -> Scenario:
        """One scenario: the picked component's draw from ``key``.

        Args:
            key: PRNG key.

        Returns:
            A :class:`~jaxtma.scenario.Scenario` (the components' leaf dtypes).
        """
        drawn = [c(key) for c in self.components]
        if len(drawn) == 1:
            return drawn[0]
        u = jax.random.uniform(jax.random.fold_in(key, PICK_SALT))
        edges = jnp.asarray(_cumulative(self.probabilities)[:-1], dtype=u.dtype)
        pick = jnp.sum(u >= edges)  # the component whose share holds u

        def select(*leaves: Any):
            return jnp.stack(leaves)[pick]

        return jax.tree.map(select, *drawn)


def _cumulative(p) -> list[float]:
    out, acc = [], 0.0
    for x in p:
        acc += x
        out.append(acc)
    return out
