"""The control laws' per-step arithmetic, written once, and the code generated from it.

Each law (STA, differentiator, STA+DO's observer, NTSM's surface, PID) is one template in
plain Python over named gains and states, the paper's equation numbers in its comments, and
two frames: the bookkeeping around it that differs between the forms. From them come,
compiled once:

* the scalar law's method (``SuperTwisting.update``, ``LevantDifferentiator.step``, ...):
  the template with its gains as the object holds them (``k1`` -> ``self.k1``; a name may
  stand for an expression, as STA+DO's filter weight over a gap), inside the scalar frame
  (the gap of ``periods`` sample periods, the stored state, the saturation flag), on plain
  floats -- the same statements the hand-written step had, so the same cost;
* the batch engine's numpy form (:mod:`ehss_rt.sweep.batch`), the one-period case over one
  array per point: a data-dependent ``if`` becomes ``np.where``, ``and``/``or`` become
  ``&``/``|``, ``copysign``/``sqrt``/``abs`` the numpy ufuncs; its gains one array each.

So a change to a law's equation is one edit here (tests/control/test_law_equations.py makes one
per law and sees it in the scalar law and in the batch). Template rules: an ``if`` on an
upper-case name is an option -- in the scalar form a test of the object's flag (``IMPLICIT``
-> ``self._implicit``, as the hand-written law branched), in the numpy form resolved when the
code is generated; any other ``if`` (``elif`` chains and nested ifs too) assigns plain names,
a name it does not assign in a branch keeps its value; a template may end with
``u = limit(u, u_max)``: the scalar frame returns the limited command, the numpy one clips.
"""

from __future__ import annotations

import ast
import copy
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from math import copysign, nan, sqrt
from typing import Any

import numpy as np

from ehss_rt.plant.equations import _parse, _specialise, _src, _targets


@dataclass(frozen=True, eq=False)  # hashed by identity: the compiled forms are cached
class Law:
    name: str
    template: str
    # template name -> what the scalar form reads it as (a gain of the object, "self.k1");
    # a name not here is a local of the scalar frame
    scalar: dict[str, str]
    options: dict[str, str]  # option name -> the scalar object's flag, "self._implicit"
    # the scalar method around the template: {body} the template, {x} and {hi} the
    # limit's arguments (when the template ends with one)
    scalar_frame: str
    # the batch gains, one array each (template name -> the scalar object's attribute),
    # unpacked in the numpy frame by {gains}
    gains: dict[str, str]
    numpy_frame: str


# The STA (Eq. 38) in its two discretisations (sta.py's docstring derives the implicit one),
# with the conditioned-integration anti-windup. s: the sliding variable, v: the integrator
# (after the gap's catch-up), offset_v: what the composite laws add before the limit.
STA = Law(
    name="SuperTwisting",
    template="""
if IMPLICIT:
    w = s + h * v
    if -h2k2 <= w <= h2k2:
        v_next = -s / h
        u = v_next
    else:
        aw = w if w > 0.0 else -w
        # The root of r^2 + h k1 r - (|w| - h^2 k2) = 0, written without the
        # cancellation of -h k1 + sqrt(...) when |w| - h^2 k2 << (h k1)^2.
        c = aw - h2k2
        r = 2.0 * c / (hk1 + sqrt(hk1 * hk1 + 4.0 * c))
        if w > 0.0:
            v_next = v - hk2
            u = v_next - k1 * r
        else:
            v_next = v + hk2
            u = v_next + k1 * r
    dv = v_next - v
else:
    u = v - k1 * copysign(sqrt(abs(s)), s)  # Eq. 38, explicit Euler
    if s > 0.0:
        dv = -hk2
    elif s < 0.0:
        dv = hk2
    else:
        dv = 0.0
u += offset_v
if ANTI_WINDUP:
    if (u > u_max and dv > 0.0) or (u < -u_max and dv < 0.0):
        # conditioned integration: do not integrate further into saturation
        if IMPLICIT:
            u -= dv  # u was computed with v+; keep it consistent with the frozen v
        dv = 0.0
v_new = v + dv
u = limit(u, u_max)
""",
    scalar={"k1": "self.k1", "hk1": "self._hk1", "hk2": "self._hk2", "h2k2": "self._h2k2"},
    options={"IMPLICIT": "self._implicit", "ANTI_WINDUP": "self.anti_windup"},
    scalar_frame='''
def update(self, s, offset_v=0.0, periods=1):
    """One sample of Eq. 38 on sliding variable ``s``, ``periods`` sample periods after the
    previous one; returns the limited command (generated from ehss_rt.control.equations)."""
    h = self.dt_s
    v = self.v
    if periods > 1:  # the gap's periods the last step did not integrate (sta.py's docstring)
        v += (periods - 1) * self.dv
    self.s = s
    u_max = self.u_max_v
{body}
    self.v = v_new
    self.dv = dv
    self.u_unlimited_v = {x}
    if {x} > {hi}:
        self.saturated = True
        return {hi}
    if {x} < -{hi}:
        self.saturated = True
        return -{hi}
    self.saturated = False
    return {x}
''',
    gains={"k1": "k1", "hk1": "_hk1", "hk2": "_hk2", "h2k2": "_h2k2", "u_max": "u_max_v"},
    numpy_frame='''
def update(self, s, offset_v):
    h = self.h
    v = self.v
    ({gains},) = self.gains
{body}
    self.v = v_new
    return np.clip({x}, -{hi}, {hi})
''',
)


