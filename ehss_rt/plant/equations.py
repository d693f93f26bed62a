"""The plants' equations, written once, and the code generated from them.

Each model is three short templates in plain Python -- the valve input (front end, dead
band), the right-hand side (the paper's equations and the options) and the hard stops --
over named constants and states. From them come (compiled the first time a plant with that
set of options is built, then cached):

* the scalar RK4 step of :class:`~ehss_rt.plant.full.FullPlant` and
  :class:`~ehss_rt.plant.interval.IntervalPlant`: the four stages unrolled on plain floats,
  one function per combination of options, so the hot path carries no option branches;
* their ``derivatives()`` (the right-hand side alone, for reference solvers);
* the numpy forms the sweep's batch engine (:mod:`ehss_rt.sweep.batch`) runs over one array
  per state, a data-dependent ``if`` becoming ``np.where``.

So a change to a plant's equations is one edit here (tests/plant/test_equations.py makes one
and sees it in the scalar step, in ``derivatives()`` and in the batch). Template rules: an
``if`` on an upper-case name is an option, resolved when the code is generated; any other
``if`` assigns the same names in both branches; ``d_<state>`` is a state's derivative;
``abs``, ``sqrt`` and ``clip(x, lo, hi)`` work on floats and arrays; in the stops,
``a, b = stop(a, b, lo, hi)`` clamps position ``a`` and drops its velocity ``b`` into the stop.
"""

from __future__ import annotations

import ast
import copy
import math
import textwrap
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np

# The DHZO reference input range: i_ref = i_fs * u / 10 V, saturating at +/-10 V.
AMP_INPUT_LIMIT_V = 10.0
#: Coulomb friction f_c sign(v) is smoothed as f_c v / (|v| + COULOMB_V_MPS): a sign function
#: would make the load equation discontinuous at rest, which a fixed-step RK4 cannot
#: integrate. At 5 mm/s the force is half f_c, at 50 mm/s (a slow move) 91 %.
COULOMB_V_MPS = 0.005


@dataclass(frozen=True)
class Model:
    states: tuple[str, ...]  # template names, in the order of state()
    attributes: tuple[str, ...]  # the plant object's attribute for each state
    constants: tuple[str, ...]  # the names of the plant's _c tuple, in order
    inputs: str  # valve input -> u (coil) / iref (amplifier)
    rhs: str
    stops: str


FULL = Model(
    states=("i", "xs", "vs", "p1", "p2", "xl", "vl"),
    attributes=("i", "x_s", "x_s_dot", "p1", "p2", "position_m", "velocity_mps"),
    constants=("r1", "r2", "r", "inv_n2", "r1n2", "cf", "a5", "a6", "cq", "dp2reg", "ps",
               "beta", "aa", "ab", "v10", "v20", "bl", "inv_ml", "kamp", "inv_tau", "xsmax",
               "stroke", "beta2", "fcm", "udb"),
    inputs="""
if AMPLIFIER:
    u = clip(u, -AMP_INPUT_LIMIT_V, AMP_INPUT_LIMIT_V)  # the reference input's range
if DEAD_BAND:
    u = u - clip(u, -udb, udb)  # in the valve: nothing within +-udb, u less udb beyond
if AMPLIFIER:
    iref = kamp * u
""",
    rhs="""
rl = r2 - r1 * xs  # Eq. 2
rl2 = rl * rl
if AMPLIFIER:
    d_i = (iref - i) * inv_tau  # the valve electronics' current loop, a first-order lag
else:
    d_i = rl * inv_n2 * (u - i * r - i * r1n2 / rl2 * vs)  # Eq. 8
d_xs = vs
if TWO_SOLENOID:
    d_vs = cf * i * abs(i) / rl2 - a5 * vs - a6 * xs  # Eq. 12 with sign(i) i^2
else:
    d_vs = cf * i * i / rl2 - a5 * vs - a6 * xs  # Eq. 12 with Eq. 9's i^2
if xs >= 0.0:
    d1 = ps - p1  # supply -> chamber 1
    d2 = p2  # chamber 2 -> tank
else:
    d1 = p1  # chamber 1 -> tank (q1 < 0)
    d2 = ps - p2  # supply -> chamber 2 (q2 < 0)
q1 = cq * xs * d1 / sqrt(sqrt(d1 * d1 + dp2reg))  # regularised orifice law
q2 = cq * xs * d2 / sqrt(sqrt(d2 * d2 + dp2reg))
d_p1 = beta * (q1 - aa * vl) / (v10 + aa * xl)  # Eq. 13
d_p2 = beta2 * (ab * vl - q2) / (v20 - ab * xl)  # Eq. 14 (beta2 = -beta: Eq. 17 as printed)
d_xl = vl
d_vl = (aa * p1 - ab * p2 - bl * vl) * inv_ml  # Eq. 19-20
if FRICTION:
    d_vl -= fcm * vl / (abs(vl) + COULOMB_V_MPS)  # Coulomb friction (not the paper's)
""",
    stops="""
xs, vs = stop(xs, vs, -xsmax, xsmax)
xl, vl = stop(xl, vl, 0.0, stroke)
p1 = clip(p1, 0.0, ps)
p2 = clip(p2, 0.0, ps)
""",
)

