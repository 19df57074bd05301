"""Vectorised text of the model files: ``%.17g`` floats and ``%d`` integers as bytes, byte-identical to Python.

Python's ``'%.17g' % x`` costs about 1 µs per float, and an IMDP export writes four floats per
transition (lo and hi, in the DRN and in the ``.tra`` file): ~50 s for 13 M transitions. Here numbers
are formatted by whole-array numpy arithmetic and lines are assembled as uint8 matrices; the speed is
measured by benchmarks/export_speed.py (results in benchmarks/results/export_speed.json).

**Floats** (:func:`decimals`). For a finite x ≠ 0 whose 17-digit decimal has exponent X, the digits
are the integer N = round(|x| · 10^(16-X)) ∈ [10^16, 10^17), rounded to nearest with ties to even,
which is what Python's correctly rounded ``'%.16e'`` (and so ``'%.17g'``) writes. We compute
t = |x| · 10^(16-X) in double-double arithmetic:

- 10^p = (H + L) · 2^B, where H ∈ [1/2, 1) is the double nearest 10^p · 2^-B and L the double
  nearest the remainder, both from exact rationals (:func:`_pow10_table`): |H + L − 10^p 2^-B| ≤
  2^-53 ulp(H), a relative error ≤ 2^-105.
- v = |x| · 2^B is exact (a power-of-two scaling into [10^16, 10^17) · 2^±1). v · H is written
  exactly as ph + e (Dekker's product: v and H split into 26-bit halves, every partial product exact,
  so e = v·H − ph exactly); then v · L adds a term ≤ 2^-52 · t with its own rounding error ≤ 2^-105 t,
  and the sum e + v·L rounds with an error ≤ 2^-104 t.

So ph + (e + v·L) differs from t by less than 2^-102 · t < 10^17 · 2^-102 < 2·10^-14. ph ≥ 2^53 is an
integer, and the fraction of t + 1/2 is taken from the small term (|e + v·L| ≤ 16, its rounding
error ≤ 2^-49): the computed fraction is within 10^-13 of the true one. Whenever it lies within
:data:`AMBIGUOUS` = 2^-20 (≫ 10^-13) of 0 or 1, i.e. t within 2^-20 of a half-integer, the rounding is
called ambiguous and Python's own ``'%.16e'`` decides (exact ties such as 1000000000000000.25 are
always in that set, so ties go to even as in Python); elsewhere round(t) is the correctly rounded N.
The first estimate X = ⌊log10 |x|⌋ may be off by one near powers of ten: values whose ⌊t⌋ falls outside
[10^16, 10^17) are recomputed with X ± 1 (exact by the same argument); a rounding up to 10^17 means a
carry into the next decade (N = 10^16, X + 1); a value still unsettled goes to Python. Zeros,
infinities and NaNs are handled apart. About 3 values in 10^6 of real bounds go to Python.

The text then follows ``%g``: fixed notation when -4 ≤ X < 17 (X + 1 integer digits), else
``d.ddde±XX`` (at least two exponent digits); trailing zeros and a trailing '.' are removed. Each
float is laid out in 32 bytes ('-', '0.000', the first digit, '.', 16 digits, 'e±ddd') and the columns
its text does not use are set to NUL by one AND with a mask picked by the text's shape
(:func:`_shapes`). Numbers ≥ 10 with a fractional part (the point after a later digit) and inf/nan
are written by ``'%'`` (none occur among probabilities). Correctness is checked against ``'%.17g' % x``
on millions of values (tests/imdp/test_textformat.py).

**Lines** (:class:`Lines`). A line is a sequence of fixed-width fields, NUL where a line has no
character (digits right-aligned, texts left-aligned); a block of lines is one (n, W) uint8 matrix and
its text is the matrix's bytes with the NULs deleted (``bytes.translate``, one C pass). No Python
statement runs per line or per number.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from fractions import Fraction
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from dkl2prism.imdp.model import IMDP

SIG_DIGITS = 17
AMBIGUOUS = 2.0**-20  # computed fraction this close to 1/2: let Python round (see module docstring)
_P_MIN, _P_MAX = -320, 360  # powers of ten 10^(16-X) needed for X in [-324, 308], with slack
_SPLIT = 134217729.0  # 2^27 + 1: Dekker's splitting constant for doubles
_LO17, _HI17 = 10**16, 10**17

# '%04d' % i as 4 ASCII bytes packed into one uint32, native order so that .view(uint8) reads them in order
_TABLE4 = np.frombuffer(b"".join(b"%04d" % i for i in range(10_000)), dtype=np.uint32)
_TZ4 = np.array([4] + [len(str(i)) - len(str(i).rstrip("0")) for i in range(1, 10_000)], dtype=np.int64)


@functools.cache
def _pow10_table() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """For p in [_P_MIN, _P_MAX]: 10^p = (H + L) · 2^B with H ∈ [1/2, 1), H = Hh + Hl (26-bit halves).

    H and L come from exact rationals (``float(Fraction)`` rounds correctly), so H + L carries a
    relative error ≤ 2^-106. ``S1 · S2`` = 2^B, split in two factors that are doubles (S2 ≠ 1 from
    the returned index on, i.e. for v < ~1e-285)."""
    ps = range(_P_MIN, _P_MAX + 1)
    h = np.empty(len(ps))
    lo = np.empty(len(ps))
    b = np.empty(len(ps), dtype=np.int64)
    for i, p in enumerate(ps):
        f = Fraction(10) ** p
        e = f.numerator.bit_length() - f.denominator.bit_length()
        s = f / Fraction(2) ** e
        while s >= 1:
            s /= 2
            e += 1
        while s < Fraction(1, 2):
            s *= 2
            e -= 1
        h[i] = float(s)
        lo[i] = float(s - Fraction(h[i]))
        b[i] = e
    c = _SPLIT * h
    hh = c - (c - h)
    s1 = np.ldexp(1.0, np.clip(b, -1000, 1000))
    s2 = np.ldexp(1.0, b - np.clip(b, -1000, 1000))
    return h, hh, h - hh, lo, s1, s2, int(np.argmax(b > 1000))


class Decimals(NamedTuple):
    """17 significant decimal digits of each value, as ``'%.16e'`` would write them.

    ``top``: the first digit; ``groups``: (n, 4) the other 16 digits as four '%04d' words (uint32, see
    ``_TABLE4``), all '0' for 0, meaningless for inf/nan; ``exp``: decimal
    exponent X of the first digit (0 for 0); ``sig``: digits left after dropping trailing zeros
    (≥ 1; 0 for inf/nan); ``neg``: a '-' is written; ``special``: (n, 3) ASCII 'inf'/'nan' where
    ``sig`` == 0, or None when every value is finite."""

    top: np.ndarray
    groups: np.ndarray
    exp: np.ndarray
    sig: np.ndarray
    neg: np.ndarray
    special: np.ndarray | None


def _scaled(v: np.ndarray, e10: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """t = v · 10^(16 - e10) for v > 0 finite: (round(t) as int64, frac(t + 1/2) as computed).

    The rounding is certain where the second value is farther than AMBIGUOUS from 0 and 1."""
    h, hh, hl, lo, s1, s2, k_s2 = _pow10_table()
    k = 16 - _P_MIN - e10
    vs = v * s1[k]  # v · 2^B: exact (a power of two, result ≈ 10^16)
    big = k >= k_s2
    if big.any():  # v < ~1e-285: 2^B is not a double, multiply twice
        vs[big] *= s2[k[big]]
    c = _SPLIT * vs
    vh = c - (c - vs)
    vl = vs - vh
    H, Hh, Hl = h[k], hh[k], hl[k]
    ph = vs * H
    err = ((vh * Hh - ph) + vh * Hl + vl * Hh) + vl * Hl  # vs·H - ph exactly (Dekker)
    err += vs * lo[k]
    # ph is an integer when t >= 2^53 (always when e10 is right: t >= 10^16); when it is not, t < 10^16
    # and the result is recomputed with e10 - 1 (the truncation below keeps n < 10^16)
    r = err + 0.5
    fr = np.floor(r)
    r -= fr
    n = ph.astype(np.int64)
    n += fr.astype(np.int64)
    return n, r


def _group_words(n: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For 0 ≤ n < 10^17: (first digit, (len(n), 4) uint32 '%04d' words of the other 16, trailing zeros)."""
    top = n // _LO17
    rest = n - top * _LO17
    hi8 = rest // 100_000_000
    lo8 = (rest - hi8 * 100_000_000).astype(np.int32)
    hi8 = hi8.astype(np.int32)
    g0 = hi8 // 10_000
    g1 = hi8 - g0 * 10_000
    g2 = lo8 // 10_000
    g3 = lo8 - g2 * 10_000
    words = np.empty((4, len(n)), dtype=np.uint32)
    for j, g in enumerate((g0, g1, g2, g3)):
        np.take(_TABLE4, g, out=words[j])
    tz = np.take(_TZ4, g3)  # '%04d' of 0 has 4 trailing zeros
    more = np.flatnonzero(g3 == 0)  # a last group of zeros: count on into the groups before it
    if len(more):
        a = g2[more]
        t = 4 + np.take(_TZ4, a)
        zero = a == 0
        a = g1[more]
        t += zero * np.take(_TZ4, a)
        zero &= a == 0
        t += zero * np.take(_TZ4, g0[more])
        tz[more] = t
    return top, words.T, tz