# Levant's differentiator (Eq. 40) in its two discretisations (differentiator.py's docstring
# derives the implicit closed form). f: the sample, z: the estimate of f, v: of its slope.
DIFFERENTIATOR = Law(
    name="LevantDifferentiator",
    template="""
if IMPLICIT:
    b = f - z - h * v
    if b < -h2alpha:
        c = -(b + h2alpha)  # > 0; the same root without cancellation (see the STA)
        r = 2.0 * c / (a + sqrt(a * a + 4.0 * c))
        v = v - halpha
        u = v - lam * r
    elif b <= h2alpha:  # at b = +-h^2 alpha both neighbours agree (r = 0): < or <=
        v = v + b / h
        u = (f - z) / h
    else:
        c = b - h2alpha  # > 0
        r = 2.0 * c / (a + sqrt(a * a + 4.0 * c))
        v = v + halpha
        u = v + lam * r
else:
    e = f - z
    u = v + lam * copysign(sqrt(abs(e)), e)  # Eq. 40, explicit Euler
    if e > 0.0:
        v = v + halpha
    elif e < 0.0:
        v = v - halpha
z = z + h * u
""",
    scalar={"lam": "self.lam", "a": "self._a", "h2alpha": "self._h2alpha",
            "halpha": "self._halpha"},
    options={"IMPLICIT": "self._implicit"},
    scalar_frame='''
def step(self, f, periods=1):
    """One sample ``f``, ``periods`` sample periods after the previous one; returns the
    derivative estimate (generated from ehss_rt.control.equations)."""
    if not self.started:
        self.z = f
        self.v = 0.0
        self.started = True
    elif periods > 1 and self._bridge(f, periods):
        return self.u
    self.f = f
    h = self.dt_s
    z = self.z
    v = self.v
{body}
    self.z = z
    self.v = v
    self.u = u
    return u
''',
    gains={"lam": "lam", "a": "_a", "h2alpha": "_h2alpha", "halpha": "_halpha"},
    numpy_frame='''
def step(self, f):
    fresh = ~self.started
    if fresh.any():  # the first sample after reset: z = f, v = 0
        self.z = np.where(fresh, f, self.z)
        self.v = np.where(fresh, 0.0, self.v)
        self.started = self.started | fresh
    h = self.h
    z = self.z
    v = self.v
    ({gains},) = self.gains
{body}
    self.z = z
    self.v = v
    return u
''',
)