INTERVAL = Model(
    states=("x1", "x2", "x3", "x4", "x5", "x6"),
    attributes=("i", "x_s", "x_s_dot", "dp", "position_m", "velocity_mps"),
    constants=("a1", "a2", "a3", "a4", "a5", "a6", "a7", "a8", "a9", "a10", "kamp", "inv_tau",
               "xsmax", "stroke", "dpmin", "dpmax"),
    inputs="""
if AMPLIFIER:
    u = clip(u, -AMP_INPUT_LIMIT_V, AMP_INPUT_LIMIT_V)  # the reference input's range
    iref = kamp * u
else:
    a1u = a1 * u
""",
    rhs="""
if AMPLIFIER:
    d_x1 = (iref - x1) * inv_tau  # the current loop's lag in place of 23a
else:
    d_x1 = a1u - a2 * x1 - a3 * x1 * x3  # 23a
d_x2 = x3  # 23b
if TWO_SOLENOID:
    d_x3 = a4 * x1 * abs(x1) - a5 * x3 - a6 * x2  # 23c, signed
else:
    d_x3 = a4 * x1 * x1 - a5 * x3 - a6 * x2  # 23c as printed
d_x4 = a7 * x2 - a8 * x6  # 23d
d_x5 = x6  # 23e
d_x6 = a9 * x4 - a10 * x6  # 23f
""",
    stops="""
x2, x3 = stop(x2, x3, -xsmax, xsmax)
x5, x6 = stop(x5, x6, 0.0, stroke)
x4 = clip(x4, dpmin, dpmax)
""",
)

OPTIONS = ("AMPLIFIER", "TWO_SOLENOID", "FRICTION", "DEAD_BAND")
_GLOBALS = {"AMP_INPUT_LIMIT_V": AMP_INPUT_LIMIT_V, "COULOMB_V_MPS": COULOMB_V_MPS}


# ---- template handling ------------------------------------------------------------------


def _parse(src: str) -> list[ast.stmt]:
    return ast.parse(textwrap.dedent(src)).body


def _specialise(body: list[ast.stmt], flags: dict[str, bool]) -> list[ast.stmt]:
    """Resolve the option ifs: an ``if NAME:`` whose NAME is a key of ``flags`` keeps only the
    branch the flag selects (``flags_of`` gives every one of :data:`OPTIONS`)."""
    out: list[ast.stmt] = []
    for s in body:
        if isinstance(s, ast.If) and isinstance(s.test, ast.Name) and s.test.id in flags:
            out += _specialise(s.body if flags[s.test.id] else s.orelse, flags)
        elif isinstance(s, ast.If):
            out.append(ast.If(s.test, _specialise(s.body, flags), _specialise(s.orelse, flags)))
        else:
            out.append(s)
    return out


