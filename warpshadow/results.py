"""ShadowResult, the one result type of every method, and helpers to compare results."""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["ShadowResult", "compare", "pack_bits", "unpack_bits"]


@dataclasses.dataclass
class ShadowResult:
    """What a shadow method returns.

    Attributes:
        method: the method that produced it (``"raycast"``, ``"afsm"``, ...).
        visibility: ``(N,)`` float32 fraction of light samples visible from each receiver (0 or 1
            for a hard shadow of an opaque scene; the mean transmittance where casters are
            semi-transparent).
        blocked_bits: ``(N, ceil(M / 32))`` uint32, bit ``j % 32`` of word ``j // 32`` set when the
            segment to sample ``j`` meets a caster (opaque or not); ``None`` for hard shadows.
        num_samples: light samples per receiver, ``M``.
        timings: seconds per stage; ``"compile"`` (kernel build or cache load) is kept apart.
        counters: event counts named ``"category/what"``.
        config: the method's frozen config, if it has one.
        choice: for ``method="auto"``, the method it ran, why, and the modelled costs.
    """

    method: str
    visibility: np.ndarray
    blocked_bits: np.ndarray | None
    num_samples: int
    timings: dict[str, float] = dataclasses.field(default_factory=dict)
    counters: dict[str, int] = dataclasses.field(default_factory=dict)
    config: object = None
    choice: dict | None = None

    def blocked(self) -> np.ndarray:
        """``(N, M)`` bool per-sample blocked flags (hard shadows: ``visibility < 1``)."""
        if self.blocked_bits is None:
            return (self.visibility < 1.0)[:, None]
        return unpack_bits(self.blocked_bits, self.num_samples)


def pack_bits(blocked: np.ndarray) -> np.ndarray:
    """``(N, M)`` bool to ``(N, ceil(M / 32))`` uint32 in the ShadowResult layout."""
    blocked = np.asarray(blocked, dtype=bool)
    n, m = blocked.shape
    words = (m + 31) // 32
    padded = np.zeros((n, words * 32), dtype=np.uint64)
    padded[:, :m] = blocked
    weights = np.uint64(1) << np.arange(32, dtype=np.uint64)
    return (padded.reshape(n, words, 32) * weights).sum(axis=2).astype(np.uint32)


def unpack_bits(bits: np.ndarray, m: int) -> np.ndarray:
    """Inverse of :func:`pack_bits`: ``(N, words)`` uint32 to ``(N, m)`` bool."""
    bits = np.asarray(bits, dtype=np.uint32)
    shifts = np.arange(32, dtype=np.uint32)
    flags = (bits[:, :, None] >> shifts) & np.uint32(1)
    return flags.reshape(len(bits), -1)[:, :m].astype(bool)


def compare(result: ShadowResult, reference: ShadowResult) -> dict[str, float]:
    """Error of ``result`` against ``reference`` on the same receivers and samples.

    Returns:
        ``mismatched receivers`` (any bit or hard value differs), ``mismatched samples`` (bits that
        differ), ``mae`` and ``max abs`` of visibility, and ``receivers``.
    """
    if result.visibility.shape != reference.visibility.shape:
        raise ValueError(
            f"results cover different receivers: {result.visibility.shape} vs {reference.visibility.shape}"
        )
    diff = np.abs(result.visibility.astype(np.float64) - reference.visibility)
    a, b = result.blocked(), reference.blocked()
    if a.shape != b.shape:
        raise ValueError(f"results use different sample counts: {a.shape[1]} vs {b.shape[1]}")
    sample_diff = a != b
    return {
        "receivers": len(diff),
        "mismatched receivers": int(np.count_nonzero(sample_diff.any(axis=1) | (diff > 0))),
        "mismatched samples": int(np.count_nonzero(sample_diff)),
        "mae": float(diff.mean()) if len(diff) else 0.0,
        "max abs": float(diff.max()) if len(diff) else 0.0,
    }
