"""The fit: the full plant's uncertain parameters to recorded open-loop tests.

Each test is simulated from its recorded start (the load at rest at the position measured just
before the excitation) with the recorded command held between samples, exactly as the valve
held it, and compared with the recorded position sample by sample. The parameters are fitted in
log space (a relative step means the same for 1e7 Pa and 1e-2 s) with
``scipy.optimize.least_squares``: bounded (trf), scaled by the Jacobian's column norms
(``x_scale="jac"``: a fixed scale left the search crawling along the hydraulic mode's
beta-b_l-tau valley until ``max_nfev``; with it, 44 Jacobians to converge), with a robust loss
(soft L1 beyond three noise standard deviations: one bad sample does not pull the fit).

Residuals are in units of the sensor's noise standard deviation (measured on the rest before
each test, floored at the quantisation step / sqrt(12)), so with a right model the reduced
cost is about 1 and the standard errors from the Jacobian, s^2 (J^T J)^-1, are honest.

Each fitted parameter also carries a weak prior row, (theta - theta_prior) / 1 (a factor e):
parameters the data determine do not feel it; a combination the data cannot split (the valve's
flow gain goes as i_fs^2 * c_d * omega, so i_fs and omega only enter as that product) stays
near the prior instead of wandering along the valley, and its posterior standard error stays
near the prior's: the report flags it as not identifiable.

Nuisance per test: the chamber pressure level at rest. With the spool centred both chambers
are shut; the force balance A_a p1 = A_b p2 fixes their ratio, not their level, which the
previous motion left behind. Each test fits its own p2 fraction of p_s. With Coulomb
friction (fitted, or in the prior) a second one: the force imbalance friction left the load
holding, which it creeps off (see creeping_start); a held-out test takes the one its rest's
creep shows.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ehss_rt.plant.full import COULOMB_V_MPS, FullPlant
from ehss_rt.plant.params import PlantParams

#: Fitted by default: effective bulk modulus, port width (orifice area gradient), load
#: viscous friction, the amplifier's full-scale current and its lag.
DEFAULT_FIT = ("beta", "omega", "b_l", "i_fs", "tau")

#: Default bounds, as factors of the prior value (the box the fit may search).
DEFAULT_BOUND_FACTOR = 10.0
#: Narrower for the amplifier's full-scale current, a data-sheet value: position data cannot
#: tell it from the port width (only i_fs^2 omega), except where the spool hits its stop.
#: Beyond x1.5 a 6 V pulse would put the spool on its stop (2.5 mm), and a noisy fit could
#: "explain" timing errors that way instead of staying on the valley.
BOUND_FACTORS = {"i_fs": 1.5}

#: Prior standard deviation in log space (a factor e either way): weak on purpose.
PRIOR_SIGMA_LOG = 1.0

#: Fitted on a linear scale, not in log space: their prior is 0 (none), which no factor
#: moves. name -> (scale: one unit of the fit's coordinate and the prior's standard deviation,
#: the default search box). The valve's dead band: a zero-lap valve has none, an overlapped
#: spool a few per cent of its 10 V range.
LINEAR_FIT: dict[str, tuple[float, tuple[float, float]]] = {
    "u_db": (0.5, (0.0, 2.0)),
    "f_c": (200.0, (0.0, 1000.0)),
}

#: With Coulomb friction each fitted test's starting force imbalance is a nuisance of its
#: own (see creeping_start), in units of F0_SCALE_N, within +-F0_MAX_N.
F0_SCALE_N = 100.0
F0_MAX_N = 1000.0


#: The RK4 step used by the fit's simulation: the plant's own default substep is 0.25 ms; at
#: 1 ms the load position differs by ~1e-10 m over a 20 s pulse (see plant/full.py), far
#: below any transmitter's resolution, and the fit runs 3.4x faster.
FIT_STEP_S = 1e-3

#: p2 at rest as a fraction of p_s: the search box (a chamber at 0 or p_s is not at rest).
P2_BOUNDS = (0.05, 0.95)

#: Loss: soft L1 beyond this many noise standard deviations.
ROBUST_F_SCALE = 3.0

#: A fitted parameter is identifiable when the data shrink its prior variance at least this
#: much and no other parameter is correlated with it beyond CORR_LIMIT.
IDENT_SHRINK = 100.0
CORR_LIMIT = 0.95


@dataclass
class TestData:
    """One open-loop test, from the first cycle of its excitation to its end."""

    __test__ = False  # not a pytest class

    name: str
    dt_s: float
    u_v: np.ndarray  # command the valve held from sample k to k+1
    position_m: np.ndarray  # measured at sample k
    x0_m: float  # rest position before the excitation (mean over the rest)
    noise_m: float  # noise standard deviation at rest (floored)
    use: str = "fit"  # "fit" | "holdout"
    source: str = ""
    meta: dict[str, Any] = field(default_factory=dict)
    # Sample times from the first one: where the loop skipped periods (a late wake-up on the
    # rig; the valve held its command over the gap), and through a link, when each sample
    # was taken (data.py). None: every sample dt_s apart.
    time_s: np.ndarray | None = None
    # Per-sample weight of the residual: 0 for a sample the loop or the link marked doubtful
    # (an overrun, skipped periods, a stale repeat while the load moves). None: all 1.
    weight: np.ndarray | None = None
    # The command reaches the valve this long after the position was sampled (the I/O
    # path: the sample's age, control, safety, half the write): one figure, or one per
    # sample; it may exceed the time to the next sample. 0 for the in-process plant, which
    # applies each command from the sample on.
    delay_s: float | np.ndarray = 0.0
    # The rest's trend at the first excitation sample: where a load that still creeps
    # (Coulomb friction holds it back, slowly) starts, and how fast. None: x0_m, at rest.
    x0_trend_m: float | None = None
    v0_trend_mps: float = 0.0

    @property
    def n(self) -> int:
        return len(self.u_v)

    @property
    def t_s(self) -> np.ndarray:
        return self.time_s if self.time_s is not None else np.arange(self.n) * self.dt_s


@dataclass(frozen=True)
class FitSpec:
    names: tuple[str, ...] = DEFAULT_FIT
    bounds: dict[str, tuple[float, float]] = field(default_factory=dict)  # absolute, plant units
    front_end: str = "amplifier"
    fit_p2: bool = True
    max_nfev: int = 100


def simulate(params: PlantParams, test: TestData, p2_fraction: float = 0.5,
             front_end: str = "amplifier", imbalance_n: float | None = None) -> np.ndarray:
    """The model's load position at every sample of ``test``, from rest at its start; with
    Coulomb friction, creeping as the rest's trend shows, off a force imbalance: the one
    given (fitted), or the one that carries the trend's speed."""
    dt = test.dt_s
    # FullPlant shortens this where Coulomb friction is stiff (COULOMB_H_LAMBDA)
    substeps = max(1, math.ceil(dt / FIT_STEP_S - 1e-9))
    x0 = min(max(test.x0_m, 0.0), params.stroke)
    plant = FullPlant(params, front_end=front_end, substeps=substeps, nominal_dt_s=dt,
                      initial_position_m=x0, initial_p2_fraction=p2_fraction,
                      i_fs_a=params.i_fs, tau_s=params.tau)
    if params.f_c > 0.0 and test.x0_trend_m is not None:
        plant.set_state(creeping_start(params, test.x0_trend_m, test.v0_trend_mps,
                                       p2_fraction, imbalance_n))
    out = [0.0] * test.n
    step = plant.step
    samples = test.t_s.tolist()
    arrivals = (test.t_s + test.delay_s).tolist()  # when each command reached the valve
    u_list = test.u_v.tolist()
    n = test.n
    u_now = 0.0  # the load was at rest at 0 V
    t = samples[0]
    j = 0  # the next command to reach the valve
    for k in range(n):
        ts = samples[k]
        while j < n and arrivals[j] <= ts:  # commands that arrived before this sample
            step(u_now, arrivals[j] - t)
            t = max(t, arrivals[j])
            u_now = u_list[j]
            j += 1
        step(u_now, ts - t)
        t = max(t, ts)
        out[k] = plant.position_m
    return np.asarray(out)


