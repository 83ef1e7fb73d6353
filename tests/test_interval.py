"""Property tests for every rule of ccmcert.arith.interval (CONVENTIONS.md, habit 5).

Method: draw float64 intervals (finite, moderate magnitude, with degenerate zero-width
intervals and boundary values), sample points inside them (the endpoints always
included), evaluate the exact function at the points and assert lo <= value <= hi.

"Exact" means: rational arithmetic (fractions.Fraction, no rounding at all) for the
algebraic rules and the matrix products; the C library through Python's `math`
(correctly rounded or within 1 ulp, independent of torch's kernels) for the
transcendental ones. A value that is undefined at a sampled point (log of a negative
number, 1/0, ...) must make the rule fail closed: the whole real line.
"""

from __future__ import annotations

import math
from fractions import Fraction

import mpmath
import pytest
import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from ccmcert.model import activation as act
from ccmcert.arith import interval as iv
from ccmcert.arith.interval import Interval
from problems import activation_curvature_pieces, activation_slope_pieces

F64 = torch.float64
INF = math.inf
PI = math.pi
UNDEF = object()  # an undefined exact value (0/0, log(-1), ...)

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FEW = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def T(v) -> torch.Tensor:
    return torch.tensor(v, dtype=F64)


def fin(lo: float, hi: float):
    return st.floats(min_value=lo, max_value=hi, allow_nan=False, allow_infinity=False)


# ------------------------------------------------------------------- strategies


@st.composite
def scalar_intervals(draw, lo=-100.0, hi=100.0, size=None, specials=(0.0, -0.0, 1.0, -1.0)):
    """A list of (lo, hi) float pairs: point, narrow and wide intervals, boundary values
    (zeros, +-1, the ends of the range, and tiny and subnormal numbers whose inverse overflows)."""
    n = size if size is not None else draw(st.integers(1, 5))
    sp = [s for s in (*specials, lo, hi, 1e-300, -1e-300, 5e-324) if lo <= s <= hi]

    def value():
        return draw(st.one_of(fin(lo, hi), st.sampled_from(sp)) if sp else fin(lo, hi))

    out = []
    for _ in range(n):
        a = value()
        kind = draw(st.sampled_from(("point", "narrow", "wide")))
        if kind == "point":
            b = a
        elif kind == "narrow":
            b = min(hi, a + draw(fin(0.0, 1e-3)) * (1.0 + abs(a)))
        else:
            b = value()
        out.append((min(a, b), max(a, b)))
    return out


@st.composite
def fractions01(draw, k=4):
    """Sample positions in [0, 1]; the two endpoints and the midpoint always included."""
    ts = draw(st.lists(fin(0.0, 1.0), min_size=0, max_size=k))
    return [0.0, 1.0, 0.5, *ts]


def to_interval(pairs) -> Interval:
    return Interval(T([p[0] for p in pairs]), T([p[1] for p in pairs]))


def inside_points(lo: float, hi: float, ts) -> list[float]:
    pts = []
    for t in ts:
        p = lo + t * (hi - lo)
        pts.append(min(max(p, lo), hi))
    return pts


def encloses(lo: float, hi: float, v) -> bool:
    """lo <= v <= hi, exactly; an undefined value (NaN) needs the whole line."""
    if v is UNDEF or (isinstance(v, float) and math.isnan(v)):
        return lo == -INF and hi == INF
    return lo <= v <= hi


def assert_encloses(r: Interval, idx, v, what=""):
    lo, hi = float(r.lo[idx]), float(r.hi[idx])
    assert not math.isnan(lo) and not math.isnan(hi), f"{what}: NaN bound at {idx}"
    assert lo <= hi, f"{what}: inverted result [{lo}, {hi}] at {idx}"
    assert encloses(lo, hi, v), f"{what}: value {float(v) if v is not UNDEF else 'undefined'} not in [{lo!r}, {hi!r}] at {idx}"


def exact(x: float) -> Fraction:
    return Fraction(x)


def ref(fn, *args):
    """The C library's value; a domain error is UNDEF, an overflow is +-inf."""
    try:
        return fn(*args)
    except ValueError:
        return UNDEF
    except OverflowError:  # only used where the overflowing value is positive
        return INF


def check_unary(rule, pairs, ts, fn, what):
    r = rule(to_interval(pairs))
    assert r.lo.shape == (len(pairs),)
    for i, (lo, hi) in enumerate(pairs):
        for p in inside_points(lo, hi, ts):
            assert_encloses(r, i, fn(p), f"{what}({p!r}) on [{lo!r}, {hi!r}]")
    return r


def check_binary(rule, pa, pb, ta, tb, fn, what):
    r = rule(to_interval(pa), to_interval(pb))
    for i, ((al, ah), (bl, bh)) in enumerate(zip(pa, pb)):
        for x in inside_points(al, ah, ta):
            for y in inside_points(bl, bh, tb):
                assert_encloses(r, i, fn(x, y), f"{what}({x!r}, {y!r}) on [{al!r},{ah!r}] x [{bl!r},{bh!r}]")
    return r


# --------------------------------------------------------------- the Interval type


@SETTINGS
@given(scalar_intervals(-1e6, 1e6))
def test_mid_and_rad_enclose(pairs):
    a = to_interval(pairs)
    m, r = a.mid, a.rad
    for i, (lo, hi) in enumerate(pairs):
        assert lo - 1e-300 <= float(m[i]) <= hi + 1e-300  # (0.5 * a subnormal can round to 0)
        # [mid - rad, mid + rad] contains [lo, hi] exactly
        assert exact(float(m[i])) - exact(float(r[i])) <= exact(lo)
        assert exact(float(m[i])) + exact(float(r[i])) >= exact(hi)
        assert float(a.mag[i]) == max(abs(lo), abs(hi))
    assert bool(a.contains(a.lo).all()) and bool(a.contains(a.hi).all())


def test_outward_nan_is_whole_line():
    r = iv.outward(T([math.nan, 1.0]), T([2.0, math.nan]))
    assert r.lo[0] == -INF and r.hi[1] == INF
    assert r.lo[1] < 1.0 and r.hi[0] > 2.0  # widened outward, not inward