# The disturbance observer (Eq. 41) and its compensation (Eq. 42) of STA+DO, in the paper's
# form (unit input gain, no filter) and the practical one (the nominal input gain b0 and a
# first-order filter, sta_do.py's docstring); the STA it feeds is the STA's template above.
# x: the position, xdot: the differentiator's estimate (Eq. 40), u_applied: the valve's
# command of the previous cycle.
STA_DO = Law(
    name="StaDo",
    template="""
if PAPER:
    rho = xdot - x - u_applied  # Eq. 41
    rho_f = rho
    offset = -(x + rho)  # Eq. 42
else:
    rho = xdot - b0 * u_applied  # Eq. 41 with the nominal input gain b0
    rho_f = rho_hat + a * (rho - rho_hat)
    offset = -rho_f * inv_b0  # Eq. 42 with b0
""",
    # the filter's weight over a long gap: the zero-order hold of gap periods at once
    scalar={"x": "position_m", "u_applied": "self.u_applied_v", "b0": "self.b0",
            "rho_hat": "self.rho_hat", "inv_b0": "self._inv_b0",
            "a": "self._a if gap == 1 else 1.0 - self._decay ** gap"},
    options={"PAPER": "self._paper"},
    scalar_frame='''
def step(self, reference_m, position_m, velocity_mps=nan, periods=1):
    """One sample of Eq. 39-42 (generated from ehss_rt.control.equations)."""
    gap = periods  # the periods the differentiator and the filter still have to bridge
    if (periods > 1 and not self._paper and self.diff.started
            and periods - 1 <= MAX_SUBSTEPS):
        self._bridge(position_m, periods)
        gap = 1
    xdot = self.diff.step(position_m, gap)  # Eq. 40
    self.velocity_est_mps = xdot
    s = position_m - reference_m  # Eq. 34
    self.s = s
{body}
    self.rho_raw = rho
    self.rho_hat = rho_f
    u = self.sta.update(s, offset, periods)
    self.u_applied_v = u  # until the loop reports what the valve got
    return u
''',
    gains={"b0": "b0", "a": "_a", "inv_b0": "_inv_b0"},
    numpy_frame='''
def step(self, ref, x, vel):
    xdot = self.diff.step(x)  # Eq. 40
    s = x - ref  # Eq. 34
    u_applied = self.u_prev
    rho_hat = self.rho_hat
    ({gains},) = self.gains
{body}
    self.rho_hat = rho_f
    u = self.sta.update(s, offset)
    self.u_prev = u
    return u
''',
)


# The non-singular terminal sliding surface (Eq. 43) the STA (Eq. 44) runs on. x, xref: the
# position and its reference, xdot: the velocity (measured or the differentiator's, Eq. 40),
# ref_rate: the reference's rate.
NTSM = Law(
    name="NtsmSta",
    template="""
e = x - xref
edot = xdot - ref_rate
s2 = e + beta1 * copysign(abs(edot) ** (5.0 / 3.0), edot)  # Eq. 43
""",
    scalar={"x": "position_m", "xref": "reference_m", "ref_rate": "self.reference_rate_mps",
            "beta1": "self.beta1"},
    options={},
    scalar_frame='''
def step(self, reference_m, position_m, velocity_mps=nan, periods=1):
    """One sample of Eq. 43, 44 (generated from ehss_rt.control.equations)."""
    if self._true_velocity:
        xdot = velocity_mps if velocity_mps == velocity_mps else 0.0
    else:
        xdot = self.diff.step(position_m, periods)  # Eq. 40
        self.velocity_est_mps = xdot
{body}
    self.e_m = e
    self.s = s2
    return self.sta.update(s2, 0.0, periods)  # Eq. 44
''',
    gains={"beta1": "beta1"},
    numpy_frame='''
def step(self, xref, x, vel):
    if self.true_velocity:
        xdot = np.where(np.isnan(vel), 0.0, vel)
    else:
        xdot = self.diff.step(x)  # Eq. 40
    ref_rate = 0.0  # the step reference's rate between its edges (ehss_rt.reference)
    ({gains},) = self.gains
{body}
    return self.sta.update(s2, 0.0)  # Eq. 44
''',
)