def creeping_start(params: PlantParams, x0_m: float, v0_mps: float, p2_fraction: float,
                   imbalance_n: float | None = None) -> tuple[float, ...]:
    """The state of a load creeping with the valve centred: with Coulomb friction a load comes
    to rest holding a pressure imbalance and creeps off it slowly (the chambers are shut; the
    imbalance goes as the oil is compressed). The force balance carries the friction at the
    creep speed, A_a p1 - A_b p2 = b_l v + f_c v / (|v| + v_c) (the load's own mode,
    m_l v_c / f_c, is under a millisecond: it is there at once). Given the imbalance, the
    speed follows (a quadratic in v); else the force follows from v0_mps."""
    vc = COULOMB_V_MPS
    if imbalance_n is None:
        force = params.b_l * v0_mps + params.f_c * v0_mps / (abs(v0_mps) + vc)
    else:
        force = imbalance_n
        f = abs(force)
        b = params.b_l * vc + params.f_c - f
        v = (-b + math.sqrt(b * b + 4.0 * params.b_l * f * vc)) / (2.0 * params.b_l)
        v0_mps = math.copysign(v, force)
    p2 = p2_fraction * params.p_s
    p1 = min(max((params.A_b * p2 + force) / params.A_a, 0.0), params.p_s)
    return (0.0, 0.0, 0.0, p1, p2, min(max(x0_m, 0.0), params.stroke), v0_mps)


