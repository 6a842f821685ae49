"""Eight float64 lanes as one value in compiled code: kernels written for numpy arrays run eight rows at once.

A kernel written on "arrays or floats" (the style of :mod:`chained_env.model` and the experts: ``+ - * /``,
comparisons, ``& |`` on masks, ``np.abs``/``np.sign``/``np.minimum``/``np.maximum``/``np.isfinite`` and
two-way selects) has a third meaning here: called in compiled code with :data:`f64x8` values, every
operation acts on eight rows at once, as one LLVM ``<8 x double>`` operation (two AVX2 instructions on
x86-64, one with AVX-512). Each lane gets the same IEEE operations in the same order as a float would,
so the eight results are bitwise the scalar (and numpy) ones; a kernel's early exits (``if all rows are
done``) become "if all eight lanes are done" (:func:`all_lanes`), which leaves each row's result
unchanged when its finished iterates are frozen by a select, as the experts' solves do.

Why: the implicit expert's Newton solves are a chain of dependent divisions and square roots per row,
with data-dependent exits, which LLVM's loop vectoriser declines; written once on arrays and run here on
lanes, the compiled law does eight rows per pass. Eight, not four: a chain of dependent operations
waits on each one's latency, and two independent AVX2 halves per operation fill those waits (about
15% less time than four lanes on this project's 2-core machine at ``N = 4096``; sixteen were slower,
see docs/speed.md).

Scalars mix with lanes (broadcast to all eight); a float or int unifies with :data:`f64x8` (and a
boolean with :data:`mask8`), so ``a if flag else b`` with one lane value and one float compiles.
Only for compiled code: importing this module needs numba, and its types mean nothing to numpy.
"""

from __future__ import annotations

import operator

import numpy as np
from llvmlite import ir
from numba.core import cgutils, types
from numba.core.imputils import lower_cast
from numba.extending import intrinsic, models, overload, register_model

__all__ = [
    "WIDTH", "F64x8", "Mask8", "all_lanes", "any_lane", "cbrt_split", "f64x8", "falses_like", "lane", "mask8",
    "pack", "pack_mask", "select", "zeros_like",
]

WIDTH = 8  # lanes per value

_F64 = ir.DoubleType()
_VT = ir.VectorType(_F64, WIDTH)
_MT = ir.VectorType(ir.IntType(1), WIDTH)
_I32 = ir.IntType(32)


class F64x8(types.Type):
    """Eight float64 lanes (LLVM ``<8 x double>``)."""

    def __init__(self):
        super().__init__(name="F64x8")

    def unify(self, typingctx, other):
        if isinstance(other, (types.Float, types.Integer)) and not isinstance(other, types.Boolean):
            return self
        return None


class Mask8(types.Type):
    """Eight booleans, one per lane (LLVM ``<8 x i1>``): what comparing :data:`f64x8` values gives."""

    def __init__(self):
        super().__init__(name="Mask8")

    def unify(self, typingctx, other):
        return self if isinstance(other, types.Boolean) else None


f64x8 = F64x8()
mask8 = Mask8()


@register_model(F64x8)
class _LanesModel(models.PrimitiveModel):
    def __init__(self, dmm, fe_type):
        super().__init__(dmm, fe_type, _VT)


@register_model(Mask8)
class _MaskModel(models.PrimitiveModel):
    def __init__(self, dmm, fe_type):
        super().__init__(dmm, fe_type, _MT)


def _is_lanes(t) -> bool:
    return isinstance(t, F64x8)


def _is_mask(t) -> bool:
    return isinstance(t, Mask8)


def _is_number(t) -> bool:
    return isinstance(t, (types.Float, types.Integer)) and not isinstance(t, types.Boolean)


def _to_f64(builder, val, ty):
    """A float or int scalar as an LLVM double (exact for float32; ints as numba casts them)."""
    if isinstance(ty, types.Integer):
        return builder.sitofp(val, _F64) if ty.signed else builder.uitofp(val, _F64)
    return val if val.type == _F64 else builder.fpext(val, _F64)


