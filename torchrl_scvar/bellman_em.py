"""Bellman-EM targets of the GMM safety critic (paper Section 3.2, Alg. 2 steps 1-3; docs/paper_errata.md §5)."""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch import Tensor

from torchrl_scvar._validation import (
    check_batch_entry,
    check_choice,
    check_mixture,
    check_positive_int,
    check_probability,
)
from torchrl_scvar.mixture.density import DEFAULT_MIN_SCALE
from torchrl_scvar.mixture.em import em_step_for_compile, em_step_unchecked
from torchrl_scvar.mixture.sampling import (
    SAMPLING_METHODS,
    block_noise,
    component_counts,
    sample_blocks,
    sample_blocks_for_compile,
    sample_unchecked,
)

__all__ = ["BellmanEMEstimator", "bellman_em_target", "blend_sizes", "compiled_em_problem"]


def blend_sizes(num_samples: int, blend: float) -> tuple[int, int]:
    """``(M1, M2)``: how many of the M samples come from the current mixture and how many are Bellman samples,
    ``M1 = round((1 - beta) M)`` and ``M2 = M - M1`` (docs/paper_errata.md §5)."""
    check_positive_int(num_samples, "num_samples")
    check_probability(blend, "blend", low_open=False)
    num_current = round((1 - blend) * num_samples)
    return num_current, num_samples - num_current


@torch.no_grad()
def bellman_em_target(
    loc: Tensor,
    scale: Tensor,
    weight: Tensor,
    next_loc: Tensor,
    next_scale: Tensor,
    next_weight: Tensor,
    cost: Tensor,
    terminated: Tensor,
    gamma: float = 0.99,
    blend: float = 0.6,
    num_samples: int = 500,
    em_iters: int = 1,
    generator: torch.Generator | None = None,
    method: str = "allocate",
    min_scale: float = DEFAULT_MIN_SCALE,
    compiled_em: bool = False,
) -> tuple[Tensor, Tensor, Tensor]:
    """EM-refined target mixture at (s, a) of Alg. 2 steps 1-3. No gradient flows through it.

    1. ``M1`` samples of the current mixture at (s, a) and ``M2`` samples ``x'`` of the target mixture at
       (s', a'), by the sampling operator (:func:`~torchrl_scvar.mixture.sample_mixture`).
    2. Bellman samples ``c + gamma * x'`` (just ``c`` at a terminal transition; a time-limit truncation is not
       terminal), blended with the current samples at ``M1 : M2 = (1 - beta) : beta``.
    3. ``em_iters`` EM iterations on the blended set, started from the current mixture, so each component keeps
       its identity and the critic's regression compares like with like.

    Args:
        loc, scale, weight: current mixture at (s, a), ``[*batch, K]``.
        next_loc, next_scale, next_weight: target mixture at (s', a'), ``[*batch, K']``.
        cost: per-step cost, ``[*batch]`` or ``[*batch, 1]``.
        terminated: terminal flag, same shape as ``cost``.
        gamma: discount in [0, 1]; blend: beta in [0, 1]; num_samples: M; em_iters: >= 1 (Table 1 and App. D.3
            defaults: 0.99, 0.6, 500, 1).
        generator: optional random generator.
        method: sampling method, see :func:`~torchrl_scvar.mixture.sample_mixture`.
        min_scale: scale floor of EM.
        compiled_em: run Bellman-EM through ``torch.compile``, all but the random draws: the same draws and the
            same targets up to float rounding, about 3x faster on CPU (B = 256, M = 500, K = 4: docs/benchmarks.md);
            the first call of each input shape compiles. Where torch cannot compile it (no C++ compiler, an
            unsupported CPU), the first failure warns once and every later call runs the same code eagerly.

    Returns:
        ``(loc, scale, weight)`` of the target mixtures, ``[*batch, K]`` each.
    """
    check_mixture(loc, scale, weight)
    check_mixture(next_loc, next_scale, next_weight, prefix="next_")
    batch_shape = loc.shape[:-1]
    if next_loc.shape[:-1] != batch_shape:
        raise ValueError(f"next_loc must share the batch shape {list(batch_shape)} of loc; got {list(next_loc.shape)}.")
    cost = check_batch_entry(cost, "cost", batch_shape).to(loc.dtype)
    terminated = check_batch_entry(terminated, "terminated", batch_shape).bool()
    check_probability(gamma, "gamma", low_open=False)
    check_positive_int(em_iters, "em_iters")
    check_choice(method, "method", SAMPLING_METHODS)
    num_current, num_bellman = blend_sizes(num_samples, blend)

    if not min_scale > 0:
        raise ValueError(f"min_scale must be > 0; got {min_scale}.")

    live = (~terminated).to(loc.dtype)
    if method == "iid":
        current = sample_unchecked(loc, scale, weight, num_current, generator, method)
        bootstrap = sample_unchecked(next_loc, next_scale, next_weight, num_bellman, generator, method)
        samples = torch.cat([current, torch.addcmul(cost, bootstrap, live, value=gamma)], dim=-1)
        if compiled_em:
            return _run_compiled(_fit_for_compile, samples, loc, scale, weight, em_iters, min_scale)
        return _fit(samples, loc, scale, weight, em_iters, min_scale)
    blocks = (loc, scale, weight, next_loc, next_scale, next_weight, cost, live, gamma, num_current, num_bellman)
    if not compiled_em:
        samples = sample_blocks(*_bellman_blocks(*blocks), num_samples, generator, stratified=method == "stratified")
        return _fit(samples, loc, scale, weight, em_iters, min_scale)
    # Only the draws stay eager (inductor's random generator is slower on this CPU and draws other numbers); the
    # blocks, the slots and the EM iterations fuse into a few loops over the rows.
    stratified_counts = _bellman_blocks(*blocks)[2] if method == "stratified" else None
    noise = block_noise(batch_shape, num_samples, generator, loc.dtype, loc.device, stratified_counts)
    return _run_compiled(_bellman_fit_for_compile, *blocks, noise, em_iters, min_scale)