# --------------------------------------------------------------- algebraic rules


@SETTINGS
@given(st.data())
def test_add_sub(data):
    n = data.draw(st.integers(1, 5))
    pa, pb = data.draw(scalar_intervals(size=n)), data.draw(scalar_intervals(size=n))
    ta, tb = data.draw(fractions01()), data.draw(fractions01())
    check_binary(iv.add, pa, pb, ta, tb, lambda x, y: exact(x) + exact(y), "add")
    check_binary(iv.sub, pa, pb, ta, tb, lambda x, y: exact(x) - exact(y), "sub")


@SETTINGS
@given(scalar_intervals(-1e6, 1e6), fractions01())
def test_neg(pairs, ts):
    check_unary(iv.neg, pairs, ts, lambda x: -exact(x), "neg")


@SETTINGS
@given(scalar_intervals(), fractions01(), fin(-10.0, 10.0))
def test_scale_scalar(pairs, ts, c):
    check_unary(lambda a: iv.scale(c, a), pairs, ts, lambda x: exact(c) * exact(x), f"scale[{c}]")


@SETTINGS
@given(st.data())
def test_scale_tensor(data):
    pairs = data.draw(scalar_intervals(size=4))
    cs = data.draw(st.lists(st.one_of(fin(-10.0, 10.0), st.just(0.0)), min_size=4, max_size=4))
    ts = data.draw(fractions01())
    r = iv.scale(T(cs), to_interval(pairs))
    for i, (lo, hi) in enumerate(pairs):
        for p in inside_points(lo, hi, ts):
            assert_encloses(r, i, exact(cs[i]) * exact(p), "scale(tensor)")


@SETTINGS
@given(st.data())
def test_mul(data):
    n = data.draw(st.integers(1, 5))
    pa, pb = data.draw(scalar_intervals(size=n)), data.draw(scalar_intervals(size=n))
    check_binary(iv.mul, pa, pb, data.draw(fractions01()), data.draw(fractions01()),
                 lambda x, y: exact(x) * exact(y), "mul")


SIGN_KINDS = ("neg", "pos", "straddle", "touch0_lo", "touch0_hi", "point", "zero")


@st.composite
def signed_intervals(draw, kind, size=3, mag=100.0):
    """Intervals of one sign structure, with random magnitudes: the cases of Func2 and Func3."""
    out = []
    for _ in range(size):
        u, v = sorted((draw(fin(1e-3, mag)), draw(fin(1e-3, mag))))
        out.append({"neg": (-v, -u), "pos": (u, v), "straddle": (-u, v), "touch0_lo": (0.0, v),
                    "touch0_hi": (-v, 0.0), "point": (u, u) if draw(st.booleans()) else (-u, -u),
                    "zero": (0.0, 0.0)}[kind])
    return out


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
@pytest.mark.parametrize("ka", SIGN_KINDS)
@pytest.mark.parametrize("kb", SIGN_KINDS)
def test_mul_every_sign_case(ka, kb, data):
    # every combination of the operands' sign structures (the paper's Func3 misses neg x pos)
    pa, pb = data.draw(signed_intervals(ka)), data.draw(signed_intervals(kb))
    check_binary(iv.mul, pa, pb, data.draw(fractions01(2)), data.draw(fractions01(2)),
                 lambda x, y: exact(x) * exact(y), "mul")
    A = Interval(T([p[0] for p in pa])[:, None, None], T([p[1] for p in pa])[:, None, None])
    B = Interval(T([p[0] for p in pb])[:, None, None], T([p[1] for p in pb])[:, None, None])
    r = iv.matmul(A, B)  # 1 x 1 matrices: the corrected Func3 on the same cases
    for i, ((al, ah), (bl, bh)) in enumerate(zip(pa, pb)):
        for x in (al, ah):
            for y in (bl, bh):
                assert_encloses(r, (i, 0, 0), exact(x) * exact(y), "matmul 1x1")


def _exact_inv(x):
    return UNDEF if x == 0 else 1 / exact(x)


def _exact_div(x, y):
    return UNDEF if y == 0 else exact(x) / exact(y)


@SETTINGS
@given(scalar_intervals(), fractions01())
def test_inv(pairs, ts):
    r = check_unary(iv.inv, pairs, ts, _exact_inv, "inv")
    for i, (lo, hi) in enumerate(pairs):
        if lo <= 0.0 <= hi:
            assert r.lo[i] == -INF and r.hi[i] == INF
        elif min(abs(lo), abs(hi)) > 1e-300:  # 1/x representable: a finite enclosure
            assert math.isfinite(float(r.lo[i])) and math.isfinite(float(r.hi[i]))


@SETTINGS
@given(st.data())
def test_div(data):
    n = data.draw(st.integers(1, 5))
    pa, pb = data.draw(scalar_intervals(size=n)), data.draw(scalar_intervals(size=n))
    check_binary(iv.div, pa, pb, data.draw(fractions01()), data.draw(fractions01()), _exact_div, "div")


@SETTINGS
@given(st.data())
def test_div_by_interval_containing_zero_is_whole_line(data):
    n = data.draw(st.integers(1, 5))
    num = data.draw(scalar_intervals(size=n))
    assume(all(not (lo == 0.0 and hi == 0.0) for lo, hi in num))
    den = []
    for _ in range(n):
        lo = data.draw(st.one_of(fin(-10.0, 0.0), st.just(0.0)))
        hi = data.draw(st.one_of(fin(0.0, 10.0), st.just(0.0)))
        den.append((lo, hi))
    r = iv.div(to_interval(num), to_interval(den))
    assert bool((r.lo == -INF).all()) and bool((r.hi == INF).all()), (num, den, r)


def test_div_zero_by_interval_containing_zero_fails_closed():
    r = iv.div(Interval(T([0.0]), T([0.0])), Interval(T([-1.0]), T([1.0])))
    assert torch.isnan(torch.tensor(0.0, dtype=F64) / torch.tensor(0.0, dtype=F64))
    assert float(r.lo[0]) == -INF and float(r.hi[0]) == INF


