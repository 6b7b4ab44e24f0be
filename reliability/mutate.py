"""A mutational input generator for the fuzzers: byte-level and JSON-structure mutations of valid seed inputs.

Every fuzzed parser reads bytes or text from outside the process (a serial line, a CAN bus, a websocket,
a config or sidecar file). Random bytes alone rarely get past a parser's first check, so inputs are grown
from valid seeds: a few stacked byte edits (flips, interesting values, dictionary tokens, splices, cuts),
or, for JSON, an edit of the decoded document (a value swapped for another type, a key dropped or added,
a list shortened or lengthened, deep nesting) re-serialised. Deterministic for a given `random.Random`.
"""

from __future__ import annotations

import json
import math
import random
from collections.abc import Sequence
from typing import Any

INTERESTING_BYTES = (0x00, 0x01, 0x7F, 0x80, 0xFE, 0xFF, 0xFD, 0x55, 0x0A, 0x22, 0x5C)
INTERESTING_VALUES: tuple[Any, ...] = (
    None,
    True,
    False,
    0,
    -1,
    1,
    65535,
    65536,
    2**31,
    2**63,
    -(2**63),
    10**40,
    0.5,
    -0.0,
    1e308,
    math.inf,
    -math.inf,
    math.nan,
    "",
    "0",
    "NaN",
    "x" * 300,
    "../../etc/passwd",
    "\u0000",
    "é",
    [],
    {},
    [1, 2, 3],
    {"a": 1},
)
JSON_TOKENS: tuple[bytes, ...] = (
    b"{",
    b"}",
    b"[",
    b"]",
    b",",
    b":",
    b'"',
    b"null",
    b"true",
    b"false",
    b"NaN",
    b"Infinity",
    b"-Infinity",
    b"1e999",
    b"-0",
    b"\\u0000",
    b"\\ud800",
    b"\xc3\x28",
    b"\xff",
    b"[" * 64,
)