def _broadcast(builder, val, vtype):
    v = builder.insert_element(ir.Constant(vtype, ir.Undefined), val, ir.Constant(_I32, 0))
    return builder.shuffle_vector(v, ir.Constant(vtype, ir.Undefined), ir.Constant(ir.VectorType(_I32, WIDTH), [0] * WIDTH))


def _lanes_of(builder, val, ty):
    """``val`` (lanes, or a scalar number broadcast to them) as ``<8 x double>``."""
    return val if _is_lanes(ty) else _broadcast(builder, _to_f64(builder, val, ty), _VT)


def _mask_of(builder, val):
    """``val`` (a mask, or a boolean broadcast to it) as ``<8 x i1>``."""
    if val.type == _MT:
        return val
    if val.type != ir.IntType(1):
        val = builder.icmp_unsigned("!=", val, ir.Constant(val.type, 0))
    return _broadcast(builder, val, _MT)


@lower_cast(types.Float, F64x8)
@lower_cast(types.Integer, F64x8)
def _cast_number(context, builder, fromty, toty, val):
    return _lanes_of(builder, val, fromty)


@lower_cast(types.Boolean, Mask8)
def _cast_bool(context, builder, fromty, toty, val):
    return _mask_of(builder, val)


def _lanes_operands(a, b) -> bool:
    return (_is_lanes(a) and (_is_lanes(b) or _is_number(b))) or (_is_number(a) and _is_lanes(b))


def _mask_operands(a, b) -> bool:
    return (_is_mask(a) and (_is_mask(b) or isinstance(b, types.Boolean))) or (isinstance(a, types.Boolean) and _is_mask(b))


def _binary(emit, result):
    """An intrinsic ``(a, b) -> result`` whose two operands are broadcast to lanes first."""

    @intrinsic
    def op(typingctx, a, b):
        def codegen(context, builder, sig, args):
            x = _lanes_of(builder, args[0], sig.args[0])
            y = _lanes_of(builder, args[1], sig.args[1])
            return emit(builder, x, y)

        return result(a, b), codegen

    return op


def _register(fn, op, accepts):
    """``fn(a, b)`` (an operator or a numpy function) on lanes, through the intrinsic ``op``."""

    def typer(a, b):
        return (lambda a, b: op(a, b)) if accepts(a, b) else None

    overload(fn)(typer)


def _unary(fn, op, accepts=_is_lanes):
    def typer(a):
        return (lambda a: op(a)) if accepts(a) else None

    overload(fn)(typer)


# -- arithmetic and comparisons (IEEE, no fast-math: each lane as the float operation) ----------------------
for _fn, _name in ((operator.add, "fadd"), (operator.sub, "fsub"), (operator.mul, "fmul"), (operator.truediv, "fdiv")):
    _register(_fn, _binary(lambda b, x, y, _n=_name: getattr(b, _n)(x, y), f64x8), _lanes_operands)

# numba's float comparisons are the ordered ones (false with a NaN operand), as here
for _fn, _cmp in ((operator.lt, "<"), (operator.le, "<="), (operator.gt, ">"), (operator.ge, ">="), (operator.eq, "==")):
    _register(_fn, _binary(lambda b, x, y, _c=_cmp: b.fcmp_ordered(_c, x, y), mask8), _lanes_operands)


def _mask_binary(name):
    @intrinsic
    def op(typingctx, a, b):
        def codegen(context, builder, sig, args):
            return getattr(builder, name)(_mask_of(builder, args[0]), _mask_of(builder, args[1]))

        return mask8(a, b), codegen

    return op


_register(operator.and_, _mask_binary("and_"), _mask_operands)
_register(operator.or_, _mask_binary("or_"), _mask_operands)


@intrinsic
def _neg(typingctx, a):
    return f64x8(a), lambda context, builder, sig, args: builder.fneg(args[0])


@intrinsic
def _invert(typingctx, m):
    return mask8(m), lambda context, builder, sig, args: builder.not_(args[0])


_unary(operator.neg, _neg)
_unary(operator.invert, _invert, _is_mask)


def _llvm_unary(name):
    @intrinsic
    def op(typingctx, a):
        def codegen(context, builder, sig, args):
            fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_VT, [_VT]), f"{name}.v{WIDTH}f64")
            return builder.call(fn, args)

        return f64x8(a), codegen

    return op