class Problem:
    """theta = [log(p / p_prior) for each fitted p] + [p2 fraction of each test], except that
    with both i_fs and omega fitted, omega's coordinate is the log of the flow gain
    i_fs^2 omega: the data fix that one, and the search no longer crawls along the valley
    where i_fs^2 omega is constant. ``A`` maps theta's global part to log(p / p_prior).
    A parameter of ``LINEAR_FIT`` has (p - p_prior) / scale as its coordinate instead."""

    def __init__(self, prior: PlantParams, tests: Sequence[TestData], spec: FitSpec,
                 progress: Callable[[str], None] | None = None) -> None:
        self.prior = prior
        self.tests = list(tests)
        self.spec = spec
        self.names = spec.names
        self.progress = progress
        values = prior.as_dict()
        self.p0 = np.array([values[n] for n in self.names])
        self.linear = np.array([n in LINEAR_FIT for n in self.names], dtype=bool)
        self.scale = np.array([LINEAR_FIT[n][0] if n in LINEAR_FIT else 1.0
                               for n in self.names])
        lo, hi = [], []
        for name, p in zip(self.names, self.p0, strict=True):
            if name in LINEAR_FIT:
                scale, box = LINEAR_FIT[name]
                b_lo, b_hi = spec.bounds.get(name, box)
                b_lo, b_hi = min(b_lo, p), max(b_hi, p)  # the prior lies inside its box
                lo.append((b_lo - p) / scale)
                hi.append((b_hi - p) / scale)
                continue
            f = BOUND_FACTORS.get(name, DEFAULT_BOUND_FACTOR)
            b_lo, b_hi = spec.bounds.get(name, (p / f, p * f))
            lo.append(math.log(b_lo / p))
            hi.append(math.log(b_hi / p))
        n_p2 = len(self.tests) if spec.fit_p2 else 0
        self.n_p2 = n_p2
        self.friction = "f_c" in self.names or prior.f_c > 0.0
        n_f0 = len(self.tests) if self.friction else 0
        self.n_global = g = len(self.names)
        self.orig_lower, self.orig_upper = np.array(lo), np.array(hi)
        self.A = np.eye(g)
        if "i_fs" in self.names and "omega" in self.names:
            i, w = self.names.index("i_fs"), self.names.index("omega")
            self.A[w, i] = -2.0  # log omega = log(i_fs^2 omega) - 2 log i_fs
            lo[w], hi[w] = lo[w] + 2.0 * lo[i], hi[w] + 2.0 * hi[i]
        f0_box = F0_MAX_N / F0_SCALE_N
        self.lower = np.array(lo + [P2_BOUNDS[0]] * n_p2 + [-f0_box] * n_f0)
        self.upper = np.array(hi + [P2_BOUNDS[1]] * n_p2 + [f0_box] * n_f0)
        self.sizes = [t.n for t in self.tests]
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)])
        self.evaluations = 0

    def start(self) -> np.ndarray:
        theta = np.zeros(self.n_global)
        if self.spec.fit_p2:
            theta = np.concatenate([theta, [0.5] * len(self.tests)])
        if self.friction:
            theta = np.concatenate([theta, [0.0] * len(self.tests)])
        return np.clip(theta, self.lower, self.upper)

    def log_params(self, theta: np.ndarray) -> np.ndarray:
        """log(p / p_prior), kept inside the box (the flow coordinate's box is wider)."""
        return np.clip(self.A @ theta[: self.n_global], self.orig_lower, self.orig_upper)

    def values_at(self, coords: np.ndarray) -> np.ndarray:
        """Plant values from coordinates in plant order (log ratio, or linear steps)."""
        return np.where(self.linear, self.p0 + self.scale * coords,
                        self.p0 * np.exp(np.where(self.linear, 0.0, coords)))

    def params_at(self, theta: np.ndarray) -> PlantParams:
        values = self.values_at(self.log_params(theta))
        return replace(self.prior, **{n: float(v) for n, v in zip(self.names, values,
                                                                   strict=True)})

    def p2_at(self, theta: np.ndarray, j: int) -> float:
        return float(theta[self.n_global + j]) if self.spec.fit_p2 else 0.5

    def f0_at(self, theta: np.ndarray, j: int) -> float | None:
        """Test j's starting force imbalance, N (with friction; else None)."""
        if not self.friction:
            return None
        return float(theta[self.n_global + self.n_p2 + j]) * F0_SCALE_N

    def test_residual(self, params: PlantParams, j: int, p2: float,
                      f0: float | None = None) -> np.ndarray:
        t = self.tests[j]
        sim = simulate(params, t, p2, self.spec.front_end, f0)
        r = (sim - t.position_m) / t.noise_m
        return r if t.weight is None else r * t.weight

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        self.evaluations += 1
        params = self.params_at(theta)
        data = [self.test_residual(params, j, self.p2_at(theta, j), self.f0_at(theta, j))
                for j in range(len(self.tests))]
        prior_rows = (self.A @ theta[: self.n_global]) / PRIOR_SIGMA_LOG
        return np.concatenate(data + [prior_rows])

    def jacobian(self, theta: np.ndarray, base: np.ndarray | None = None) -> np.ndarray:
        """Forward differences; a test's own p2 moves only that test's rows."""
        if base is None:
            base = self.residuals(theta)
        m = len(base)
        n_tests = len(self.tests)
        jac = np.zeros((m, len(theta)))
        h = 1e-4
        for i in range(self.n_global):
            step = h if theta[i] + h <= self.upper[i] else -h
            th = theta.copy()
            th[i] += step
            jac[:, i] = (self.residuals(th) - base) / step
        params = self.params_at(theta)
        for j in range(n_tests if self.spec.fit_p2 else 0):
            i = self.n_global + j
            step = 1e-4 if theta[i] + 1e-4 <= self.upper[i] else -1e-4
            rows = slice(self.offsets[j], self.offsets[j + 1])
            jac[rows, i] = (self.test_residual(params, j, self.p2_at(theta, j) + step,
                                               self.f0_at(theta, j)) - base[rows]) / step
        for j in range(n_tests if self.friction else 0):  # a test's own imbalance, likewise
            i = self.n_global + self.n_p2 + j
            step = 1e-3 if theta[i] + 1e-3 <= self.upper[i] else -1e-3
            rows = slice(self.offsets[j], self.offsets[j + 1])
            f0 = self.f0_at(theta, j)
            assert f0 is not None
            jac[rows, i] = (self.test_residual(params, j, self.p2_at(theta, j),
                                               f0 + step * F0_SCALE_N) - base[rows]) / step
        if self.progress is not None:
            self.progress(f"fit: {self.evaluations} model evaluations, cost "
                          f"{0.5 * float(base @ base):.4g}")
        return jac


