"""Boundary checks shared by the public functions.

Every public function of :mod:`torchrl_scvar.risk` and :mod:`torchrl_scvar.mixture` checks its input here and
raises a :class:`ValueError` that names the argument and the accepted range, so that bad input fails where it
enters instead of turning into a NaN ten steps later.

Checking tensor values needs a device synchronisation. On a GPU hot path where the inputs are known to be valid
(e.g. the outputs of :class:`~torchrl_scvar.modules.GMMHead`, valid by construction), call
``set_validate_args(False)``, as with ``torch.distributions.Distribution.set_default_validate_args``.
"""

from __future__ import annotations

import contextlib
import math
import numbers
from collections.abc import Sequence

import torch
from torch import Tensor

_VALIDATE = True

# float32 softmax outputs sum to 1 within ~1e-6; a user's hand-written weights are either right or far off.
WEIGHT_SUM_TOLERANCE = 1e-4


def set_validate_args(value: bool) -> None:
    """Turn the value checks of the public functions on (default) or off."""
    global _VALIDATE
    _VALIDATE = bool(value)


@contextlib.contextmanager
def validation(enabled: bool):
    """Within the block, the value checks are on (``True``) or off; restored after. The losses switch them off
    around their hot path, whose mixtures come from heads that are valid by construction."""
    global _VALIDATE
    previous, _VALIDATE = _VALIDATE, bool(enabled)
    try:
        yield
    finally:
        _VALIDATE = previous


def validate_args_enabled() -> bool:
    """Whether the value checks of the public functions are on."""
    return _VALIDATE


def check_probability(value: float | Tensor, name: str, *, low_open: bool = True, high_open: bool = False) -> None:
    """Raise unless ``value`` (a number or a tensor) lies in (0, 1], or the interval the flags give."""
    low, high = ("(" if low_open else "["), (")" if high_open else "]")
    interval = f"{low}0, 1{high}"
    if isinstance(value, Tensor):
        if not _VALIDATE:
            return
        bad = torch.isnan(value) | (value <= 0 if low_open else value < 0) | (value >= 1 if high_open else value > 1)
        if bool(bad.any()):
            raise ValueError(
                f"{name} must lie in {interval}; got values from {value.min().item()} to {value.max().item()}."
            )
        return
    if not isinstance(value, numbers.Real) or value != value:
        raise ValueError(f"{name} must be a number in {interval}; got {value!r}.")
    if (value <= 0 if low_open else value < 0) or (value >= 1 if high_open else value > 1):
        raise ValueError(f"{name} must lie in {interval}; got {value}.")


def check_nonnegative_number(value, name: str) -> float:
    """``value`` as a float (numpy scalars and 0-d tensors' ``.item()`` included), or a ``ValueError`` naming
    ``name`` unless it is a real number >= 0."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not value >= 0:
        raise ValueError(f"{name} must be a number >= 0; got {value!r}.")
    return float(value)


def check_mixture(loc: Tensor, scale: Tensor, weight: Tensor | None = None, *, prefix: str = "") -> None:
    """Raise unless (loc, scale, weight) describe a batch of mixtures: same shape ``[*batch, K]``, K >= 1,
    finite locations, finite non-negative scales and non-negative weights summing to 1."""
    names = [f"{prefix}loc", f"{prefix}scale"] + ([f"{prefix}weight"] if weight is not None else [])
    tensors = [loc, scale] + ([weight] if weight is not None else [])
    for name, tensor in zip(names, tensors, strict=True):
        if not isinstance(tensor, Tensor):
            raise ValueError(f"{name} must be a torch.Tensor of shape [*batch, K]; got {type(tensor).__name__}.")
        if not tensor.is_floating_point():
            raise ValueError(f"{name} must be a floating-point tensor; got dtype {tensor.dtype}.")
    shapes = {name: tuple(tensor.shape) for name, tensor in zip(names, tensors, strict=True)}
    if len(set(shapes.values())) != 1:
        raise ValueError(f"{', '.join(names)} must have the same shape [*batch, K]; got {shapes}.")
    if loc.ndim == 0 or loc.shape[-1] < 1:
        raise ValueError(
            f"{names[0]} must have a component axis (the last) of size K >= 1; got shape {shapes[names[0]]}."
        )
    if not _VALIDATE:
        return
    loc_low, loc_high = torch.aminmax(loc)
    scale_low, scale_high = torch.aminmax(scale)
    # NaN propagates through min/max and fails every comparison below.
    if not bool(torch.isfinite(loc_low) & torch.isfinite(loc_high)):
        raise ValueError(f"{names[0]} must be finite; got NaN or infinite entries.")
    if not bool((scale_low >= 0) & (scale_high < math.inf)):
        raise ValueError(
            f"{names[1]} must be finite and >= 0; got values from {scale_low.item()} to {scale_high.item()}."
        )
    if weight is not None:
        weight_low, weight_high = torch.aminmax(weight)
        if not bool((weight_low >= 0) & (weight_high < math.inf)):
            raise ValueError(
                f"{names[2]} must be finite and >= 0; got values from {weight_low.item()} to {weight_high.item()}."
            )
        deviation = (weight.sum(-1) - 1).abs()
        if bool((deviation > WEIGHT_SUM_TOLERANCE).any()):
            worst = weight.sum(-1).flatten()[deviation.flatten().argmax()].item()
            raise ValueError(
                f"{names[2]} must sum to 1 over its last axis (tolerance {WEIGHT_SUM_TOLERANCE}); "
                f"found a sum of {worst}."
            )


def check_positive_int(value: int, name: str, *, minimum: int = 1) -> None:
    """Raise unless ``value`` is an integer >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}; got {value!r}.")