def _bellman_blocks(loc, scale, weight, next_loc, next_scale, next_weight, cost, live, gamma, num_current, num_bellman):
    """``(loc, scale, counts)`` ``[*batch, 2K]`` of the blocks that the sampling operator draws from: the current
    mixture and the Bellman-mapped target mixture ``N(c + gamma mu', (gamma sigma')^2)`` (a point mass at c when
    terminal), with ``M1`` and ``M2`` samples shared over their components (Eq. 11)."""
    return (
        torch.cat([loc, torch.addcmul(cost, next_loc, live, value=gamma)], dim=-1),
        torch.cat([scale, next_scale * (gamma * live)], dim=-1),
        torch.cat([component_counts(weight, num_current), component_counts(next_weight, num_bellman)], dim=-1),
    )


def _fit(samples, loc, scale, weight, em_iters, min_scale):
    for _ in range(em_iters):
        loc, scale, weight = em_step_unchecked(samples, loc, scale, weight, None, min_scale)
    return loc, scale, weight


def _fit_for_compile(samples, loc, scale, weight, em_iters, min_scale):
    for _ in range(em_iters):
        loc, scale, weight = em_step_for_compile(samples, loc, scale, weight, min_scale)
    return loc, scale, weight


def _bellman_fit_for_compile(*blocks_noise_iters_floor):
    """Bellman-EM for ``torch.compile``: the arguments of :func:`_bellman_blocks`, then the slots' standard-normal
    ``noise`` ``[*batch, M]`` (:func:`block_noise`), ``em_iters`` and ``min_scale``."""
    *blocks, noise, em_iters, min_scale = blocks_noise_iters_floor
    samples = sample_blocks_for_compile(*_bellman_blocks(*blocks), noise)
    return _fit_for_compile(samples, *blocks[:3], em_iters, min_scale)


_COMPILED = {}
_COMPILE_FAILURE: list[str] = []


def _run_compiled(function, *args):
    """``function(*args)`` compiled (:func:`_compiled`), or eagerly once compiling has failed in this process (a
    warning says why, once): the same code, so the same targets up to float rounding."""
    if torch.compiler.is_compiling():
        # Inside a compiled update the function is traced into its graph. Looking up the cache of compiled functions
        # there would make the update's guards depend on it: the update recompiled whenever an eager call filled it.
        return function(*args)
    if not _COMPILE_FAILURE:
        try:
            return _compiled(function)(*args)
        except Exception as error:  # inductor's failures (C++ compiler, codegen) have no common public type
            _COMPILE_FAILURE.append(str(error).strip().splitlines()[0])
            warnings.warn(
                f"compiled Bellman-EM is not available here ({_COMPILE_FAILURE[0]}); it runs eagerly from now on "
                "(the same targets, ~3x slower on CPU). Pass compiled_em=False to silence this.",
                RuntimeWarning,
                stacklevel=3,
            )
    return function(*args)


@functools.cache
def compiled_em_problem(device_type: str = "cpu") -> str | None:
    """Why ``compiled_em`` cannot work on ``device_type`` here (on CPU, torch.compile needs a C++ compiler), or
    None. Where it is None the GMM critics compile Bellman-EM by default."""
    if device_type != "cpu":
        return None
    from torch._inductor.cpp_builder import get_cpp_compiler

    try:
        get_cpp_compiler()
    except Exception as error:  # inductor raises its own exception types, which vary between torch versions
        return f"torch.compile needs a C++ compiler for CPU kernels ({error})"
    return None


def _compiled(function):
    """``function`` through ``torch.compile``, made at its first call (importing the compiler costs ~2 s). On CPU
    inductor fuses the dozen elementwise passes of the sampling operator and the EM step into one loop over the
    rows, which cuts Bellman-EM's time to about a third (docs/benchmarks.md). Static shapes: each input shape gets
    kernels of its own (shape-generic ones, which torch makes after a second shape by default, were slower)."""
    if function not in _COMPILED:
        _COMPILED[function] = torch.compile(function, dynamic=False)
    return _COMPILED[function]