def _pick_range(rng: random.Random, n: int) -> tuple[int, int]:
    a = rng.randrange(n + 1)
    b = min(n, a + rng.choice((1, 1, 2, 4, 8, 16, 64, max(1, n // 2))))
    return a, b


def mutate_bytes(
    rng: random.Random, data: bytes, seeds: Sequence[bytes] = (), tokens: Sequence[bytes] = (), max_len: int = 1 << 20
) -> bytes:
    """1 to 4 stacked byte edits of `data` (splices draw from `seeds`, insertions from `tokens`)."""
    buf = bytearray(data)
    for _ in range(rng.choice((1, 1, 1, 2, 2, 3, 4))):
        n = len(buf)
        op = rng.randrange(11)
        if op == 0 and n:  # flip one bit
            i = rng.randrange(n)
            buf[i] ^= 1 << rng.randrange(8)
        elif op == 1 and n:  # an interesting byte
            buf[rng.randrange(n)] = rng.choice(INTERESTING_BYTES)
        elif op == 2 and n:  # a random byte
            buf[rng.randrange(n)] = rng.randrange(256)
        elif op == 3:  # insert random bytes
            i = rng.randrange(n + 1)
            buf[i:i] = bytes(rng.randrange(256) for _ in range(rng.choice((1, 2, 4, 8))))
        elif op == 4 and n:  # delete a range
            a, b = _pick_range(rng, n)
            del buf[a:b]
        elif op == 5 and n:  # duplicate a range
            a, b = _pick_range(rng, n)
            i = rng.randrange(n + 1)
            buf[i:i] = buf[a:b]
        elif op == 6 and n:  # truncate
            del buf[rng.randrange(n) :]
        elif op == 7 and seeds:  # splice with another seed
            other = rng.choice(seeds)
            i = rng.randrange(n + 1)
            j = rng.randrange(len(other) + 1)
            buf = buf[:i] + bytearray(other[j:])
        elif op == 8 and tokens:  # a dictionary token
            tok = rng.choice(tokens)
            i = rng.randrange(n + 1)
            if rng.random() < 0.5 and n:
                buf[i : i + len(tok)] = tok
            else:
                buf[i:i] = tok
        elif op == 9 and n >= 2:  # swap two bytes
            i, j = rng.randrange(n), rng.randrange(n)
            buf[i], buf[j] = buf[j], buf[i]
        elif op == 10 and n:  # add or subtract a small number from one byte
            i = rng.randrange(n)
            buf[i] = (buf[i] + rng.choice((-2, -1, 1, 2, 16, -16))) & 0xFF
        if len(buf) > max_len:
            del buf[max_len:]
    return bytes(buf)


def _random_value(rng: random.Random, depth: int = 0) -> Any:
    r = rng.random()
    if r < 0.6 or depth > 2:
        return rng.choice(INTERESTING_VALUES)
    if r < 0.75:
        return rng.randrange(-(2**33), 2**33)
    if r < 0.85:
        return [_random_value(rng, depth + 1) for _ in range(rng.randrange(4))]
    if r < 0.95:
        return {rng.choice(("a", "message", "x", "1", "")): _random_value(rng, depth + 1)}
    nested: Any = 0
    for _ in range(rng.choice((10, 100, 2000))):  # deep nesting: recursion limits
        nested = [nested]
    return nested


def _containers(doc: Any, out: list, depth: int = 0) -> None:
    if depth > 8:
        return
    if isinstance(doc, dict):
        out.append(doc)
        for v in doc.values():
            _containers(v, out, depth + 1)
    elif isinstance(doc, list):
        out.append(doc)
        # Long value lists (taxel counts) are one container; do not walk their elements one by one.
        for v in doc[:8]:
            _containers(v, out, depth + 1)


def mutate_json_doc(rng: random.Random, doc: Any, extra_keys: Sequence[str] = ()) -> Any:
    """Edit one place of a decoded JSON document in place (returns the document, which may be replaced)."""
    if rng.random() < 0.03:
        return _random_value(rng)
    nodes: list = []
    _containers(doc, nodes)
    if not nodes:
        return _random_value(rng)
    node = rng.choice(nodes)
    op = rng.randrange(6)
    if isinstance(node, dict):
        keys = list(node)
        if op <= 2 and keys:  # replace a value
            node[rng.choice(keys)] = _random_value(rng)
        elif op == 3 and keys:  # drop a key
            del node[rng.choice(keys)]
        elif op == 4:  # add a key
            node[rng.choice([*extra_keys, *keys, "zzz"]) if (extra_keys or keys) else "zzz"] = _random_value(rng)
        elif keys:  # rename a key
            k = rng.choice(keys)
            node[k + rng.choice(("_", "x", "0"))] = node.pop(k)
    elif isinstance(node, list):
        n = len(node)
        if op <= 1 and n:  # one element
            node[rng.randrange(n)] = _random_value(rng)
        elif op == 2 and n:  # shorten
            del node[rng.randrange(n) :]
        elif op == 3:  # lengthen
            node.extend(node[: rng.choice((1, 3, n or 1))] or [0])
        elif op == 4 and n:  # a numeric nudge
            i = rng.randrange(n)
            if isinstance(node[i], int | float) and not isinstance(node[i], bool):
                node[i] = node[i] + rng.choice((-1, 1, 0.5, 65536, -65536))
        else:
            rng.shuffle(node)
    return doc


def mutate_json_text(rng: random.Random, text: bytes, extra_keys: Sequence[str] = ()) -> bytes:
    """A structural edit of a JSON text (falls back to a byte edit when the text does not decode)."""
    try:
        doc = json.loads(text)
    except (ValueError, RecursionError):
        return mutate_bytes(rng, text, tokens=JSON_TOKENS)
    doc = mutate_json_doc(rng, doc, extra_keys)
    try:
        return json.dumps(doc, separators=(",", ":")).encode()
    except (ValueError, RecursionError):
        return text