_unary(np.abs, _llvm_unary("llvm.fabs"))
_unary(np.sqrt, _llvm_unary("llvm.sqrt"))  # correctly rounded, as libm's and numpy's


def _sign(builder, x):
    """numba's ``np.sign`` of a float: 1 if x > 0, -1 if x < 0, else x itself (zeros keep their sign, NaN stays)."""
    zero = ir.Constant(_VT, [0.0] * WIDTH)
    r = builder.select(builder.fcmp_ordered("<", x, zero), ir.Constant(_VT, [-1.0] * WIDTH), x)
    return builder.select(builder.fcmp_ordered(">", x, zero), ir.Constant(_VT, [1.0] * WIDTH), r)


@intrinsic
def _sign_op(typingctx, a):
    return f64x8(a), lambda context, builder, sig, args: _sign(builder, args[0])


_unary(np.sign, _sign_op)


def _min_max(cmp):
    """numba's ``np.minimum``/``np.maximum`` of floats: a NaN operand is returned (the first if both),
    else the first where ``a cmp b`` holds, else the second. numba writes it as three compares and
    three selects; the first operand is the result exactly when ``a cmp b`` (ordered: false with a
    NaN) or ``a`` is NaN, which is two compares and one select."""

    def emit(builder, x, y):
        take_x = builder.or_(builder.fcmp_ordered(cmp, x, y), builder.fcmp_unordered("uno", x, x))
        return builder.select(take_x, x, y)

    return _binary(emit, f64x8)


_register(np.minimum, _min_max("<="), _lanes_operands)
_register(np.maximum, _min_max(">="), _lanes_operands)


@intrinsic
def _isfinite(typingctx, a):
    def codegen(context, builder, sig, args):
        d = builder.fsub(args[0], args[0])  # numba's test: x - x is not NaN
        return builder.fcmp_ordered("ord", d, d)

    return mask8(a), codegen


_unary(np.isfinite, _isfinite)


# -- selects, reductions, making and taking lanes ---------------------------------------------------------
@intrinsic
def select(typingctx, cond, a, b):
    """``a`` where ``cond`` else ``b``, lane by lane (``cond`` a mask or a boolean; ``a``, ``b`` lanes or numbers)."""

    if not ((_is_mask(cond) or isinstance(cond, types.Boolean)) and all(_is_lanes(t) or _is_number(t) for t in (a, b))):
        return None

    def codegen(context, builder, sig, args):
        return builder.select(_mask_of(builder, args[0]), _lanes_of(builder, args[1], sig.args[1]),
                              _lanes_of(builder, args[2], sig.args[2]))

    return f64x8(cond, a, b), codegen


def _reduce(name):
    @intrinsic
    def op(typingctx, m):
        def codegen(context, builder, sig, args):
            fnty = ir.FunctionType(ir.IntType(1), [_MT])
            fn = cgutils.get_or_insert_function(builder.module, fnty, f"{name}.v{WIDTH}i1")
            return builder.call(fn, [_mask_of(builder, args[0])])

        return types.boolean(m), codegen

    return op


#: Whether any lane of a mask is true.
any_lane = _reduce("llvm.vector.reduce.or")
#: Whether every lane of a mask is true.
all_lanes = _reduce("llvm.vector.reduce.and")


@intrinsic
def zeros_like(typingctx, like):
    """``0.0`` in every lane."""
    return f64x8(like), lambda context, builder, sig, args: ir.Constant(_VT, [0.0] * WIDTH)


@intrinsic
def falses_like(typingctx, like):
    """``False`` in every lane."""
    return mask8(like), lambda context, builder, sig, args: ir.Constant(_MT, [0] * WIDTH)


@intrinsic
def pack(typingctx, a, b, c, d, e, f, g, h):
    """Eight numbers (float32 widened exactly) as lanes 0-7."""
    if not all(_is_number(t) for t in (a, b, c, d, e, f, g, h)):
        return None

    def codegen(context, builder, sig, args):
        v = ir.Constant(_VT, ir.Undefined)
        for k, (x, t) in enumerate(zip(args, sig.args)):
            v = builder.insert_element(v, _to_f64(builder, x, t), ir.Constant(_I32, k))
        return v

    return f64x8(a, b, c, d, e, f, g, h), codegen