@SETTINGS
@given(scalar_intervals(), fractions01())
def test_sq(pairs, ts):
    r = check_unary(iv.sq, pairs, ts, lambda x: exact(x) ** 2, "sq")
    assert bool((r.lo >= 0).all())


@SETTINGS
@given(scalar_intervals(-20.0, 20.0), fractions01(), st.integers(-3, 5))
def test_powi(pairs, ts, k):
    def f(x):
        if x == 0 and k < 0:
            return UNDEF
        return exact(x) ** k

    r = check_unary(lambda a: iv.powi(a, k), pairs, ts, f, f"powi[{k}]")
    if k % 2 == 0 and k > 0:
        assert bool((r.lo >= 0).all())


@SETTINGS
@given(scalar_intervals(0.0, 50.0), fractions01(),
       fin(-3.0, 3.0).filter(lambda c: not float(c).is_integer()))
def test_powc_non_integer_positive(pairs, ts, c):
    def f(x):
        if x == 0.0:
            return 0.0 if c > 0 else UNDEF
        return ref(math.pow, x, c)

    r = check_unary(lambda a: iv.powc(a, c), pairs, ts, f, f"powc[{c}]")
    for i, (lo, hi) in enumerate(pairs):
        if lo > 1e-100:  # x**c representable for |c| <= 3: a finite enclosure
            assert math.isfinite(float(r.lo[i])) and math.isfinite(float(r.hi[i]))


@SETTINGS
@given(scalar_intervals(-20.0, 20.0), fractions01(), st.integers(-3, 5))
def test_powc_integer_valued_float(pairs, ts, k):
    check_unary(lambda a: iv.powc(a, float(k)), pairs, ts,
                lambda x: UNDEF if (x == 0 and k < 0) else exact(x) ** k, f"powc[{k}.0]")


@SETTINGS
@given(st.data())
def test_powc_negative_base_fails_closed(data):
    pairs = [(data.draw(fin(-10.0, -1e-9)), data.draw(fin(0.0, 10.0))) for _ in range(3)]
    c = data.draw(fin(-3.0, 3.0).filter(lambda c: not float(c).is_integer()))
    r = iv.powc(to_interval(pairs), c)
    assert bool((r.lo == -INF).all()) and bool((r.hi == INF).all())


def _exact_pow(x, y):
    if x == 0.0:
        return 0.0 if y > 0 else (1.0 if y == 0 else INF)
    return ref(math.pow, x, y)


@SETTINGS
@given(st.data())
def test_pow_positive_base(data):
    n = data.draw(st.integers(1, 4))
    pa = data.draw(scalar_intervals(0.0, 20.0, size=n))
    pb = data.draw(scalar_intervals(-3.0, 3.0, size=n))
    check_binary(iv.pow_, pa, pb, data.draw(fractions01(3)), data.draw(fractions01(3)), _exact_pow, "pow")


@pytest.mark.parametrize("a,b", [((-2.0, -2.0), (3.0, 3.0)), ((-3.0, -1.0), (1.0, 1.0)), ((-1.0, 2.0), (0.5, 0.5))])
def test_pow_negative_base_encloses_or_fails_closed(a, b):
    r = iv.pow_(to_interval([a]), to_interval([b]))
    for x in inside_points(*a, [0.0, 1.0, 0.5]):
        for y in inside_points(*b, [0.0, 1.0]):
            v = float(torch.pow(T(x), T(y)))
            assert_encloses(r, 0, v, f"pow({x}, {y})")


# --------------------------------------------------------------- transcendental


@SETTINGS
@given(scalar_intervals(-60.0, 60.0), fractions01())
def test_exp(pairs, ts):
    r = check_unary(iv.exp, pairs, ts, lambda x: ref(math.exp, x), "exp")
    assert bool((r.lo >= 0).all())


def test_exp_overflow():
    r = check_unary(iv.exp, [(700.0, 720.0), (-800.0, -700.0)], [0.0, 0.3, 1.0], lambda x: ref(math.exp, x), "exp")
    assert float(r.hi[0]) == INF and float(r.lo[1]) >= 0.0


_P = lambda v: Interval(T([v]), T([v]))  # noqa: E731


@pytest.mark.parametrize("case", ["sinh(-720)", "cosh(800)", "exp(1000)", "log([0,0])", "inv(5e-324)",
                                  "add(-1e308,-1e308)", "mul(1e200,-1e200)", "pow_(1e-300,-2)"])
def test_overflow_never_gives_a_nan_bound(case):
    # hi = -inf or lo = +inf after overflow once became NaN on widening (_up(-inf) = -inf + inf)
    r = {"sinh(-720)": lambda: iv.sinh(_P(-720.0)), "cosh(800)": lambda: iv.cosh(_P(800.0)),
         "exp(1000)": lambda: iv.exp(_P(1000.0)), "log([0,0])": lambda: iv.log(_P(0.0)),
         "inv(5e-324)": lambda: iv.inv(_P(5e-324)), "add(-1e308,-1e308)": lambda: iv.add(_P(-1e308), _P(-1e308)),
         "mul(1e200,-1e200)": lambda: iv.mul(_P(1e200), _P(-1e200)),
         "pow_(1e-300,-2)": lambda: iv.pow_(_P(1e-300), _P(-2.0))}[case]()
    assert not bool(torch.isnan(r.lo).any()) and not bool(torch.isnan(r.hi).any()), r
    assert bool((r.lo <= r.hi).all()), r


@SETTINGS
@given(scalar_intervals(-10.0, 1e4), fractions01())
def test_log(pairs, ts):
    def f(x):
        return -INF if x == 0 else ref(math.log, x)

    r = check_unary(iv.log, pairs, ts, f, "log")
    for i, (lo, hi) in enumerate(pairs):
        if lo < 0:  # NaN at some point: both bounds infinite
            assert r.lo[i] == -INF and r.hi[i] == INF