def check_choice(value: str, name: str, choices: tuple[str, ...]) -> None:
    """Raise unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}; got {value!r}.")


class Number:
    """Accepted numbers: ``low`` to ``high``, each bound exclusive with ``open_low`` / ``open_high``, optionally
    integers only, optionally None (the preset's value), optionally one of ``names`` (e.g. ``"auto"``)."""

    def __init__(
        self, low=None, high=None, *, integer=False, open_low=False, open_high=False, allow_none=False, names=()
    ):
        self.low, self.high, self.integer = low, high, integer
        self.open_low, self.open_high, self.allow_none = open_low, open_high, allow_none
        self.names = tuple(names)

    def problem(self, key: str, value) -> str | None:
        """What is wrong with ``key=value``, or None."""
        if (value is None and self.allow_none) or (isinstance(value, str) and value in self.names):
            return None
        kind = numbers.Integral if self.integer else numbers.Real
        if isinstance(value, bool) or not isinstance(value, kind) or value != value:
            alternatives = "".join(f" or {name!r}" for name in self.names)
            return f"{key}={value!r} must be {'an integer' if self.integer else 'a number'}{alternatives}"
        if self.low is not None and (value <= self.low if self.open_low else value < self.low):
            return f"{key}={value!r} must be {'>' if self.open_low else '>='} {self.low}"
        if self.high is not None and (value >= self.high if self.open_high else value > self.high):
            return f"{key}={value!r} must be {'<' if self.open_high else '<='} {self.high}"
        return None


class Choice:
    """Accepted names: one of ``values``, optionally None (the preset's value)."""

    def __init__(self, values, *, allow_none=False):
        self.values, self.allow_none = tuple(values), allow_none

    def problem(self, key: str, value) -> str | None:
        if value is None and self.allow_none:
            return None
        if value not in self.values:
            return f"{key}={value!r} is not one of {sorted(self.values)}"
        return None


class Switch:
    """Accepted switches: true or false, optionally None (the preset's value)."""

    def __init__(self, *, allow_none=False):
        self.allow_none = allow_none

    def problem(self, key: str, value) -> str | None:
        if isinstance(value, bool) or (value is None and self.allow_none):
            return None
        accepted = "true, false or null (the preset's)" if self.allow_none else "true or false"
        return f"{key}={value!r} must be {accepted}"


class Interval:
    """Accepted ranges: ``[low, high]`` with low < high, or None (where the task gives the range)."""

    def problem(self, key: str, value) -> str | None:
        if value is None:
            return None
        ends = list(value) if isinstance(value, Sequence) and not isinstance(value, str) else []
        if len(ends) != 2 or any(Number().problem(key, end) for end in ends) or ends[0] >= ends[1]:
            return f"{key}={value!r} must be [low, high] with low < high, or null"
        return None


def check_accepted(rule: Number | Choice | Switch | Interval, name: str, value) -> None:
    """Raise a ``ValueError`` naming ``name`` and the accepted values unless ``rule`` accepts ``value``."""
    if problem := rule.problem(name, value):
        raise ValueError(f"{problem}.")


def check_batch_entry(value: Tensor, name: str, batch_shape: torch.Size) -> Tensor:
    """Return a per-sample entry (``[*batch]`` or ``[*batch, 1]``) as ``[*batch, 1]``, or raise."""
    if not isinstance(value, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor of shape {list(batch_shape)} or {list(batch_shape) + [1]}.")
    if value.shape == batch_shape:
        return value.unsqueeze(-1)
    if value.shape == (*batch_shape, 1):
        return value
    raise ValueError(
        f"{name} must have shape {list(batch_shape)} or {list(batch_shape) + [1]} (the mixture's batch shape); "
        f"got {list(value.shape)}."
    )