@dataclass
class FitResult:
    params: PlantParams
    names: tuple[str, ...]
    values: dict[str, float]
    stderr: dict[str, float]  # plant units; inf where the data say nothing
    identifiable: dict[str, bool]
    correlation: np.ndarray
    worst_pair: tuple[str, str, float] | None
    p2_fractions: list[float]
    imbalances_n: list[float | None]  # each fitted test's starting force imbalance (friction)
    cost: float
    reduced_chi2: float
    nfev: int
    status: int
    message: str
    wall_s: float
    combinations: dict[str, dict[str, float]]
    kept: tuple[str, ...] = ()  # fitted, not identifiable, left at the prior's value


def fit(prior: PlantParams, tests: Sequence[TestData], spec: FitSpec,
        progress: Callable[[str], None] | None = None) -> FitResult:
    from scipy.optimize import least_squares

    used = [t for t in tests if t.use == "fit"]
    if not used:
        raise ValueError("no test is marked for fitting")
    prob = Problem(prior, used, spec, progress)
    t0 = time.perf_counter()
    cache: dict[bytes, np.ndarray] = {}

    def fun(theta: np.ndarray) -> np.ndarray:
        r = prob.residuals(theta)
        cache.clear()
        cache[theta.tobytes()] = r
        return r

    def jac(theta: np.ndarray) -> np.ndarray:
        return prob.jacobian(theta, cache.get(theta.tobytes()))

    theta = prob.start()
    res = None
    for _ in range(2):
        res = least_squares(fun, theta, jac=jac, bounds=(prob.lower, prob.upper), method="trf",
                            x_scale="jac", loss="soft_l1", f_scale=ROBUST_F_SCALE,
                            max_nfev=spec.max_nfev, xtol=1e-6, ftol=1e-5, gtol=1e-8)
        theta = res.x
        # Second pass: each test weighted by its own residual scale (robust: 1.4826 MAD), not
        # the noise at rest alone. On a rig or through a HIL link the error that is left
        # includes timing (a sample's age times the speed), which a load at rest never shows.
        r = prob.residuals(theta)
        changed = False
        for j, t in enumerate(prob.tests):
            rows = r[prob.offsets[j]: prob.offsets[j + 1]] * t.noise_m
            scale = 1.4826 * float(np.median(np.abs(rows - np.median(rows))))
            if scale > 2.0 * t.noise_m:
                t.noise_m = scale
                changed = True
        if not changed:
            break
    assert res is not None
    wall = time.perf_counter() - t0
    r = prob.residuals(theta)
    jmat = prob.jacobian(theta, r)
    m_data = int(prob.offsets[-1])
    dof = max(1, m_data - len(theta))
    chi2 = float(r[:m_data] @ r[:m_data]) / dof
    jtj = jmat.T @ jmat
    try:
        cov = np.linalg.inv(jtj) * max(chi2, 1e-12)
    except np.linalg.LinAlgError:
        cov = np.linalg.pinv(jtj) * max(chi2, 1e-12)
    g = prob.n_global
    cov_fit = cov[:g, :g]
    cov = prob.A @ cov_fit @ prob.A.T  # back to log(p / p_prior)
    var = np.clip(np.diag(cov), 0.0, None)
    sd = np.sqrt(var)
    corr_g = cov / np.outer(np.where(sd > 0, sd, 1.0), np.where(sd > 0, sd, 1.0))
    params = prob.params_at(theta)
    values = {n: getattr(params, n) for n in prob.names}
    # d p = p d(log p), or scale d theta on a linear coordinate
    slope = np.where(prob.linear, prob.scale, [abs(values[n]) for n in prob.names])
    worst: tuple[str, str, float] | None = None
    for a in range(g):
        for b in range(a + 1, g):
            c = float(corr_g[a, b])
            if worst is None or abs(c) > abs(worst[2]):
                worst = (prob.names[a], prob.names[b], c)
    # Data-only information tells what the prior rows alone would not.
    stderr, ident = {}, {}
    prior_var = PRIOR_SIGMA_LOG ** 2
    for i, n in enumerate(prob.names):
        stderr[n] = float(slope[i] * sd[i])
        shrink = prior_var / max(float(var[i]), 1e-300)
        strongly = any(abs(corr_g[i, j]) > CORR_LIMIT for j in range(g) if j != i)
        ident[n] = bool(shrink >= IDENT_SHRINK and not strongly)
    combos = _combinations(prob.names, prob.log_params(theta), cov, prob.p0)
    kept: tuple[str, ...] = ()
    flow = combos.get("i_fs^2*omega")
    if flow is not None and not ident["i_fs"] and not ident["omega"]:
        # The data fix only the product: keep i_fs as the prior had it and put the product
        # into omega (the same response), rather than wherever the valley left them.
        i_fs = prior.i_fs
        omega = flow["value"] / (i_fs * i_fs)
        lo, hi = spec.bounds.get("omega", (prior.omega / DEFAULT_BOUND_FACTOR,
                                           prior.omega * DEFAULT_BOUND_FACTOR))
        if lo <= omega <= hi:
            params = replace(params, i_fs=i_fs, omega=omega)
            values.update(i_fs=i_fs, omega=omega)
            stderr["omega"] = omega * flow["stderr"] / flow["value"]  # given i_fs
            kept = ("i_fs",)
    return FitResult(
        params=params, names=prob.names, values=values, stderr=stderr, identifiable=ident,
        correlation=corr_g, worst_pair=worst,
        p2_fractions=[prob.p2_at(theta, j) for j in range(len(used))],
        imbalances_n=[prob.f0_at(theta, j) for j in range(len(used))],
        cost=float(res.cost), reduced_chi2=chi2, nfev=prob.evaluations, status=int(res.status),
        message=str(res.message), wall_s=wall, combinations=combos, kept=kept)