@SETTINGS
@given(scalar_intervals(-10.0, 1e4), fractions01())
def test_sqrt(pairs, ts):
    r = check_unary(iv.sqrt, pairs, ts, lambda x: ref(math.sqrt, x), "sqrt")
    for i, (lo, hi) in enumerate(pairs):
        if lo < 0:
            assert r.lo[i] == -INF and r.hi[i] == INF
        else:
            assert float(r.lo[i]) >= 0


def test_nan_producing_cases_fail_closed():
    for rule in (iv.log, iv.sqrt, lambda a: iv.powc(a, 0.5), lambda a: iv.powc(a, -1.5)):
        r = rule(Interval(T([-2.0, -1.0]), T([-1.0, 3.0])))
        assert bool((r.lo == -INF).all()) and bool((r.hi == INF).all())


@SETTINGS
@given(scalar_intervals(-40.0, 40.0), fractions01())
def test_tanh(pairs, ts):
    r = check_unary(iv.tanh, pairs, ts, lambda x: math.tanh(x), "tanh")
    assert bool((r.lo >= -1).all()) and bool((r.hi <= 1).all())


@SETTINGS
@given(scalar_intervals(-1e6, 1e6), fractions01())
def test_atan(pairs, ts):
    check_unary(iv.atan, pairs, ts, lambda x: math.atan(x), "atan")


# asin, acos and atan2 against mpmath at 40 digits: the ends of their ranges, pi/2 and pi, lie
# between floats, and the C library's value (a float) would not show a clamp that cuts them.
PI_UP, HALF_PI_UP = math.nextafter(PI, INF), math.nextafter(PI / 2, INF)


def _mp(fn, *args):
    with mpmath.workdps(40):
        return fn(*[mpmath.mpf(a) for a in args])


def _asin(x):
    return UNDEF if abs(x) > 1 else _mp(mpmath.asin, x)


def _acos(x):
    return UNDEF if abs(x) > 1 else _mp(mpmath.acos, x)


def _atan2(y, x):
    return UNDEF if x == 0 and y == 0 else _mp(mpmath.atan2, y, x)


OUTSIDE_ONE = (0.0, -0.0, 1.0, -1.0, math.nextafter(1.0, 2.0), math.nextafter(-1.0, -2.0), 0.5, -0.5)


@SETTINGS
@given(st.one_of(scalar_intervals(-1.0, 1.0), scalar_intervals(-3.0, 3.0, specials=OUTSIDE_ONE)), fractions01())
def test_asin_acos(pairs, ts):
    ra = check_unary(iv.asin, pairs, ts, _asin, "asin")
    rc = check_unary(iv.acos, pairs, ts, _acos, "acos")
    for i, (lo, hi) in enumerate(pairs):
        if lo < -1 or hi > 1:  # undefined at some point of the interval: fails closed
            for r in (ra, rc):
                assert r.lo[i] == -INF and r.hi[i] == INF
        else:
            assert -HALF_PI_UP <= ra.lo[i] <= ra.hi[i] <= HALF_PI_UP
            assert 0.0 <= rc.lo[i] <= rc.hi[i] <= PI_UP


def test_asin_acos_at_the_ends_of_their_domain():
    r = iv.asin(Interval(T([-1.0, 1.0, -1.0]), T([-1.0, 1.0, 1.0])))
    c = iv.acos(Interval(T([-1.0, 1.0, -1.0]), T([-1.0, 1.0, 1.0])))
    for i, v in enumerate([-1.0, 1.0]):  # -pi/2 and pi/2, pi and 0, at 40 digits
        assert float(r.lo[i]) <= _asin(v) <= float(r.hi[i]) and float(c.lo[i]) <= _acos(v) <= float(c.hi[i])
    assert float(r.lo[2]) == -HALF_PI_UP and float(r.hi[2]) == HALF_PI_UP  # clamped to the range, not cut
    assert float(c.lo[2]) == 0.0 and float(c.hi[2]) == PI_UP
    bad = iv.asin(Interval(T([math.nextafter(1.0, 2.0), -INF]), T([2.0, 0.0])))
    assert bool((bad.lo == -INF).all() and (bad.hi == INF).all())


def _check_atan2_range(r: Interval, py, px):
    for i, ((yl, yh), (xl, xh)) in enumerate(zip(py, px)):
        lo, hi = float(r.lo[i]), float(r.hi[i])
        if xl <= 0 and yl <= 0 <= yh and xh >= 0:  # the origin, where atan2 is undefined
            assert (lo, hi) == (-INF, INF)
        elif xl <= 0 and yl <= 0 <= yh:  # the cut x <= 0, y = 0, across which it jumps
            assert (lo, hi) == (-PI_UP, PI_UP)
        else:
            assert -PI_UP <= lo <= hi <= PI_UP


@SETTINGS
@given(st.data())
def test_atan2(data):
    """Random boxes: zeros and tiny numbers at the ends put them on the axes, on the cut and
    just beside it."""
    n = data.draw(st.integers(1, 5))
    py = data.draw(scalar_intervals(-10.0, 10.0, size=n))
    px = data.draw(scalar_intervals(-10.0, 10.0, size=n))
    r = check_binary(iv.atan2, py, px, data.draw(fractions01(4)), data.draw(fractions01(4)), _atan2, "atan2")
    _check_atan2_range(r, py, px)


ATAN2_BOXES = [  # (y, x): beside the cut, on it, on the quadrants' edges, with an edge through pi/2
    ((5e-324, 1.0), (-1e300, -1.0)), ((-1.0, -5e-324), (-1e300, -1.0)), ((0.0, 1.0), (-2.0, -1.0)),
    ((-1.0, -0.0), (-2.0, -1.0)), ((0.0, 0.0), (-3.0, -3.0)), ((-0.0, -0.0), (-3.0, -3.0)),
    ((-1.0, 1.0), (-2.0, 0.0)), ((-1.0, 1.0), (0.0, 2.0)), ((0.0, 1.0), (1.0, 2.0)), ((-1.0, 0.0), (1.0, 2.0)),
    ((1.0, 2.0), (-1.0, 1.0)), ((-2.0, -1.0), (-1.0, 1.0)), ((1.0, 1.0), (0.0, 0.0)), ((-1.0, -1.0), (-0.0, -0.0)),
    ((5e-324, 5e-324), (1.0, 2.0)), ((1e-300, 1e300), (-1e300, -1e-300)), ((-1e-300, -1e-300), (-1e300, -1e300)),
    ((1.0, INF), (1.0, INF)), ((1.0, 2.0), (-INF, -1.0)), ((-INF, -1.0), (-INF, INF)), ((-INF, INF), (1.0, INF)),
]