class _Rename(ast.NodeTransformer):
    def __init__(self, names: dict[str, str]) -> None:
        self.names = names

    def visit_Name(self, node: ast.Name) -> ast.AST:
        new = self.names.get(node.id)
        return ast.Name(new, node.ctx) if new else node


def _rename(body: list[ast.stmt], names: dict[str, str]) -> list[ast.stmt]:
    return [_Rename(names).visit(copy.deepcopy(s)) for s in body]


def _names_read(body: list[ast.stmt]) -> set[str]:
    return {n.id for s in body for n in ast.walk(s)
            if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Load)}


def _targets(s: ast.stmt) -> list[str]:
    if isinstance(s, ast.Assign):
        return [n.id for t in s.targets for n in ast.walk(t) if isinstance(n, ast.Name)]
    if isinstance(s, ast.AugAssign) and isinstance(s.target, ast.Name):
        return [s.target.id]
    return []


def _src(body: list[ast.stmt], indent: str) -> str:
    if not body:
        return ""
    module = ast.fix_missing_locations(ast.Module(body=body, type_ignores=[]))
    return textwrap.indent(ast.unparse(module), indent)


# ---- scalar code --------------------------------------------------------------------------


class _ScalarClip(ast.NodeTransformer):
    """clip(x, lo, hi) in an expression -> (lo if x < lo else hi if x > hi else x)."""

    def visit_Call(self, node: ast.Call) -> ast.AST:
        self.generic_visit(node)
        if isinstance(node.func, ast.Name) and node.func.id == "clip":
            x, lo, hi = node.args
            return ast.IfExp(ast.Compare(x, [ast.Lt()], [lo]), lo,
                             ast.IfExp(ast.Compare(x, [ast.Gt()], [hi]), hi, x))
        return node


def _scalar_statements(body: list[ast.stmt]) -> list[ast.stmt]:
    """``x = clip(x, lo, hi)`` and ``a, b = stop(a, b, lo, hi)`` as if/elif blocks (what the
    hand-written steps did); any other clip as a conditional expression."""
    out: list[ast.stmt] = []
    for s in body:
        call = s.value if isinstance(s, ast.Assign) else None
        name = call.func.id if isinstance(call, ast.Call) and isinstance(
            call.func, ast.Name) else None
        if name == "clip" and ast.unparse(s.targets[0]) == ast.unparse(call.args[0]):
            x, lo, hi = (ast.unparse(a) for a in call.args)
            out += _parse(f"if {x} < {lo}:\n    {x} = {lo}\nelif {x} > {hi}:\n    {x} = {hi}")
        elif name == "stop":
            a, b, lo, hi = (ast.unparse(x) for x in call.args)
            out += _parse(f"if {a} > {hi}:\n    {a} = {hi}\n    if {b} > 0.0:\n"
                          f"        {b} = 0.0\nelif {a} < {lo}:\n    {a} = {lo}\n"
                          f"    if {b} < 0.0:\n        {b} = 0.0")
        else:
            out.append(_ScalarClip().visit(s))
    return out


def _stage(model: Model, rhs: list[ast.stmt], k: int, at: dict[str, str]
           ) -> tuple[list[ast.stmt], dict[str, str]]:
    """RK4 stage k: the right-hand side at the states named by ``at``; returns the code and
    each derivative's name. A derivative that is a plain copy of a stage value is not
    stored in the last stage (nothing overwrites that value before the combination)."""
    names = {**at, **{f"d_{s}": f"k{k}_{s}" for s in model.states}}
    body = _rename(rhs, names)
    result = {s: f"k{k}_{s}" for s in model.states}
    if k == 4:
        kept = []
        for s in body:
            target = _targets(s)
            if (isinstance(s, ast.Assign) and isinstance(s.value, ast.Name)
                    and len(target) == 1 and target[0].startswith("k4_")
                    and not any(target[0] in _targets(t) for t in body if t is not s)):
                result[target[0][3:]] = s.value.id
            else:
                kept.append(s)
        body = kept
    return body, result