class BellmanEMEstimator(TensorDictModuleBase):
    """Reads the current and the target mixture, the cost and the terminal flag from a TensorDict and writes the
    Bellman-EM target mixture (:func:`bellman_em_target`).

    Keys (renamable with :meth:`set_keys`):
        ``loc``, ``scale``, ``weight``: current mixture at (s, a); the target mixture at (s', a') is read from the
        same names under ``"next"``; ``cost`` and ``terminated`` are read under ``"next"`` as TorchRL collectors
        write them; the target is written to ``target_loc``, ``target_scale``, ``target_weight``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_scvar.bellman_em import BellmanEMEstimator
        >>> estimator = BellmanEMEstimator(gamma=0.99, blend=0.6, num_samples=500)
        >>> _ = estimator.set_keys(loc="cost_loc", scale="cost_scale", weight="cost_weight")
        >>> mixture = {"cost_loc": torch.tensor([[0.0, 5.0]]), "cost_scale": torch.ones(1, 2),
        ...            "cost_weight": torch.tensor([[0.9, 0.1]])}
        >>> step = {"cost": torch.ones(1, 1), "terminated": torch.zeros(1, 1, dtype=torch.bool)}
        >>> td = estimator(TensorDict({**mixture, "next": {**mixture, **step}}, [1]))
        >>> td["target_loc"].shape, round(td["target_weight"].sum().item(), 5)  # a mixture of K = 2 per pair
        (torch.Size([1, 2]), 1.0)
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys of :class:`BellmanEMEstimator`.

        Attributes:
            loc, scale, weight: mixture parameters; the current ones at the root, the target ones under "next".
            cost: per-step cost, read under "next". Defaults to ``"cost"``.
            terminated: terminal flag, read under "next". Defaults to ``"terminated"``.
            target_loc, target_scale, target_weight: where the target mixture is written.
        """

        loc: NestedKey = "loc"
        scale: NestedKey = "scale"
        weight: NestedKey = "weight"
        cost: NestedKey = "cost"
        terminated: NestedKey = "terminated"
        target_loc: NestedKey = "target_loc"
        target_scale: NestedKey = "target_scale"
        target_weight: NestedKey = "target_weight"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        *,
        gamma: float = 0.99,
        blend: float = 0.6,
        num_samples: int = 500,
        em_iters: int = 1,
        method: str = "allocate",
        min_scale: float = DEFAULT_MIN_SCALE,
        compiled_em: bool = False,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        check_probability(gamma, "gamma", low_open=False)
        blend_sizes(num_samples, blend)
        check_positive_int(em_iters, "em_iters")
        check_choice(method, "method", SAMPLING_METHODS)
        if not min_scale > 0:
            raise ValueError(f"min_scale must be > 0; got {min_scale}.")
        self.gamma, self.blend, self.num_samples = gamma, blend, num_samples
        self.em_iters, self.method, self.min_scale = em_iters, method, min_scale
        self.compiled_em = compiled_em
        self.tensor_keys = self._AcceptedKeys()
        self.generator = generator

    def set_keys(self, **kwargs: NestedKey) -> BellmanEMEstimator:
        """Rename the keys read and written, e.g. ``set_keys(cost="cost_sum")``."""
        for name, key in kwargs.items():
            if name not in self._AcceptedKeys.__dataclass_fields__:
                raise ValueError(
                    f"{name!r} is not a key of BellmanEMEstimator; accepted: "
                    f"{sorted(self._AcceptedKeys.__dataclass_fields__)}."
                )
            if not isinstance(key, (str, tuple)):
                raise ValueError(f"key {name!r} must be a str or a tuple of str; got {type(key).__name__}.")
            setattr(self.tensor_keys, name, unravel_key(key))
        return self

    @staticmethod
    def _next(key: NestedKey) -> NestedKey:
        return unravel_key(("next", key))

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        mixture = [keys.loc, keys.scale, keys.weight]
        return [*mixture, *map(self._next, mixture), self._next(keys.cost), self._next(keys.terminated)]

    @property
    def out_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        return [keys.target_loc, keys.target_scale, keys.target_weight]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        missing = [key for key in self.in_keys if key not in tensordict.keys(include_nested=True)]
        if missing:
            raise KeyError(f"BellmanEMEstimator needs the keys {missing}, missing from the input tensordict.")
        mixture = [tensordict.get(key) for key in (keys.loc, keys.scale, keys.weight)]
        next_mixture = [tensordict.get(self._next(key)) for key in (keys.loc, keys.scale, keys.weight)]
        target = bellman_em_target(
            *mixture,
            *next_mixture,
            cost=tensordict.get(self._next(keys.cost)),
            terminated=tensordict.get(self._next(keys.terminated)),
            gamma=self.gamma,
            blend=self.blend,
            num_samples=self.num_samples,
            em_iters=self.em_iters,
            generator=self.generator,
            method=self.method,
            min_scale=self.min_scale,
            compiled_em=self.compiled_em,
        )
        for key, value in zip(self.out_keys, target, strict=True):
            tensordict.set(key, value)
        return tensordict