def test_atan2_beside_and_on_the_cut_and_on_the_axes():
    py, px = [b[0] for b in ATAN2_BOXES], [b[1] for b in ATAN2_BOXES]
    r = iv.atan2(to_interval(py), to_interval(px))
    ts = [0.0, 1.0, 0.5, 0.25, 0.999]
    for i, ((yl, yh), (xl, xh)) in enumerate(ATAN2_BOXES):
        ys = [min(max(v, -1e300), 1e300) for v in inside_points(max(yl, -1e300), min(yh, 1e300), ts)]
        xs = [min(max(v, -1e300), 1e300) for v in inside_points(max(xl, -1e300), min(xh, 1e300), ts)]
        for y in ys:
            for x in xs:
                assert_encloses(r, i, _atan2(y, x), f"atan2({y!r}, {x!r}) on [{yl}, {yh}] x [{xl}, {xh}]")
    _check_atan2_range(r, py, px)
    # the tight cases: beside the cut from above up to pi (its float above), never beyond
    assert float(r.hi[0]) == PI_UP and float(r.lo[0]) > 0 and float(r.lo[1]) == -PI_UP and float(r.hi[1]) < 0
    assert -1e-299 < float(r.lo[14]) <= 0 < float(r.hi[14]) < 1e-299  # atan2(5e-324, x) for x in [1, 2]: a subnormal


def test_atan2_is_elementwise_on_any_shape():
    gen = torch.Generator().manual_seed(0)
    lo_y, lo_x = torch.randn(3, 4, 2, generator=gen, dtype=F64), torch.randn(3, 4, 2, generator=gen, dtype=F64)
    y, x = Interval(lo_y, lo_y + 0.1), Interval(lo_x, lo_x + 0.1)
    r = iv.atan2(y, x)
    flat = iv.atan2(Interval(y.lo.flatten(), y.hi.flatten()), Interval(x.lo.flatten(), x.hi.flatten()))
    assert r.lo.shape == (3, 4, 2)
    assert torch.equal(r.lo.flatten(), flat.lo) and torch.equal(r.hi.flatten(), flat.hi)


def _sinh(x):
    try:
        return math.sinh(x)
    except OverflowError:
        return math.copysign(INF, x)


def _cosh(x):
    try:
        return math.cosh(x)
    except OverflowError:
        return INF


@SETTINGS
@given(st.one_of(scalar_intervals(-50.0, 50.0), scalar_intervals(-720.0, 720.0, specials=(0.0, 710.0, -710.0))),
       fractions01())
def test_sinh_cosh(pairs, ts):
    check_unary(iv.sinh, pairs, ts, _sinh, "sinh")
    r = check_unary(iv.cosh, pairs, ts, _cosh, "cosh")
    assert bool((r.lo >= 1).all())


@SETTINGS
@given(scalar_intervals(-1e3, 1e3), fractions01())
def test_fabs_sign(pairs, ts):
    check_unary(iv.fabs, pairs, ts, lambda x: abs(exact(x)), "fabs")
    check_unary(iv.sign, pairs, ts, lambda x: float((x > 0) - (x < 0)), "sign")


# --------------------------------------------------------------- sin, cos and tan


@st.composite
def trig_intervals(draw):
    """Random, wide, and tight around the critical points j*pi/2 (|x| up to 1e3)."""
    kind = draw(st.sampled_from(("random", "critical", "just_off", "wide", "tiny")))
    if kind == "random":
        a = draw(fin(-1e3, 1e3))
        return a, a + draw(fin(0.0, 7.0))
    if kind == "wide":
        a = draw(fin(-1e3, 1e3))
        return a, a + draw(st.one_of(fin(2 * PI - 1e-6, 30.0), st.just(2 * PI)))
    j = draw(st.integers(-636, 636))
    c = j * (PI / 2)
    if kind == "critical":  # contains the critical point (or touches it)
        return c - draw(st.one_of(st.just(0.0), fin(0.0, 0.5))), c + draw(st.one_of(st.just(0.0), fin(0.0, 0.5)))
    if kind == "just_off":  # ends just before or starts just after the critical point
        d = draw(st.sampled_from((1e-12, 1e-10, 1e-8, 1e-6))) * (1 + abs(c))
        w = draw(fin(0.0, 1.0))
        return (c + d, c + d + w) if draw(st.booleans()) else (c - d - w, c - d)
    a = c + draw(fin(-1e-3, 1e-3))
    return a, a


def _critical_points(lo, hi):
    """Floats near j*pi/2 inside [lo, hi]: where sin and cos reach +-1."""
    out = []
    for j in range(math.floor(lo / (PI / 2)) - 1, math.ceil(hi / (PI / 2)) + 2):
        c = j * (PI / 2)
        if lo <= c <= hi:
            out.append(c)
    return out


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(trig_intervals(), min_size=1, max_size=5), fractions01(6))
def test_sin_cos(pairs, ts):
    for rule, fn, name in ((iv.sin, math.sin, "sin"), (iv.cos, math.cos, "cos")):
        r = rule(to_interval(pairs))
        for i, (lo, hi) in enumerate(pairs):
            assert -1.0 <= float(r.lo[i]) <= float(r.hi[i]) <= 1.0
            for p in inside_points(lo, hi, ts) + _critical_points(lo, hi):
                assert_encloses(r, i, fn(p), f"{name}({p!r}) on [{lo!r}, {hi!r}]")
            if hi - lo >= 2 * PI:
                assert float(r.lo[i]) == -1.0 and float(r.hi[i]) == 1.0