def scalar_source(model: Model, flags: dict[str, bool]) -> str:
    """The source of ``step(self, valve_volts, dt_s)`` and ``derivatives(self, state, u)``."""
    # The module's constants as locals of the step (a local is read faster than a global).
    local = {name: f"_{name.lower()}" for name in _GLOBALS
             if name in _names_read(_parse(model.rhs))}
    rhs = _rename(_specialise(_parse(model.rhs), flags), local)
    inputs = _scalar_statements(_specialise(_parse(model.inputs), flags))
    stops = _scalar_statements(_specialise(_parse(model.stops), flags))
    consts = ", ".join(model.constants)
    read = _names_read(rhs)
    lines = ["def step(self, valve_volts, dt_s):",
             "    if not dt_s > 0.0:", "        return",
             "    nsub = int(dt_s * self._inv_h_max - 1e-06) + 1",
             "    h = dt_s / nsub", "    hh = 0.5 * h", "    h6 = h / 6.0",
             f"    ({consts},) = self._c", "    sqrt = math.sqrt", "    u = valve_volts",
             *(f"    {v} = {k}" for k, v in local.items()),
             _src(inputs, "    ")]
    lines += [f"    {s} = self.{a}" for s, a in zip(model.states, model.attributes, strict=True)]
    lines.append("    for _ in range(nsub):")
    at = {s: s for s in model.states}
    ks = []
    for k, weight in ((1, None), (2, "hh"), (3, "hh"), (4, "h")):
        if weight is not None:  # the stage's point: y + weight * k_previous
            at = {s: f"s_{s}" for s in model.states}
            prev = ks[-1]
            lines += [f"        s_{s} = {s} + {weight} * {prev[s]}"
                      for s in model.states if s in read]
        body, result = _stage(model, rhs, k, at)
        ks.append(result)
        lines.append(_src(body, "        "))
    k1, k2, k3, k4 = ks
    lines += [f"        {s} += h6 * ({k1[s]} + 2.0 * ({k2[s]} + {k3[s]}) + {k4[s]})"
              for s in model.states]
    lines.append(_src(stops, "        "))
    lines += [f"    self.{a} = {s}" for s, a in zip(model.states, model.attributes, strict=True)]
    # derivatives(): the same right-hand side once, without the stops.
    lines += ["", "def derivatives(self, state, u):",
              f"    ({consts},) = self._c", "    sqrt = math.sqrt",
              *(f"    {v} = {k}" for k, v in local.items()), _src(inputs, "    "),
              f"    ({', '.join(model.states)},) = state", _src(rhs, "    "),
              f"    return ({', '.join(f'd_{s}' for s in model.states)},)"]
    return "\n".join(line for line in lines if line)


@cache
def scalar(model: Model, **flags: bool) -> tuple[Callable[..., None], Callable[..., Any]]:
    """(step, derivatives) for one combination of options, compiled once."""
    namespace: dict[str, Any] = {"math": math, **_GLOBALS}
    exec(compile(scalar_source(model, flags), f"<{_name(model)} step>", "exec"), namespace)
    return namespace["step"], namespace["derivatives"]


def _name(model: Model) -> str:
    return "FullPlant" if model is FULL else "IntervalPlant"


# ---- numpy code ---------------------------------------------------------------------------


class _Numpy(ast.NodeTransformer):
    def visit_Call(self, node: ast.Call) -> ast.AST:
        self.generic_visit(node)
        if isinstance(node.func, ast.Name) and node.func.id in ("abs", "sqrt", "clip"):
            node.func = ast.Attribute(ast.Name("np", ast.Load()), node.func.id, ast.Load())
        return node


