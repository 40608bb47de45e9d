"""Mutations of valid logs, shared by the fuzz test and ``bench/fuzz.py``."""

from __future__ import annotations

import random


def mutate(data: bytes, rng: random.Random) -> bytes:
    """One random damage: bit flips, a truncation, a spliced range, or a zeroed range."""
    buf = bytearray(data)
    kind = rng.randrange(4)
    if kind == 0:
        for _ in range(rng.randint(1, 8)):
            i = rng.randrange(len(buf))
            buf[i] ^= 1 << rng.randrange(8)
    elif kind == 1:
        del buf[rng.randrange(8, len(buf)) :]
    elif kind == 2:
        a, b = sorted(rng.sample(range(len(buf)), 2))
        piece = bytes(buf[a:b][:4096])
        at = rng.randrange(len(buf))
        buf[at:at] = piece
    else:
        a = rng.randrange(len(buf))
        n = rng.randint(1, 256)
        buf[a : a + n] = bytes(min(n, len(buf) - a))
    return bytes(buf)
