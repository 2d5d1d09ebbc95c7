"""Derived seeds: every random stream primeify draws is named, and its seed is a function of named parts.

A seed built by arithmetic on integers (``seed * 1009 + stage * 101 + epoch``) collides as soon as one part
outgrows its stride. `derive_seed` hashes the stream's name together with each part's name and value
(numpy's SeedSequence), so distinct (name, parts) give unrelated seeds, and adding a part to one stream
never changes another's.
"""

from __future__ import annotations

import zlib

import numpy as np

__all__ = ["derive_seed"]


def derive_seed(stream: str, **parts: int) -> int:
    """A 63-bit seed for the random stream ``stream`` from non-negative integer ``parts``.

    The same arguments give the same seed in every process, on every platform and Python version (names are
    hashed with CRC-32, not Python's per-process salted ``hash``), so processes of one run and a resumed run
    draw alike. The seed is below 2**63, so ``torch.Generator().manual_seed`` takes it, and it may itself be a
    part of another derived seed (e.g. a per-sample seed, then one per head from it).

    Args:
        stream: what the seed is for, e.g. ``"data-order"`` or ``"surrogate-dropout"``; another stream's
            name gives unrelated seeds for the same parts.
        **parts: the integers the draw depends on, by name (``seed=0, stage=1, epoch=3``); their order does not
            matter, but each value is bound to its name (``stage=1, epoch=0`` and ``stage=0, epoch=1`` differ).

    Raises:
        ValueError: a part is negative or not an integer.
    """
    bad = {name: value for name, value in parts.items() if not isinstance(value, int) or isinstance(value, bool) or value < 0}
    if bad:
        raise ValueError(f"seed parts must be non-negative integers, got {bad}")
    entropy = [zlib.crc32(stream.encode())]
    for name in sorted(parts):
        entropy += [zlib.crc32(name.encode()), parts[name]]
    return int(np.random.SeedSequence(entropy).generate_state(1, np.uint64)[0] >> np.uint64(1))