def test_sin_cos_extrema_exactly_at_critical_points():
    # [pi/2 - 1e-9, pi/2 + 1e-9]: sin reaches 1 inside, although both endpoint values are below 1.
    for j in (-401, -3, 1, 5, 317):
        c = j * PI / 2
        a = Interval(T([c - 1e-9 * (1 + abs(c))]), T([c + 1e-9 * (1 + abs(c))]))
        s, co = iv.sin(a), iv.cos(a)
        if j % 2:  # sin is +-1 there
            assert (float(s.hi[0]) == 1.0) if j % 4 in (1,) else (float(s.lo[0]) == -1.0)
        else:
            assert (float(co.hi[0]) == 1.0) if j % 4 == 0 else (float(co.lo[0]) == -1.0)


def test_sin_cos_huge_and_infinite_arguments():
    a = Interval(T([1e9, -INF, 3.0]), T([1e9 + 1e-3, 0.0, INF]))
    for rule in (iv.sin, iv.cos):
        r = rule(a)
        assert bool((r.lo == -1).all()) and bool((r.hi == 1).all())


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_tan_between_poles(data):
    n = data.draw(st.integers(1, 4))
    pairs = []
    for _ in range(n):
        j = data.draw(st.integers(-300, 300))
        c = j * PI
        lo = c - data.draw(fin(0.0, PI / 2 - 1e-6))
        hi = c + data.draw(fin(0.0, PI / 2 - 1e-6))
        if data.draw(st.booleans()):
            lo = hi = data.draw(st.sampled_from((lo, hi)))
        pairs.append((lo, min(hi, max(lo, hi))))
    r = check_unary(iv.tan, pairs, data.draw(fractions01(5)), math.tan, "tan")
    assert bool(torch.isfinite(r.lo).all()) and bool(torch.isfinite(r.hi).all())


@SETTINGS
@given(st.data())
def test_tan_containing_pole_is_infinite(data):
    n = data.draw(st.integers(1, 4))
    pairs = []
    for _ in range(n):
        j = data.draw(st.integers(-300, 300))
        p = PI / 2 + j * PI
        pairs.append((p - data.draw(fin(1e-9, 1.0)), p + data.draw(fin(1e-9, 1.0))))
    if data.draw(st.booleans()):
        a = data.draw(fin(-1e3, 1e3))
        pairs.append((a, a + data.draw(fin(PI, 10.0))))  # at least a period: contains a pole
    r = iv.tan(to_interval(pairs))
    assert bool((r.lo == -INF).all()) and bool((r.hi == INF).all()), (pairs, r)


# ------------------------------------------------- the activation of the controller


def exact_sigma(s: float, alpha: float) -> float:
    """alpha s + (1 - alpha) log(1 + e^s), evaluated stably."""
    return alpha * s + (1.0 - alpha) * (max(s, 0.0) + math.log1p(math.exp(-abs(s))))


def exact_slope(s: float, alpha: float) -> float:
    return alpha + (1.0 - alpha) / (1.0 + math.exp(-s))


@SETTINGS
@given(scalar_intervals(-60.0, 60.0, specials=(0.0, 20.0, 19.99, 20.01)), fractions01(), fin(0.05, 0.95))
def test_activation_exact_sigma(pairs, ts, alpha):
    check_unary(lambda a: act.activation(a, alpha), pairs, ts, lambda s: exact_sigma(s, alpha), "sigma")


@SETTINGS
@given(scalar_intervals(-60.0, 60.0), fractions01(), fin(0.05, 0.95))
def test_activation_encloses_implemented_sigma(pairs, ts, alpha):
    # the function the controller evaluates (nets.Controller uses interval.leaky_softplus)
    check_unary(lambda a: act.activation(a, alpha), pairs, ts,
                lambda s: float(act.leaky_softplus(T(s), alpha)), "leaky_softplus")


@pytest.mark.parametrize("s", [20.5, 25.0, 30.0])
def test_activation_exact_sigma_above_softplus_threshold(s):
    # torch.nn.functional.softplus returns s itself for s > 20 (its threshold): 2e-9 off sigma
    alpha = 0.3
    r = act.activation(Interval(T([s]), T([s])), alpha)
    assert_encloses(r, 0, exact_sigma(s, alpha), "sigma")


@SETTINGS
@given(scalar_intervals(-60.0, 60.0), fractions01(), fin(0.05, 0.95))
def test_activation_slope(pairs, ts, alpha):
    r = check_unary(lambda a: act.activation_slope(a, alpha), pairs, ts, lambda s: exact_slope(s, alpha), "sigma'")
    assert bool((r.lo >= alpha).all()) and bool((r.hi <= 1.0).all())


@pytest.mark.parametrize("alpha", [0.3, 0.5, 0.9])
def test_activation_encloses_sigma_at_its_root(alpha):
    # sigma(s) = alpha s + (1 - alpha) log(1 + e^s) cancels near its negative root: the
    # round-off is relative to the terms, not to |sigma|, so a |sigma| REL margin would miss
    import numpy as np
    L = np.longdouble

    def sig(x):
        x = L(x)
        return L(alpha) * x + (L(1) - L(alpha)) * np.log1p(np.exp(x))

    lo, hi = -50.0, -1e-9
    for _ in range(200):  # bisection for the root in float64
        mid = 0.5 * (lo + hi)
        if sig(mid) < 0:
            lo = mid
        else:
            hi = mid
    pts = [lo, hi] + [float(np.nextafter(lo, -np.inf)), float(np.nextafter(hi, np.inf))]
    r = act.activation(Interval(T(pts), T(pts)), alpha)
    for i, p in enumerate(pts):
        v = sig(p)
        assert L(float(r.lo[i])) <= v <= L(float(r.hi[i])), (p, float(v), float(r.lo[i]), float(r.hi[i]))


def exact_curvature(s: float, alpha: float) -> float:
    q = 1.0 / (1.0 + math.exp(-s))
    return (1.0 - alpha) * q * (1.0 - q)


