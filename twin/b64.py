"""Base64 text of the arrays of a schema-7 state, compiled: the bytes of
``messages.f8_text`` / ``u1_text`` (``binascii.b2a_base64``), ~2.5× faster on the big arrays
(the score rings, the experts' ring, the history columns) by writing two characters per
12 bits from one table. Small arrays (below :data:`SMALL` bytes) and machines that are not
little-endian go through ``binascii`` itself (the compiled call's dispatch costs more there).
tests/test_snapshot_b64.py checks it against ``binascii`` on every length and value."""

from __future__ import annotations

import binascii
import sys

import numpy as np
from hqm_twin.twin._kernel import HAVE_NUMBA, njit
from hqm_twin.twin.messages import B64

SMALL = 2048  # bytes: below this binascii is faster than the compiled call
_ALPHABET = np.frombuffer(
    b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/", dtype=np.uint8
)
# 12 bits -> their two characters, the first in the low byte (a little-endian uint16)
_PAIRS = (_ALPHABET[np.arange(4096) >> 6].astype(np.uint16)) | (
    _ALPHABET[np.arange(4096) & 63].astype(np.uint16) << 8
)
_FAST = HAVE_NUMBA and sys.byteorder == "little"


@njit(cache=True, nogil=True)
def _encode(src: np.ndarray, out8: np.ndarray, out16: np.ndarray, pairs, alphabet) -> None:
    n = src.shape[0]
    full = n // 3
    for i in range(full):
        v = (np.uint32(src[3 * i]) << 16) | (np.uint32(src[3 * i + 1]) << 8) | src[3 * i + 2]
        out16[2 * i] = pairs[v >> 12]
        out16[2 * i + 1] = pairs[v & 4095]
    j, k = 4 * full, 3 * full
    if n - k == 1:
        a = src[k]
        out8[j] = alphabet[a >> 2]
        out8[j + 1] = alphabet[(a & 3) << 4]
        out8[j + 2] = 61  # "="
        out8[j + 3] = 61
    elif n - k == 2:
        a, b = src[k], src[k + 1]
        out8[j] = alphabet[a >> 2]
        out8[j + 1] = alphabet[((a & 3) << 4) | (b >> 4)]
        out8[j + 2] = alphabet[(b & 15) << 2]
        out8[j + 3] = 61


def _text(buf: np.ndarray) -> B64:
    raw = buf.reshape(-1).view(np.uint8)
    if not _FAST or raw.shape[0] < SMALL:
        return B64(binascii.b2a_base64(raw, newline=False).decode("ascii"))
    out = np.empty(4 * ((raw.shape[0] + 2) // 3), dtype=np.uint8)
    _encode(raw, out, out.view(np.uint16), _PAIRS, _ALPHABET)
    return B64(out.tobytes().decode("ascii"))


def f8_text(a: np.ndarray) -> B64:
    """``messages.f8_text(a)``, compiled for big arrays."""
    return _text(np.ascontiguousarray(a, dtype="<f8"))


def u1_text(a: np.ndarray) -> B64:
    """``messages.u1_text(a)``, compiled for big arrays."""
    return _text(np.ascontiguousarray(a, dtype="|u1"))
