"""Learning-rate schedules: textbook warmup + cosine, and the study's chained variant.

Three kinds, named in the study configurations (``manifests/study/<algorithm>.json``):

- ``constant``: the base rate throughout.
- ``warmup-cosine`` (our default where the study used a schedule): multiplier ``(t+1)/W`` for
  the first ``W`` optimizer steps, then ``½·(1 + cos(π·(t−W)/(N−W)))`` down to 0 at step ``N``.
- ``study-chained``: what the study's code really ran, reproduced by building the same torch
  objects: ``ChainedScheduler([LambdaLR(min((t+1)/W, 1)), CosineAnnealingLR(T_max=max(N−W, 1))])``
  with ``W`` clamped to ``N−1``. ``LambdaLR`` is not chainable (it resets the rate every step)
  so the cosine factor only ever applies one step's ratio: the rate stays near the base until
  about ``N−W``, drops to 0, overshoots and returns (``study_settings.md`` §1).

``t`` counts optimizer steps from 0; ``N`` is the schedule's total steps. The d3rlpy factories
register themselves with d3rlpy's LR-scheduler registry on import so saved configs round-trip.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal

__all__ = ["ScheduleKind", "SCHEDULE_KINDS", "warmup_cosine_multiplier", "make_scheduler",
           "multipliers", "check_schedule", "d3rlpy_scheduler_factory", "register_d3rlpy_factories"]

ScheduleKind = Literal["constant", "warmup-cosine", "study-chained"]
SCHEDULE_KINDS: tuple[str, ...] = ("constant", "warmup-cosine", "study-chained")


def check_schedule(kind: str, total_steps: int, warmup_steps: int) -> tuple[int, int]:
    """Validate a schedule; return ``(total_steps, warmup clamped to total_steps − 1)``.

    Raises:
        InvalidOption: an unknown kind.
        ValueError: ``total_steps`` < 1 or ``warmup_steps`` < 0.
    """
    from ..errors import InvalidOption

    if kind not in SCHEDULE_KINDS:
        raise InvalidOption("schedule", kind, list(SCHEDULE_KINDS))
    if total_steps < 1:
        raise ValueError(f"a schedule needs total_steps >= 1, got {total_steps}")
    if warmup_steps < 0:
        raise ValueError(f"warmup_steps must be >= 0, got {warmup_steps}")
    return int(total_steps), int(min(warmup_steps, max(total_steps - 1, 0)))


def warmup_cosine_multiplier(t: int, total_steps: int, warmup_steps: int) -> float:
    """The textbook warmup + cosine multiplier at optimizer step ``t`` (0-based).

    Linear warmup ``(t+1)/W`` over ``W`` steps, then cosine from 1 to 0 over the remaining
    ``N − W`` steps; 0 from step ``N`` on. ``W`` = 0 is cosine alone.
    """
    n, w = check_schedule("warmup-cosine", total_steps, warmup_steps)
    if t < w:
        return (t + 1) / w
    span = max(n - w, 1)
    return 0.5 * (1.0 + math.cos(math.pi * min(t - w, span) / span))


def make_scheduler(optimizer: Any, kind: str, total_steps: int, warmup_steps: int = 0) -> Any:
    """A torch LR scheduler of ``kind`` on ``optimizer`` (call ``.step()`` after each step).

    Returns:
        A ``torch.optim.lr_scheduler.LRScheduler``; ``constant`` gives a ``LambdaLR`` of 1.

    Raises:
        InvalidOption, ValueError: as :func:`check_schedule`.
    """
    from torch.optim.lr_scheduler import ChainedScheduler, CosineAnnealingLR, LambdaLR

    n, w = check_schedule(kind, total_steps, warmup_steps)
    if kind == "constant":
        return LambdaLR(optimizer, lambda t: 1.0)
    if kind == "warmup-cosine":
        return LambdaLR(optimizer, lambda t: warmup_cosine_multiplier(t, n, w))
    warm = max(w, 1)
    return ChainedScheduler([LambdaLR(optimizer, lambda t: min((t + 1) / warm, 1.0)),
                             CosineAnnealingLR(optimizer, T_max=max(n - w, 1), eta_min=0.0)],
                            optimizer=optimizer)


def multipliers(kind: str, total_steps: int, warmup_steps: int = 0) -> list[float]:
    """The rate multiplier used at each of ``total_steps`` optimizer steps (runs torch's code).

    Builds a one-parameter SGD optimizer with base rate 1, steps the real scheduler and records
    the rate before each step: what the schedule did, not a formula of it.
    """
    import warnings

    import torch

    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.SGD([p], lr=1.0)
    sched = make_scheduler(opt, kind, total_steps, warmup_steps)
    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch warns when step order is unusual; it is not
        for _ in range(total_steps):
            out.append(float(opt.param_groups[0]["lr"]))
            opt.step()
            sched.step()
    return out


_FACTORIES: dict[str, Any] = {}


def d3rlpy_scheduler_factory(kind: str, total_steps: int, warmup_steps: int = 0) -> Any:
    """A d3rlpy ``LRSchedulerFactory`` for ``kind`` (None for ``constant``).

    The factory classes are registered with d3rlpy on first use, so a d3rlpy config holding
    one serializes and deserializes (``d3rlpy.load_learnable``).
    """
    n, w = check_schedule(kind, total_steps, warmup_steps)
    if kind == "constant":
        return None
    register_d3rlpy_factories()
    return _FACTORIES[kind](total_steps=n, warmup_steps=w)


def register_d3rlpy_factories() -> None:
    """Register our schedule factories with d3rlpy (idempotent).

    Must run before d3rlpy deserializes a config that names one (loading an artifact in a fresh
    process): the d3rlpy backend calls it before every rebuild.
    """
    if not _FACTORIES:
        _register()


def _register() -> None:
    from d3rlpy.optimizers.lr_schedulers import LRSchedulerFactory, register_lr_scheduler_factory

    def factory_class(kind: str, type_name: str) -> type:
        @dataclasses.dataclass()
        class Factory(LRSchedulerFactory):
            total_steps: int = 1
            warmup_steps: int = 0

            def create(self, optim: Any) -> Any:
                return make_scheduler(optim, kind, self.total_steps, self.warmup_steps)

            @staticmethod
            def get_type() -> str:
                return type_name

        Factory.__name__ = Factory.__qualname__ = type_name
        Factory.__doc__ = f"d3rlpy factory of the ``{kind}`` schedule (see module docstring)."
        return Factory

    for kind, type_name in (("warmup-cosine", "jz_warmup_cosine"),
                            ("study-chained", "jz_study_chained")):
        cls = factory_class(kind, type_name)
        register_lr_scheduler_factory(cls)
        _FACTORIES[kind] = cls