@SETTINGS
@given(st.lists(fin(-40.0, 40.0), min_size=2, max_size=9), fractions01(), fin(0.0, 0.95))
def test_activation_pieces_enclose_each_piece(grid, ts, alpha):
    t = T(sorted(grid))
    for rule, exact in ((activation_slope_pieces, exact_slope), (activation_curvature_pieces, exact_curvature)):
        lo, hi = rule(t, alpha)
        assert lo.shape == (len(grid) - 1,)
        for i in range(len(grid) - 1):
            for p in inside_points(float(t[i]), float(t[i + 1]), ts):
                v = exact(p, alpha)
                assert float(lo[i]) <= v <= float(hi[i]), (rule.__name__, p, float(lo[i]), float(hi[i]))


# ----------------------------------------------------------------- matrix products


@st.composite
def interval_matrices(draw, shape, lo=-10.0, hi=10.0):
    k = 1
    for s in shape:
        k *= s
    pairs = draw(scalar_intervals(lo, hi, size=k))
    return Interval(T([p[0] for p in pairs]).reshape(shape), T([p[1] for p in pairs]).reshape(shape))


@st.composite
def point_matrices(draw, shape, lo=-10.0, hi=10.0):
    k = 1
    for s in shape:
        k *= s
    vals = draw(st.lists(st.one_of(fin(lo, hi), st.just(0.0)), min_size=k, max_size=k))
    return T(vals).reshape(shape)


def sample_matrices(A: Interval, ts_seed: int, count: int = 6) -> list[torch.Tensor]:
    """Matrices inside A: the two corners and random interior points."""
    g = torch.Generator().manual_seed(ts_seed)
    out = [A.lo.clone(), A.hi.clone()]
    for _ in range(count):
        t = torch.rand(A.lo.shape, generator=g, dtype=F64)
        t = torch.where(torch.rand(A.lo.shape, generator=g, dtype=F64) < 0.3, t.round(), t)  # some corners
        out.append(torch.minimum(torch.maximum(A.lo + t * (A.hi - A.lo), A.lo), A.hi))
    return out


def exact_matmul(X: torch.Tensor, Y: torch.Tensor):
    """Exact rational product of the last two dimensions (batch dims broadcast by the caller)."""
    n, k = X.shape[-2:]
    p = Y.shape[-1]
    return [[sum((exact(float(X[i, l])) * exact(float(Y[l, j])) for l in range(k)), Fraction(0)) for j in range(p)]
            for i in range(n)]


def assert_matrix_encloses(r: Interval, vals, what):
    for i, row in enumerate(vals):
        for j, v in enumerate(row):
            assert_encloses(r, (i, j), v, f"{what}[{i},{j}]")


dims = st.integers(1, 3)


@SETTINGS
@given(st.data(), dims, dims, dims, st.integers(0, 2**31))
def test_matmul_point_func1(data, n, k, p, seed):
    W = data.draw(point_matrices((n, k)))
    Q = data.draw(interval_matrices((k, p)))
    r = iv.matmul_point(W, Q)
    assert r.lo.shape == (n, p)
    for Qs in sample_matrices(Q, seed):
        assert_matrix_encloses(r, exact_matmul(W, Qs), "W Q")


@SETTINGS
@given(st.data(), dims, dims, dims, st.integers(0, 2**31))
def test_matmul_point_batched(data, n, k, p, seed):
    W = data.draw(point_matrices((n, k)))
    Q = data.draw(interval_matrices((2, k, p)))
    r = iv.matmul_point(W, Q)
    assert r.lo.shape == (2, n, p)
    for b in range(2):
        for Qs in sample_matrices(Q[b], seed + b, 3):
            assert_matrix_encloses(r[b], exact_matmul(W, Qs), f"W Q[{b}]")


@SETTINGS
@given(st.data(), dims, dims, dims, st.integers(0, 2**31))
def test_matmul_point_right(data, n, k, p, seed):
    Q = data.draw(interval_matrices((n, k)))
    W = data.draw(point_matrices((k, p)))
    r = iv.matmul_point_right(Q, W)
    assert r.lo.shape == (n, p)
    for Qs in sample_matrices(Q, seed):
        assert_matrix_encloses(r, exact_matmul(Qs, W), "Q W")


def test_matmul_point_infinite_bounds_zero_weights():
    # Row 2 of Q is the whole line; a zero weight on it contributes 0 (0 * inf = 0), not NaN.
    Q = Interval(T([[0.0, -1.0], [-INF, -INF]]), T([[1.0, 2.0], [INF, INF]]))
    W = T([[2.0, 0.0], [-3.0, 0.0]])
    r = iv.matmul_point(W, Q)
    assert bool(torch.isfinite(r.lo).all()) and bool(torch.isfinite(r.hi).all()), r
    for Qs in [T([[0.0, -1.0], [5.0, -7.0]]), T([[1.0, 2.0], [-1e300, 1e300]])]:
        assert_matrix_encloses(r, exact_matmul(W, Qs), "W Q")
    # a nonzero weight on the infinite row: infinite on that side, never NaN
    r2 = iv.matmul_point(T([[1.0, 1.0]]), Q)
    assert not bool(torch.isnan(r2.lo).any() or torch.isnan(r2.hi).any())
    assert float(r2.lo[0, 0]) == -INF and float(r2.hi[0, 0]) == INF
    # the transposed rule too
    r3 = iv.matmul_point_right(Interval(Q.lo.T, Q.hi.T), W.T)
    assert bool(torch.isfinite(r3.lo).all()) and bool(torch.isfinite(r3.hi).all())


@SETTINGS
@given(st.data(), dims, dims, st.integers(0, 2**31))
def test_slope_diag_func2_scalar(data, n, p, seed):
    a = data.draw(fin(0.01, 2.0))
    b = a + data.draw(st.one_of(st.just(0.0), fin(0.0, 2.0)))
    P = data.draw(interval_matrices((n, p)))
    r = iv.slope_diag(a, b, P)
    g = torch.Generator().manual_seed(seed)
    for Ps in sample_matrices(P, seed):
        for js in ([a] * n, [b] * n, [a + float(torch.rand(1, generator=g, dtype=F64)) * (b - a) for _ in range(n)]):
            js = [min(max(j, a), b) for j in js]
            vals = [[exact(js[i]) * exact(float(Ps[i, j])) for j in range(p)] for i in range(n)]
            assert_matrix_encloses(r, vals, "diag(j) P")