def decimals(values: np.ndarray) -> Decimals:
    """The 17 correctly rounded significant digits of every value (see the module docstring)."""
    x = np.ascontiguousarray(values, dtype=np.float64).ravel()
    a = np.abs(x)
    finite = np.isfinite(x)
    nonzero = finite & (a != 0)
    all_regular = bool(nonzero.all())
    n = np.zeros(len(x), dtype=np.int64)
    exp = np.zeros(len(x), dtype=np.int64)
    idx = None if all_regular else np.flatnonzero(nonzero)
    v = a if idx is None else a[idx]
    if len(v):
        with np.errstate(divide="ignore"):
            e10 = np.floor(np.log10(v)).astype(np.int64)
        nn, h = _scaled(v, e10)
        # Settle the rare values at a decade's edge (round(t) = 10^16 or ≥ 10^17, where floor(t) may
        # lie outside [10^16, 10^17): the exponent estimate was off by one) and the ambiguous ones.
        check = np.flatnonzero((nn <= _LO17) | (nn >= _HI17) | (h < AMBIGUOUS) | (h > 1 - AMBIGUOUS))
        if len(check):
            cn, ch, ce = nn[check], h[check], e10[check]
            cv = v[check]
            certain = (ch >= AMBIGUOUS) & (ch <= 1 - AMBIGUOUS)
            for _ in range(2):  # the estimate of the exponent is off by one near powers of ten
                fl = cn - (ch < 0.5)  # floor(t): round(t) went up iff frac(t) ≥ 1/2, i.e. frac(t + 1/2) < 1/2
                off = certain & ((fl < _LO17) | (fl >= _HI17))
                if not off.any():
                    break
                j = np.flatnonzero(off)
                ce[j] += np.where(fl[j] >= _HI17, 1, -1)
                cn[j], ch[j] = _scaled(cv[j], ce[j])
                certain[j] = (ch[j] >= AMBIGUOUS) & (ch[j] <= 1 - AMBIGUOUS)
            fl = cn - (ch < 0.5)
            certain &= (fl >= _LO17) & (fl < _HI17)
            # 10^17 - 1/2 <= t < 10^17 rounds to an 18th digit: 17 digits of the next decade, 1.000...e(X+1)
            carry = certain & (cn == _HI17)
            cn[carry] = _LO17
            ce[carry] += 1
            for i in np.flatnonzero(~certain).tolist():  # rare: Python's correctly rounded conversion decides
                mant, _, ex = ("%.16e" % float(cv[i])).partition("e")
                cn[i] = int(mant.replace(".", ""))
                ce[i] = int(ex)
            nn[check] = cn
            e10[check] = ce
        if idx is None:
            n, exp = nn, e10
        else:
            n[idx] = nn
            exp[idx] = e10
    top, groups, tz = _group_words(n)
    sig = (SIG_DIGITS - tz).astype(np.int64)
    sig[n == 0] = 1
    special = None
    if not finite.all():
        sig[~finite] = 0
        special = np.zeros((len(x), 3), dtype=np.uint8)
        special[np.isinf(x)] = np.frombuffer(b"inf", dtype=np.uint8)
        special[np.isnan(x)] = np.frombuffer(b"nan", dtype=np.uint8)
    neg = np.signbit(x)
    if special is not None:
        neg &= ~np.isnan(x)  # Python writes '-0' and '-inf', but 'nan' for any NaN
    return Decimals(top, groups, exp, sig, neg, special)


