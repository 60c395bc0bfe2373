"""How ``method="auto"`` pilots and picks: :class:`AutoConfig` (see :mod:`warpshadow.pilot`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable


@dataclasses.dataclass(frozen=True)
class AutoConfig:
    """How ``method="auto"`` pilots and picks.

    Attributes:
        soft_candidates: exact methods tried for area lights, in tie-break order (HPC before SSV:
            its screen is cheap and its bits are the answer where it wins; SSV's trial builds an
            edge table that is lost where it loses, so it goes last, against the best of both).
        hard_candidates: exact methods tried for point, spot and directional lights.
        pilot_fraction: share of the receivers (or, for HPC, of the triangles) a pilot run takes.
        min_pilot: receivers at least in a pilot run; below ``4 * min_pilot`` receivers there is
            nothing worth piloting and raycast runs. 512: raycast's main pilot run is part of the
            answer but costs its own rate, 2-5x SSV's or HPC's where they win (1,024 of them took
            70-140 ms on the city's vertices and the soup); over 256 instead of 1,024 receivers
            its predicted over true CPU time rose by 0-25% on the dense rows.
        min_triangles: triangles at least in HPC's pilot.
        budget: pilots stop once they have cost this share of the best predicted time.
        min_seconds: later candidates are piloted only where the best predicted total is longer:
            a call of any method costs milliseconds of set-up (5-40 ms measured here), so below
            this no second pilot pays for itself within ``budget``.
        quick_seconds: for a hard light on a scene with no BVH yet, where raycast's BVH alone
            would take longer than this (estimated on a few triangles), AFSM, which builds nothing
            per scene, runs on every receiver straight away and is the answer (no other pilot:
            on every hard row of ``bench/auto.py`` a cold raycast was 2.5-10x slower than AFSM,
            almost all of it the BVH build; a BVH already on the scene, as in ``ShadowPipeline``,
            makes raycast a pure trace and it is piloted as usual).
        quick_casters: for a hard light on a scene with no BVH yet and at least this many casters,
            AFSM runs straight away without even that estimate (a structural rule, no pilot at all:
            the estimate is one raycast call on a 64th of the casters, 2-14 ms, up to a fifth of a
            hard row's whole time; on every hard row of ``bench/auto.py`` with 3,000 casters or more
            a cold raycast took 1.3-1.8x AFSM's time, and the estimate, 0.07-0.3 s there, was
            always far over ``quick_seconds``).
        setup_share: a later candidate whose per-scene set-up (bounded by the first's, or estimated
            on a few triangles) would take more than this share of the best predicted total, or
            more than what is left of ``budget``, is not piloted (if it lost, its set-up would be
            lost: the budget is the overhead allowed).
        margin: a candidate earlier in the list wins unless a later one is predicted faster by
            more than this share.
        penumbra: try the no-penumbra test (:mod:`warpshadow.penumbra`) for planar area lights.
        penumbra_min: share of the pilot receivers it must decide for it to run on all.
        repeats: timed runs of each pilot size, the fastest kept (a busy machine only adds time).
        clock: ``"cpu"`` (default): pilots are compared by this process's CPU time, which other
            processes' load does not move (on a shared machine it moved wall times 2-7x from one
            run to the next here, CPU time by about 10%); it does not see how evenly a method
            keeps its threads busy (1.1-1.9x on two cores). ``"wall"``: wall-clock seconds.
        cache: reuse a pick made for the same content in this process.
        timer: a clock to time pilots with instead (tests inject their own); predictions are then
            in its units.
    """

    soft_candidates: tuple[str, ...] = ("raycast", "hpc", "ssv")
    hard_candidates: tuple[str, ...] = ("raycast", "afsm", "hpc")
    pilot_fraction: float = 1.0 / 64.0
    min_pilot: int = 512
    min_triangles: int = 64
    budget: float = 0.1
    min_seconds: float = 0.25
    quick_seconds: float = 0.01
    quick_casters: int = 1024
    setup_share: float = 0.5
    margin: float = 0.15
    penumbra: bool = True
    penumbra_min: float = 0.5
    repeats: int = 1
    clock: str = "cpu"
    cache: bool = True
    timer: Callable[[], float] | None = dataclasses.field(default=None, compare=False)

    def __post_init__(self):
        if not 0.0 < self.pilot_fraction <= 0.5:
            raise ValueError(f"pilot_fraction must be in (0, 0.5], got {self.pilot_fraction!r}")
        for name in ("min_pilot", "min_triangles", "repeats", "quick_casters"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        for name in ("margin", "penumbra_min"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")
        for name in ("budget", "setup_share", "min_seconds", "quick_seconds"):  # inf: pilot every candidate
            if not float(getattr(self, name)) >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if self.clock not in ("cpu", "wall"):
            raise ValueError(f"clock must be 'cpu' or 'wall', got {self.clock!r}")
        if not self.soft_candidates or not self.hard_candidates:
            raise ValueError("auto needs at least one candidate method for each kind of light")

    def key(self) -> tuple:
        """The fields that change a pick (not the clock or the cache switch)."""
        return tuple((f.name, getattr(self, f.name)) for f in dataclasses.fields(self)
                     if f.name not in ("timer", "cache"))