# The PID baseline (no equation in the paper): the derivative on the measurement through a
# first-order filter x_f, clamping anti-windup. x, xref: the position and its reference.
PID = Law(
    name="Pid",
    template="""
e = xref - x
xdot = (x - x_f) * inv_tf
x_f = x_f + a * (x - x_f)
u = kp * e + ki * integral - kd * xdot
di = e * dt
if (u > u_max and di > 0.0) or (u < -u_max and di < 0.0):
    di = 0.0  # clamping: do not integrate further into saturation
integral = integral + di
u = limit(u, u_max)
""",
    scalar={"x": "position_m", "xref": "reference_m", "inv_tf": "self._inv_tf", "a": "self._a",
            "kp": "self.kp", "ki": "self.ki", "kd": "self.kd", "dt": "self.dt_s"},
    options={},
    scalar_frame='''
def step(self, reference_m, position_m, velocity_mps=nan, periods=1):
    """One PID sample (generated from ehss_rt.control.equations)."""
    if not self._started:
        self.x_f = position_m
        self._started = True
    elif periods > 1:  # the gap's other periods, the last sample held (pid.py's docstring)
        self.integral += (periods - 1) * self.di
        d = (position_m - self.x_last) / periods
        lag = d / self._a  # the filter's steady lag behind a ramp of d per period
        self.x_f = (position_m - lag
                    + (1.0 - self._a) ** (periods - 1) * (self.x_f - self.x_last - d + lag))
    self.x_last = position_m
    x_f = self.x_f
    integral = self.integral
    u_max = self.u_max_v
{body}
    self.s = -e  # same sign convention as the sliding variables: x - x_ref
    self.velocity_est_mps = xdot
    self.x_f = x_f
    self.integral = integral
    self.di = di
    if {x} > {hi}:
        return {hi}
    if {x} < -{hi}:
        return -{hi}
    return {x}
''',
    gains={"kp": "kp", "ki": "ki", "kd": "kd", "a": "_a", "inv_tf": "_inv_tf",
           "u_max": "u_max_v"},
    numpy_frame='''
def step(self, xref, x, vel):
    fresh = ~self.started
    if fresh.any():  # the first sample after reset: the filter starts at it
        self.x_f = np.where(fresh, x, self.x_f)
        self.started = self.started | fresh
    x_f = self.x_f
    integral = self.integral
    dt = self.dt
    ({gains},) = self.gains
{body}
    self.x_f = x_f
    self.integral = integral
    return np.clip({x}, -{hi}, {hi})
''',
)


def _split(law: Law) -> tuple[list[ast.stmt], ast.expr | None, ast.expr | None]:
    """The template's body before its limit, and the limit's arguments (None without)."""
    body = _parse(law.template)
    last = body[-1]
    if (isinstance(last, ast.Assign) and isinstance(last.value, ast.Call)
            and isinstance(last.value.func, ast.Name) and last.value.func.id == "limit"):
        x, hi = last.value.args
        return body[:-1], x, hi
    if "{x}" in law.scalar_frame:
        raise ValueError(f"{law.name}: the template must end with u = limit(u, u_max)")
    return body, None, None


def _unparse(node: ast.expr | None) -> str:
    return "" if node is None else ast.unparse(node)


# ---- scalar code --------------------------------------------------------------------------


class _ToScalar(ast.NodeTransformer):
    """Gains and option flags as the scalar object holds them."""

    def __init__(self, names: dict[str, str]) -> None:
        self.names = {k: ast.parse(v, mode="eval").body for k, v in names.items()}

    def visit_Name(self, node: ast.Name) -> ast.AST:
        expr = self.names.get(node.id)
        return node if expr is None else copy.deepcopy(expr)


def scalar_source(law: Law) -> str:
    body, x, hi = _split(law)
    to_scalar = _ToScalar({**law.scalar, **law.options})
    stmts = [to_scalar.visit(copy.deepcopy(s)) for s in body]
    return law.scalar_frame.format(body=_src(stmts, "    "), x=_unparse(x), hi=_unparse(hi))


def _compiled(source: str, filename: str, namespace: dict[str, Any]) -> Callable[..., Any]:
    before = set(namespace) | {"__builtins__"}
    exec(compile(source, filename, "exec"), namespace)
    (method,) = (v for k, v in namespace.items() if k not in before)
    return method  # type: ignore[no-any-return]


@cache
def scalar(law: Law, **constants: Any) -> Callable[..., Any]:
    """The scalar law's method, compiled once; ``constants`` are names its frame reads that
    the law's module defines (the differentiator's MAX_SUBSTEPS)."""
    namespace: dict[str, Any] = {"copysign": copysign, "sqrt": sqrt, "nan": nan, **constants}
    return _compiled(scalar_source(law), f"<{law.name} step>", namespace)


# ---- numpy code ---------------------------------------------------------------------------

_UFUNCS = {"abs": "abs", "sqrt": "sqrt", "copysign": "copysign", "clip": "clip"}


