"""General checks of user input, raised before anything is traced (the package's ground floor).

Every module that validates a count, a dtype or a static option uses these, so that the messages
read alike: the name of the field, the value (shortened) and what is allowed. :class:`Option`
and :class:`Options` describe static configuration (the fields of a filter value: detector
form, window, ...) the way :class:`jaxtma.params.Field` describes a tunable parameter; the
filters validate their fields with them and the CLI generates its configuration flags from them.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

__all__ = ["short", "check_int", "float_dtype", "Option", "Options"]


def short(value, limit: int = 40) -> str:
    """``repr`` capped at ``limit`` characters (a 400-digit integer stays readable).

    Args:
        value: anything.
        limit: the most characters kept (then ``...(N chars)``).

    Returns:
        The shortened ``repr``.
    """
    text = repr(value)
    return text if len(text) <= limit else f"{text[: limit - 12]}...({len(text)} chars)"


def check_int(name: str, value, low: int, high: int | None = None) -> int:
    """``value`` as an int if it is an integer (not a bool) in ``[low, high]``; else raise.

    Args:
        name: the field, for the message.
        value: the value given.
        low: the smallest allowed.
        high: the largest allowed (``None``: no upper bound).

    Returns:
        ``int(value)``.

    Raises:
        ValueError: naming ``name``, the value and the allowed range.
    """
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if not ok or value < low or (high is not None and value > high):
        allowed = f"integer >= {low}" if high is None else f"integer [{low}, {high}]"
        raise ValueError(f"{name} = {short(value)} is out of range: allowed {allowed}")
    return int(value)


def float_dtype(dtype=None):
    """``dtype`` as a floating numpy dtype (default: the JAX default float).

    Args:
        dtype: a dtype-like, or ``None``.

    Returns:
        ``numpy.dtype`` (float32 or float64).

    Raises:
        ValueError: for a non-floating dtype (an integer dtype would truncate every value).
    """
    try:
        dt = jnp.dtype(jnp.result_type(float) if dtype is None else dtype)
    except TypeError:
        raise ValueError(f"dtype = {short(dtype)}: allowed float32, float64") from None
    if dt not in (jnp.dtype(jnp.float32), jnp.dtype(jnp.float64)):
        raise ValueError(f"dtype = {dt.name!r}: allowed float32, float64")
    return dt


class Option(NamedTuple):
    """One static configuration field of a filter value: either a choice or an integer range.

    Attributes:
        name: the field name (``--name-with-dashes`` on the command line, the key in the
            ``"config"`` section of a params JSON).
        default: the field's default.
        choices: the allowed strings, or ``None`` for an integer field.
        low, high: the allowed integer range (``high`` ``None``: unbounded) of an integer field.
        help: one line for ``--help``.
    """

    name: str
    default: Any
    choices: tuple[str, ...] | None = None
    low: int = 0
    high: int | None = None
    help: str = ""

    def check(self, value):
        """``value`` if allowed, else ``ValueError`` naming the field and what is allowed.

        Args:
            value: the field's value (a name of ``choices``, or an integer in ``[low, high]``).

        Returns:
            The value (an int for an integer option).

        Raises:
            ValueError: naming the field and what is allowed.
        """
        if self.choices is None:
            return check_int(self.name, value, self.low, self.high)
        if not isinstance(value, str) or value not in self.choices:
            raise ValueError(f"{self.name} = {short(value)}: allowed {self.choices}")
        return value


class Options(NamedTuple):
    """The static configuration fields of one filter class, in field order."""

    options: tuple[Option, ...]

    def names(self) -> tuple[str, ...]:
        """Field names, in order."""
        return tuple(o.name for o in self.options)

    def option(self, name: str) -> Option:
        """The option called ``name``; ``ValueError`` naming the allowed.

        Args:
            name: a field name.

        Returns:
            The :class:`Option`.

        Raises:
            ValueError: for an unknown name, listing the allowed ones.
        """
        for o in self.options:
            if o.name == name:
                return o
        raise ValueError(f"unknown option {short(name)}; allowed: {', '.join(self.names())}")

    def check(self, config) -> None:
        """Check every field of ``config`` (a filter value), in order; raise on the first bad.

        Args:
            config: a filter value (or any object with the options as attributes).

        Raises:
            ValueError: naming the first bad field and what is allowed.
        """
        for o in self.options:
            o.check(getattr(config, o.name))