@intrinsic
def pack_mask(typingctx, a, b, c, d, e, f, g, h):
    """Eight booleans as a mask."""
    if not all(isinstance(t, types.Boolean) for t in (a, b, c, d, e, f, g, h)):
        return None

    def codegen(context, builder, sig, args):
        v = ir.Constant(_MT, ir.Undefined)
        for k, x in enumerate(args):
            if x.type != ir.IntType(1):
                x = builder.icmp_unsigned("!=", x, ir.Constant(x.type, 0))
            v = builder.insert_element(v, x, ir.Constant(_I32, k))
        return v

    return mask8(a, b, c, d, e, f, g, h), codegen


@intrinsic
def lane(typingctx, v, k):
    """Lane ``k`` (0-7) of ``v``, a float64."""
    if not (_is_lanes(v) and isinstance(k, types.Integer)):
        return None

    def codegen(context, builder, sig, args):
        k = args[1] if args[1].type == _I32 else builder.trunc(args[1], _I32)
        return builder.extract_element(args[0], k)

    return types.float64(v, k), codegen


@intrinsic
def cbrt_split(typingctx, x):
    """The integer part of glibc's ``cbrt`` (sysdeps/ieee754/dbl-64/s_cbrt.c) on eight lanes:
    ``(xm, f, scale, special)`` with ``|x| = xm 2^xe`` (``frexp``: ``xm`` in [0.5, 1), subnormals
    normalised), ``xe = 3 q + rem`` (C's truncating division), ``f = 2^(rem/3)`` as glibc's constants,
    ``scale = 2^q`` exactly, and ``special`` the lanes where ``cbrt(x) = x + x`` (zeros, inf, NaN).
    The polynomial and the Halley step on these are float arithmetic (``baselines.implicit._cbrt``)."""
    if not _is_lanes(x):
        return None

    def codegen(context, builder, sig, args):
        i64 = ir.IntType(64)
        v64, v32 = ir.VectorType(i64, WIDTH), ir.VectorType(_I32, WIDTH)

        def f(c):
            return ir.Constant(_VT, [c] * WIDTH)

        def i(c, t=v64):
            return ir.Constant(t, [c] * WIDTH)

        fabs = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_VT, [_VT]), f"llvm.fabs.v{WIDTH}f64")
        a = builder.call(fabs, [args[0]])
        finite_nonzero = builder.and_(builder.fcmp_ordered(">", a, f(0.0)), builder.fcmp_ordered("<", a, f(float("inf"))))
        special = builder.not_(finite_nonzero)
        sub = builder.fcmp_ordered("<", a, f(2.2250738585072014e-308))
        a = builder.select(sub, builder.fmul(a, f(18014398509481984.0)), a)  # 2^54
        bits = builder.bitcast(a, v64)
        xe = builder.sub(builder.and_(builder.lshr(bits, i(52)), i(0x7FF)), i(1022))
        xe = builder.trunc(builder.sub(xe, builder.select(sub, i(54), i(0))), v32)
        xm = builder.bitcast(builder.or_(builder.and_(bits, i(0x000FFFFFFFFFFFFF)), i(1022 << 52)), _VT)
        q = builder.sdiv(xe, i(3, v32))
        rem = builder.srem(xe, i(3, v32))
        cbrt2, sqr_cbrt2 = 1.2599210498948731648, 1.5874010519681994748
        factor = f(1.0 / sqr_cbrt2)
        for r, c in ((-1, 1.0 / cbrt2), (0, 1.0), (1, cbrt2), (2, sqr_cbrt2)):
            factor = builder.select(builder.icmp_signed("==", rem, i(r, v32)), f(c), factor)
        scale = builder.bitcast(builder.shl(builder.add(builder.sext(q, v64), i(1023)), i(52)), _VT)
        return context.make_tuple(builder, sig.return_type, [xm, factor, scale, special])

    return types.Tuple([f64x8, f64x8, f64x8, mask8])(x), codegen