class _Numpy(ast.NodeTransformer):
    def visit_Call(self, node: ast.Call) -> ast.AST:
        self.generic_visit(node)
        if isinstance(node.func, ast.Name) and node.func.id in _UFUNCS:
            node.func = ast.Attribute(ast.Name("np", ast.Load()), _UFUNCS[node.func.id],
                                      ast.Load())
        return node

    def visit_BoolOp(self, node: ast.BoolOp) -> ast.AST:
        self.generic_visit(node)
        op: ast.operator = ast.BitAnd() if isinstance(node.op, ast.And) else ast.BitOr()
        out = node.values[0]
        for value in node.values[1:]:
            out = ast.BinOp(out, op, value)
        return out

    def visit_Compare(self, node: ast.Compare) -> ast.AST:
        self.generic_visit(node)
        if len(node.ops) == 1:
            return node
        # a <= b <= c -> (a <= b) & (b <= c)
        terms = [node.left, *node.comparators]
        parts = [ast.Compare(terms[j], [op], [terms[j + 1]]) for j, op in enumerate(node.ops)]
        out: ast.expr = parts[0]
        for p in parts[1:]:
            out = ast.BinOp(out, ast.BitAnd(), p)
        return out

    def visit_IfExp(self, node: ast.IfExp) -> ast.AST:
        self.generic_visit(node)
        return ast.Call(ast.Attribute(ast.Name("np", ast.Load()), "where", ast.Load()),
                        [node.test, node.body, node.orelse], [])



def _as_assign(s: ast.stmt) -> tuple[str, ast.expr]:
    if isinstance(s, ast.Assign) and len(_targets(s)) == 1:
        return _targets(s)[0], s.value
    if isinstance(s, ast.AugAssign) and isinstance(s.target, ast.Name):
        return s.target.id, ast.BinOp(ast.Name(s.target.id, ast.Load()), s.op, s.value)
    raise ValueError(f"template: {ast.unparse(s)}: only plain assignments in a data if")


def _where(body: list[ast.stmt], counter: list[int]) -> list[ast.stmt]:
    """Data-dependent ifs as np.where, nested ifs and elif chains included: each branch is
    run as straight code on its own names, then the names either branch assigns merged."""
    out: list[ast.stmt] = []
    for s in body:
        if not isinstance(s, ast.If):
            out.append(s)
            continue
        counter[0] += 1
        tag = counter[0]
        mask = f"_m{tag}"
        out += _parse(f"{mask} = {ast.unparse(s.test)}")
        merged: list[str] = []
        branches = []
        for side, block in (("t", s.body), ("f", s.orelse)):
            code = _where(block, counter)
            names: dict[str, str] = {}
            renamed: list[ast.stmt] = []
            for a in code:
                target, value = _as_assign(a)
                value = _Rename(names).visit(copy.deepcopy(value))
                names[target] = f"_{side}{tag}_{target}"
                renamed.append(ast.Assign([ast.Name(names[target], ast.Store())], value))
                if target not in merged and not target.startswith("_"):
                    merged.append(target)  # a nested if's own temporaries stay inside
            out += renamed
            branches.append(names)
        for n in merged:
            then, other = branches[0].get(n, n), branches[1].get(n, n)
            out += _parse(f"{n} = np.where({mask}, {then}, {other})")
    return out


class _Rename(ast.NodeTransformer):
    def __init__(self, names: dict[str, str]) -> None:
        self.names = names

    def visit_Name(self, node: ast.Name) -> ast.AST:
        new = self.names.get(node.id)
        return ast.Name(new, node.ctx) if new else node


def numpy_source(law: Law, flags: dict[str, bool]) -> str:
    body, x, hi = _split(law)
    stmts = [_Numpy().visit(s) for s in _where(_specialise(body, flags), [0])]
    return law.numpy_frame.format(gains=", ".join(law.gains), body=_src(stmts, "    "),
                                  x=_unparse(x), hi=_unparse(hi))


@cache
def _batch(law: Law, flags: tuple[tuple[str, bool], ...]) -> Callable[..., Any]:
    return _compiled(numpy_source(law, dict(flags)), f"<{law.name} batch>", {"np": np})


def batch(law: Law, **flags: bool) -> Callable[..., Any]:
    """The batch method for one combination of options, compiled once."""
    return _batch(law, tuple(sorted(flags.items())))