@SETTINGS
@given(st.data(), dims, dims, st.integers(0, 2**31))
def test_slope_diag_func2_per_row(data, n, p, seed):
    a = [data.draw(fin(0.01, 2.0)) for _ in range(n)]
    b = [ai + data.draw(st.one_of(st.just(0.0), fin(0.0, 2.0))) for ai in a]
    P = data.draw(interval_matrices((n, p)))
    r = iv.slope_diag(T(a), T(b), P)
    assert r.lo.shape == (n, p)
    g = torch.Generator().manual_seed(seed)
    for Ps in sample_matrices(P, seed):
        for choice in ("a", "b", "mix"):
            js = []
            for i in range(n):
                t = {"a": 0.0, "b": 1.0}.get(choice, float(torch.rand(1, generator=g, dtype=F64)))
                js.append(min(max(a[i] + t * (b[i] - a[i]), a[i]), b[i]))
            vals = [[exact(js[i]) * exact(float(Ps[i, j])) for j in range(p)] for i in range(n)]
            assert_matrix_encloses(r, vals, "diag(j) P")


def test_slope_diag_batched_per_row():
    # per-row slopes with a batch dimension: a, b of shape (B, n), P of shape (B, n, p)
    a, b = T([[0.3, 0.5], [0.2, 0.9]]), T([[1.0, 0.5], [0.4, 1.0]])
    P = Interval(T([[[-1.0, 2.0], [-3.0, -2.0]], [[1.0, -1.0], [0.0, -4.0]]]),
                 T([[[1.0, 3.0], [-1.0, 4.0]], [[2.0, 1.0], [0.0, -2.0]]]))
    r = iv.slope_diag(a, b, P)
    for bi in range(2):
        for Ps in (P.lo[bi], P.hi[bi]):
            for js in (a[bi], b[bi]):
                vals = [[exact(float(js[i])) * exact(float(Ps[i, j])) for j in range(2)] for i in range(2)]
                assert_matrix_encloses(r[bi], vals, "diag(j) P")


@SETTINGS
@given(st.data(), dims, dims, dims, st.integers(0, 2**31))
def test_matmul_func3_corrected(data, n, k, p, seed):
    A = data.draw(interval_matrices((n, k)))
    B = data.draw(interval_matrices((k, p)))
    r = iv.matmul(A, B)
    assert r.lo.shape == (n, p)
    As, Bs = sample_matrices(A, seed, 4), sample_matrices(B, seed + 1, 4)
    for X in As:
        for Y in Bs:
            assert_matrix_encloses(r, exact_matmul(X, Y), "A B")


@SETTINGS
@given(st.data(), st.integers(0, 2**31))
@pytest.mark.slow
def test_matmul_func3_batched(data, seed):
    A = data.draw(interval_matrices((2, 2, 3)))
    B = data.draw(interval_matrices((2, 3, 2)))
    r = iv.matmul(A, B)
    assert r.lo.shape == (2, 2, 2)
    for b in range(2):
        for X in sample_matrices(A[b], seed, 3):
            for Y in sample_matrices(B[b], seed + 7, 3):
                assert_matrix_encloses(r[b], exact_matmul(X, Y), f"A B[{b}]")


def func3_paper(A: Interval, B: Interval) -> Interval:
    """The paper's Func3 exactly as printed (for tests and the errata note only).

    Its 'else' branch takes min{w- p+, w+ p-} and max{w+ p+, w- p-}, which is wrong
    when, e.g., w in [-2, -1] and p in [1, 3]: the true maximum -1 = w+ p- is missed.
    """
    wl, wu = A.lo.unsqueeze(-1), A.hi.unsqueeze(-1)
    pl, pu = B.lo.unsqueeze(-3), B.hi.unsqueeze(-3)
    both_pos = (wl >= 0) & (pl >= 0)
    both_neg = (wu <= 0) & (pu <= 0)
    lo = torch.where(both_pos, wl * pl, torch.where(both_neg, wu * pu, torch.minimum(wl * pu, wu * pl)))
    hi = torch.where(both_pos, wu * pu, torch.where(both_neg, wl * pl, torch.maximum(wu * pu, wl * pl)))
    return Interval(lo.sum(-2), hi.sum(-2))


def test_func3_paper_is_unsound_in_the_else_branch():
    # THEORY.md section 3: w in [-2, -1], p in [1, 3]; the product w p ranges over [-6, -1].
    A = Interval(T([[-2.0]]), T([[-1.0]]))
    B = Interval(T([[1.0]]), T([[3.0]]))
    paper = func3_paper(A, B)
    true_product = (-1.0) * 1.0  # w+ p-, attained
    assert float(paper.hi[0, 0]) == -2.0
    assert not (float(paper.lo[0, 0]) <= true_product <= float(paper.hi[0, 0]))  # the paper excludes it
    fixed = iv.matmul(A, B)
    assert float(fixed.lo[0, 0]) <= -6.0 and float(fixed.hi[0, 0]) >= true_product
    assert float(fixed.hi[0, 0]) == pytest.approx(-1.0, abs=1e-12)  # and is tight
    assert float(fixed.lo[0, 0]) == pytest.approx(-6.0, abs=1e-12)


@SETTINGS
@given(st.data(), dims, st.integers(0, 2**31))
def test_sym(data, n, seed):
    A = data.draw(interval_matrices((n, n)))
    r = iv.sym(A)
    for X in sample_matrices(A, seed):
        vals = [[exact(float(X[i, j])) + exact(float(X[j, i])) for j in range(n)] for i in range(n)]
        assert_matrix_encloses(r, vals, "A + A^T")
    # the enclosure of a symmetric quantity is symmetric
    assert torch.equal(r.lo, r.lo.T) and torch.equal(r.hi, r.hi.T)