def _combinations(names: Sequence[str], theta: np.ndarray, cov: np.ndarray,
                  p0: np.ndarray) -> dict[str, dict[str, float]]:
    """The valve's flow gain i_fs^2 * omega (with c_d, rho carried): what the data fix when
    i_fs and omega cannot be told apart."""
    out: dict[str, dict[str, float]] = {}
    if "i_fs" in names and "omega" in names:
        w = np.zeros(len(names))
        i, o = list(names).index("i_fs"), list(names).index("omega")
        w[i], w[o] = 2.0, 1.0
        log_v = 2.0 * (theta[i] + math.log(p0[i])) + theta[o] + math.log(p0[o])
        sd = math.sqrt(max(float(w @ cov @ w), 0.0))
        value = math.exp(log_v)
        out["i_fs^2*omega"] = {"value": value, "stderr": value * sd, "unit": "A^2 m"}
    return out


def nrmse(test: TestData, sim: np.ndarray) -> float:
    """RMS error over the range of the measured position (the test's travel)."""
    span = float(np.ptp(test.position_m))
    return float(np.sqrt(np.mean((sim - test.position_m) ** 2)) / max(span, 1e-9))


def vaf(test: TestData, sim: np.ndarray) -> float:
    """Variance accounted for, % (of the measured position's variance)."""
    var = float(np.var(test.position_m))
    return float(100.0 * (1.0 - np.var(test.position_m - sim) / var)) if var > 0 else math.nan