# ---------------------------------------------------------------------------------------------------
# Layout: every field is a fixed number of columns, NUL (0) where a line has no character; the
# text of a block of lines is its matrix with the NULs deleted (bytes.translate, one C pass).
# ---------------------------------------------------------------------------------------------------

FLOAT_WIDTH = 29  # '-', '0.000', digit 0, '.', digits 1..16, 'e±ddd' (+ 3 NUL bytes: 32 = 4 uint64 words)
# prefix kinds (none, '0.', '0.0', '0.00', '0.000'), digit counts, exponent kinds (none, ±dd, ±ddd)
_N_PRE, _N_DIG, _N_EXP = 5, SIG_DIGITS, 3
_WORD0 = np.frombuffer(b"-0.0", dtype=np.uint32)[0]  # bytes 0..3 of the layout
_WORD1 = np.frombuffer(b"".join(b"00%d." % t for t in range(10)), dtype=np.uint32)  # bytes 4..7: '00', digit 0, '.'


_M = _N_PRE * _N_DIG * 2 * _N_EXP  # shapes of a non-negative number; shape _M = outside the layout
_X_MIN, _X_MAX = -400, 400  # decimal exponents in the shape table (doubles have -324..308)


@functools.cache
def _float_masks() -> np.ndarray:
    """(2 (_M + 1), 4) uint64: bytes 0xFF where a text of that shape uses the layout's column, else 0.

    shape = neg · (_M + 1) + (((prefix · 17 + n_digits - 1) · 2 + point) · 3 + exponent kind), with
    prefix in (none, '0.', '0.0', '0.00', '0.000') and exponent kind in (none, e±dd, e±ddd); the shape
    _M (and 2 _M + 1) writes nothing: those texts are filled in by Python."""
    keys = np.arange(2 * (_M + 1))
    neg = keys // (_M + 1)
    key = keys % (_M + 1)
    ek = key % _N_EXP
    dot = (key // _N_EXP) % 2
    nd = (key // (_N_EXP * 2)) % _N_DIG + 1
    pre = key // (_N_EXP * 2 * _N_DIG)
    m = np.zeros((len(keys), 32), dtype=bool)
    m[:, 0] = neg == 1
    m[:, 1] = m[:, 2] = pre > 0
    for z in range(3):
        m[:, 3 + z] = pre > z + 1
    m[:, 6] = True
    m[:, 7] = dot == 1
    m[:, 8:24] = np.arange(1, SIG_DIGITS) < nd[:, None]
    m[:, 24] = m[:, 25] = m[:, 27] = m[:, 28] = ek > 0
    m[:, 26] = ek == 2
    m[key == _M] = False
    return np.ascontiguousarray((m.astype(np.uint8) * np.uint8(255))).view(np.uint64)


@functools.cache
def _shapes() -> tuple[np.ndarray, np.ndarray]:
    """For every (X, k) (index (X - _X_MIN) · 18 + k): the shape of a non-negative number's text and its length."""
    X = np.repeat(np.arange(_X_MIN, _X_MAX + 1), SIG_DIGITS + 1)
    k = np.tile(np.arange(SIG_DIGITS + 1), _X_MAX - _X_MIN + 1)
    fixed = (X >= -4) & (X < SIG_DIGITS)  # %g: fixed notation when -4 <= X < precision
    fix_pos = fixed & (X >= 0)
    efmt = ~fixed
    n_digits = np.where(fix_pos, np.maximum(k, X + 1), k)  # integer digits of fixed numbers stay
    dot = np.where(fix_pos, k > X + 1, efmt & (k > 1))
    pre = np.where(fixed & (X < 0), -X, 0)  # '0.' + (-X - 1) zeros
    ek = np.where(efmt, 1 + (np.abs(X) >= 100), 0)
    shape = ((pre * _N_DIG + np.clip(n_digits, 1, SIG_DIGITS) - 1) * 2 + dot) * _N_EXP + ek
    odd = (fix_pos & dot & (X > 0)) | (k == 0)  # '.' after a later digit, or inf/nan: not in the layout
    shape[odd] = _M
    length = (pre > 0) * (pre + 1) + n_digits + dot + 3 * (ek > 0) + ek
    return shape.astype(np.int64), length.astype(np.int64)


# exponent e -> 'e', sign, three digits, three NULs: bytes 24..31 of the layout
_EXP_WORD = np.frombuffer(b"".join(b"e" + (b"-" if e < 0 else b"+") + b"%03d\0\0\0" % abs(e)
                                   for e in range(-400, 401)), dtype=np.uint64)


def float_field(d: Decimals, values: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The ``%.17g`` texts of ``d`` as an (n, FLOAT_WIDTH) NUL-padded matrix, and their lengths.

    The few texts outside the matrix layout (inf, nan, and numbers ≥ 10 with a fractional part,
    where the point is not after the first digit) are written by ``'%.17g' %`` from ``values``."""
    X = d.exp
    shapes, lengths = _shapes()
    at = np.clip(X, _X_MIN, _X_MAX)
    at -= _X_MIN
    at *= SIG_DIGITS + 1
    at += d.sig
    key = np.take(shapes, at)
    length = np.take(lengths, at)
    odd = key == _M
    has_neg = bool(d.neg.any())
    if has_neg:
        key += d.neg * (_M + 1)
        length += d.neg
    n = len(X)
    words = np.empty((n, 4), dtype=np.uint64)
    w32 = words.view(np.uint32)
    w32[:, 0] = _WORD0
    np.take(_WORD1, d.top, out=w32[:, 1])
    w32[:, 2:6] = d.groups
    np.take(_EXP_WORD, np.clip(X, -400, 400) + 400, out=words[:, 3])
    words &= np.take(_float_masks(), key, axis=0)
    out = words.view(np.uint8)
    if odd.any():
        if values is None:
            raise ValueError("float_field needs the values for numbers outside the layout")
        v = np.asarray(values, dtype=np.float64).ravel()
        for j in np.flatnonzero(odd).tolist():
            text = (FLOAT_FMT % float(v[j])).encode("ascii")
            out[j] = 0
            start = 0 if has_neg else 1  # column 0 (the sign) is cut off below when no value is negative
            out[j, start : start + len(text)] = np.frombuffer(text, dtype=np.uint8)
            length[j] = len(text)
    return (out[:, :FLOAT_WIDTH] if has_neg else out[:, 1:FLOAT_WIDTH]), length


FLOAT_FMT = "%.17g"


def floats(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`float_field` of the values' :func:`decimals`."""
    v = np.ascontiguousarray(values, dtype=np.float64).ravel()
    return float_field(decimals(v), v)


_POW10_INT = np.array([10**k for k in range(1, 19)], dtype=np.int64)


def int_width(values: np.ndarray) -> int:
    """Digits of the largest value: the width of an integer field that holds every value."""
    return len(str(int(values.max()))) if len(values) else 1


def ints(values: np.ndarray, width: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Non-negative integers as ``%d`` text, right-aligned in an (n, width) NUL-padded matrix, and lengths."""
    v = np.asarray(values, dtype=np.int64).ravel()
    if len(v) and int(v.min()) < 0:
        raise ValueError("ints writes non-negative integers only")
    width = int_width(v) if width is None else width
    w = 4 * max(1, -(-width // 4))  # whole '%04d' groups
    groups = np.empty((w // 4, len(v)), dtype=np.uint32)
    rest = v
    for g in range(w // 4 - 1, -1, -1):
        q = rest // 10_000
        np.take(_TABLE4, rest - q * 10_000, out=groups[g])
        rest = q
    length = 1 + np.searchsorted(_POW10_INT, v, side="right")
    if len(v) and int(length.max()) > width:
        raise ValueError(f"an integer has more than {width} digits")
    text = np.ascontiguousarray(groups.T).view(np.uint8).reshape(len(v), w)
    text &= np.take(_right_masks(w), length, axis=0)
    return text[:, w - width :], length


@functools.cache
def _right_masks(w: int) -> np.ndarray:
    return ((np.arange(w) >= w - np.arange(w + 1)[:, None]) * 255).astype(np.uint8)


class Table(NamedTuple):
    """Byte strings as an (m, w) uint8 matrix, NUL-padded, and their lengths (without the NULs)."""

    text: np.ndarray
    length: np.ndarray

    @classmethod
    def of(cls, strings: Sequence[str] | Sequence[bytes]) -> Table:
        raw = [s.encode("utf-8") if isinstance(s, str) else s for s in strings]
        if any(b"\0" in s for s in raw):
            raise ValueError("texts in model files cannot contain NUL characters")
        w = max([len(s) for s in raw] + [1])
        arr = np.array(raw, dtype=f"S{w}") if raw else np.zeros(0, dtype=f"S{w}")
        return cls(arr.view(np.uint8).reshape(len(raw), w), np.array([len(s) for s in raw], dtype=np.int64))

    def take(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.take(self.text, index, axis=0), self.length[index]


Field = tuple[np.ndarray, np.ndarray] | bytes  # (NUL-padded matrix, lengths) or a constant text


class Lines:
    """n lines, each the concatenation of the given fields, as one NUL-padded (n, W) uint8 matrix."""

    def __init__(self, n: int, fields: Sequence[Field], out: np.ndarray | None = None) -> None:
        widths = [len(f) if isinstance(f, bytes) else f[0].shape[1] for f in fields]
        if out is None:
            # the matrix lives in a bytearray, so that its NULs are deleted without a copy to bytes first
            self.buffer: bytearray | None = bytearray(n * sum(widths))
            self.text = np.frombuffer(self.buffer, dtype=np.uint8).reshape(n, sum(widths))
        else:
            self.buffer, self.text = None, out
        self.length = np.zeros(n, dtype=np.int64)
        at = 0
        for f, w in zip(fields, widths):
            if isinstance(f, bytes):
                if out is not None or f.strip(b"\0"):  # a new buffer is all NUL already
                    self.text[:, at : at + w] = np.frombuffer(f, dtype=np.uint8)
                self.length += len(f.replace(b"\0", b""))
            else:
                self.text[:, at : at + w] = f[0]
                self.length += f[1]
            at += w

    def tobytes(self) -> bytes | bytearray:
        if self.buffer is not None:
            return self.buffer.translate(None, b"\0")  # a bytearray: file.write takes it as it is
        return self.text.tobytes().translate(None, b"\0")


def format_floats(values: np.ndarray) -> list[str]:
    """``['%.17g' % v for v in values]``, vectorised (for tests and small tables)."""
    text, length = floats(values)
    flat = text.tobytes().translate(None, b"\0").decode("ascii")
    ends = np.cumsum(length).tolist()
    return [flat[i:j] for i, j in zip([0] + ends[:-1], ends)]


# ---------------------------------------------------------------------------------------------------
# The rows of the model files (DRN ``@model`` section, PRISM ``.tra``)
# ---------------------------------------------------------------------------------------------------

WRITE_CHUNK = 32_768  # transitions per block of text: the block's matrices stay in the CPU caches


class RowFloats(NamedTuple):
    """The numbers of the rows r0..r1-1, formatted once for every file written.

    The block has one line per transition and, before the first transition of each row, one line for
    the row itself (the DRN's state and action lines; nothing in the .tra file): ``row_line[i]`` is
    the line of row r0 + i, ``line_row`` the row (counted from r0) of every line. The fields hold
    the transitions' successors and bounds on their lines (a row's line gets 0s, overwritten later)."""

    lo: tuple[np.ndarray, np.ndarray]
    hi: tuple[np.ndarray, np.ndarray]
    col: tuple[np.ndarray, np.ndarray]
    row_line: np.ndarray
    line_row: np.ndarray

    @classmethod
    def of(cls, imdp: IMDP, r0: int, r1: int) -> RowFloats:
        e0, e1 = int(imdp.row_ptr[r0]), int(imdp.row_ptr[r1])
        R, E = r1 - r0, e1 - e0
        row_line = imdp.row_ptr[r0:r1] - e0 + np.arange(R)
        line_row = np.repeat(np.arange(R), np.diff(imdp.row_ptr[r0 : r1 + 1]) + 1)
        entry = np.ones(R + E, dtype=bool)
        entry[row_line] = False

        def spread(values: np.ndarray) -> np.ndarray:
            out = np.zeros(R + E, dtype=values.dtype)
            out[entry] = values
            return out

        return cls(floats(spread(imdp.lo[e0:e1])), floats(spread(imdp.hi[e0:e1])),
                   ints(spread(imdp.col[e0:e1]), int_width(imdp.col[e0:e1])), row_line, line_row)


def drn_state_table(imdp: IMDP, label_suffixes: np.ndarray) -> Table:
    """'state i labels\\n' for every state; ``label_suffixes``: (n_states,) strings like ' init goal'."""
    ids = ints(np.arange(imdp.n_states))
    labels = Table.of([s for s in label_suffixes.tolist()])
    lines = Lines(imdp.n_states, [b"state ", ids, (labels.text, labels.length), b"\n"])
    return Table(lines.text, lines.length)


def drn_action_table(imdp: IMDP) -> Table:
    """'\\taction NAME\\n' for the sink row (index 0) and every action a (index a + 1)."""
    return Table.of([f"\taction {imdp.action_name(a)}\n" for a in range(-1, len(imdp.action_names))])


def tra_action_table(imdp: IMDP) -> Table:
    """'] NAME\\n' (the end of a .tra line) for the sink row (index 0) and every action a (index a + 1)."""
    return Table.of([f"] {imdp.action_name(a)}\n" for a in range(-1, len(imdp.action_names))])


def drn_rows(imdp: IMDP, r0: int, r1: int, states: Table, actions: Table,
             nums: RowFloats | None = None) -> bytes | bytearray:
    """The DRN text of rows r0..r1-1: a state's line before its first row, an action line per row, and
    one ``\t\tj : [lo, hi]`` line per transition."""
    nums = RowFloats.of(imdp, r0, r1) if nums is None else nums
    rows = np.arange(r0, r1)
    row_state = np.searchsorted(imdp.row_group, rows, side="right") - 1
    state_text, state_len = states.take(row_state)
    later = imdp.row_group[row_state] != rows
    state_text[later] = 0
    state_len[later] = 0
    prefix = Lines(r1 - r0, [(state_text, state_len), actions.take(imdp.row_action[r0:r1] + 1)])
    entry: list[Field] = [b"\t\t", nums.col, b" : [", nums.lo, b", ", nums.hi, b"]\n"]
    wp = prefix.text.shape[1]
    we = sum(len(f) if isinstance(f, bytes) else f[0].shape[1] for f in entry)
    if wp > we:  # room for the longest state and action line
        entry.append(b"\0" * (wp - we))
    lines = Lines(len(nums.line_row), entry)
    lines.text[nums.row_line, :wp] = prefix.text
    lines.text[nums.row_line, wp:] = 0
    return lines.tobytes()


def tra_rows(imdp: IMDP, r0: int, r1: int, ends: Table, nums: RowFloats | None = None) -> bytes | bytearray:
    """The .tra lines ``src choice dst [lo,hi] action`` of the transitions of rows r0..r1-1."""
    nums = RowFloats.of(imdp, r0, r1) if nums is None else nums
    rows = np.arange(r0, r1)
    row_state = np.searchsorted(imdp.row_group, rows, side="right") - 1
    head = Lines(r1 - r0, [ints(row_state), b" ", ints(rows - imdp.row_group[row_state]), b" "])
    line_row = nums.line_row
    fields: list[Field] = [(np.take(head.text, line_row, axis=0), head.length[line_row]), nums.col,
                           b" [", nums.lo, b",", nums.hi, ends.take(np.take(imdp.row_action[r0:r1], line_row) + 1)]
    lines = Lines(len(line_row), fields)
    lines.text[nums.row_line] = 0  # the rows' own lines: nothing in this file
    return lines.tobytes()