def _where(body: list[ast.stmt]) -> list[ast.stmt]:
    """A data-dependent if as np.where: both branches assign the same names once."""
    out: list[ast.stmt] = []
    for s in body:
        if not isinstance(s, ast.If):
            out.append(s)
            continue
        then = {_targets(a)[0]: a.value for a in s.body if isinstance(a, ast.Assign)}
        other = {_targets(a)[0]: a.value for a in s.orelse if isinstance(a, ast.Assign)}
        if set(then) != set(other) or len(then) != len(s.body) or len(other) != len(s.orelse):
            raise ValueError(f"template: {ast.unparse(s.test)}: both branches must assign "
                             "the same names, once each")
        out += _parse(f"_where = {ast.unparse(s.test)}")
        out += [_parse(f"{n} = np.where(_where, {ast.unparse(then[n])}, "
                       f"{ast.unparse(other[n])})")[0] for n in then]
    return out


def numpy_source(model: Model, flags: dict[str, bool]) -> str:
    """The source of ``iref(u, c)``, ``rhs(x, iref, out, c)`` and ``limit(x, c)``."""
    if not flags["AMPLIFIER"]:
        raise ValueError("the batch form is the amplifier front end's")
    rows = {s: j for j, s in enumerate(model.states)}
    out_rows = {f"d_{s}": f"out[{j}]" for j, s in enumerate(model.states)}
    consts = ", ".join(model.constants)
    inputs = [_Numpy().visit(s) for s in _specialise(_parse(model.inputs), flags)]
    rhs = _rename(_where(_specialise(_parse(model.rhs), flags)), out_rows)
    rhs = [_Numpy().visit(s) for s in rhs]
    stops = []
    for s in _specialise(_parse(model.stops), flags):
        call = s.value
        assert isinstance(s, ast.Assign) and isinstance(call, ast.Call)
        args = [ast.unparse(a) for a in call.args]
        if call.func.id == "stop":  # type: ignore[attr-defined]
            stops.append(f"    _stops(x, {rows[args[0]]}, {args[2]}, {args[3]})")
        else:
            row = f"x[{rows[args[0]]}]"
            stops.append(f"    np.clip({row}, {args[1]}, {args[2]}, out={row})")
    return "\n".join([
        "def iref(u, c):", f"    ({consts},) = c", _src(inputs, "    "), "    return iref",
        "", "def rhs(x, iref, out, c):", f"    ({consts},) = c",
        f"    ({', '.join(model.states)},) = x", _src(rhs, "    "),
        "", "def limit(x, c):", f"    ({consts},) = c", *stops])


def _stops(x: np.ndarray, pos: int, lo: Any, hi: Any) -> None:
    """The hard stops over arrays: clamp row ``pos`` of the state, drop the velocity (row
    ``pos + 1``) that pushes into the stop. Rarely active: checked first."""
    xp = x[pos]
    over = xp > hi
    under = xp < lo
    if not (over.any() or under.any()):
        return
    vp = x[pos + 1]
    np.copyto(xp, hi, where=over)
    np.copyto(vp, 0.0, where=over & (vp > 0.0))
    np.copyto(xp, lo, where=under)
    np.copyto(vp, 0.0, where=under & (vp < 0.0))


@cache
def batch(model: Model, **flags: bool) -> tuple[Callable[..., Any], ...]:
    """(iref, rhs, limit) over arrays for one combination of options, compiled once."""
    namespace: dict[str, Any] = {"np": np, "_stops": _stops, **_GLOBALS}
    exec(compile(numpy_source(model, flags), f"<{_name(model)} batch>", "exec"), namespace)
    return namespace["iref"], namespace["rhs"], namespace["limit"]


def flags_of(amplifier: bool, two_solenoid: bool, friction: bool = False,
             dead_band: bool = False) -> dict[str, bool]:
    return {"AMPLIFIER": amplifier, "TWO_SOLENOID": two_solenoid, "FRICTION": friction,
            "DEAD_BAND": dead_band}
