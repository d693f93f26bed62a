"""The batch engine: many sweep points simulated at once, one numpy array per state.

Each array holds one value per point; every cycle is a handful of array operations, whatever
the number of points. It runs what ``ehss-rt run --clock virtual`` runs for each point, in
the same order and with the same float arithmetic: the simulated plant's read (zero-order
hold, RK4 substeps, the input disturbance, sensor delay, noise and quantisation), the control
law, the supervisor (start-up gating, ramp-in, clamp, slew, the position, velocity and
non-finite limits, latched trips), the valve write, the reference's start at enable, and the
metrics over the live cycles (ehss_rt.report.metrics_from_columns).

The plant's input, right-hand side and stops are not written here: they are the numpy forms
generated from the one set of equations the scalar step is generated from
(ehss_rt.plant.equations). Nor are the laws' updates (STA, differentiator, STA+DO's observer,
NTSM's surface, PID): their numpy forms, the one-period case, are generated from the
templates the scalar laws' step() come from (ehss_rt.control.equations); the classes here only
hold the arrays. What is still written twice, left for a later change: the supervisor's
checks in ``simulate`` (start-up gating, ramp-in, clamp, slew, the limits, latched trips)
beside ehss_rt.core.safety.Supervisor.check. Every constant is read from the scalar objects
built for each point (FullPlant._c, IntervalPlant._c, the laws' gains, the Supervisor's
limits), so the derived numbers have one definition. tests/sweep/test_batch_equivalence.py
runs random points of each controller through both and keeps the twins honest.

The engine handles what the sweep uses: the amplifier front end, the step reference, the
Euler forms of the STA and of the differentiator, no operator stop. Anything else is refused
with a ConfigError before work starts (``check_supported``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ehss_rt.config import B0_FROM_PLANT_FILE, ConfigError
from ehss_rt.control import equations as equations_control
from ehss_rt.metrics import SETTLING_BAND
from ehss_rt.plant import b0_from_plant_file, equations
from ehss_rt.runner import command_limit

TRIP_NONE, TRIP_POSITION, TRIP_VELOCITY, TRIP_NOT_FINITE, TRIP_REFUSED = 0, 1, 2, 3, 4
TRIP_NAMES = ("", "position_limit", "velocity_limit", "not_finite", "refused")

STARTING, RUNNING, TRIPPED = 0, 1, 3  # ehss_rt.core.safety's states that a sweep point can be in

# Keys whose value shapes the computation: one batch holds points that agree on all of them.
STRUCTURE_KEYS: tuple[tuple[str, ...], ...] = (
    ("loop", "rate_hz"), ("loop", "duration_s"), ("plant", "model"), ("plant", "front_end"),
    ("plant", "substeps"), ("plant", "force"), ("plant", "pressure_dynamics"),
    ("controller", "kind"), ("controller", "sta", "discretization"),
    ("controller", "sta", "anti_windup"), ("controller", "differentiator", "discretization"),
    ("controller", "do", "form"), ("controller", "ntsm", "velocity"), ("reference", "kind"),
    ("disturbance", "kind"),
)


def _get(cfg: dict[str, Any], path: tuple[str, ...]) -> Any:
    node: Any = cfg
    for part in path:
        if not isinstance(node, dict) or part not in node:
            return None  # a key this version of the schema does not have
        node = node[part]
    return node


def structure(cfg: dict[str, Any]) -> tuple[Any, ...]:
    return tuple(_get(cfg, p) for p in STRUCTURE_KEYS)


def check_supported(cfg: dict[str, Any]) -> None:
    """Refuse, in one line, a config the batch engine does not simulate as the loop would."""
    def no(what: str) -> None:
        raise ConfigError(f"sweep: {what} is not supported by the batch engine")

    if cfg["sensor"]["driver"] != "sim" or cfg["valve"]["driver"] != "sim" or cfg["hil"]["server"]:
        no("a driver other than the simulated plant")
    if cfg["plant"]["front_end"] != "amplifier":
        no("plant.front_end = 'coil'")
    if cfg["reference"]["kind"] != "step":
        no(f"reference.kind = {cfg['reference']['kind']!r} (only 'step')")
    c = cfg["controller"]
    if c["sta"]["discretization"] != "euler" or c["differentiator"]["discretization"] != "euler":
        no("the implicit discretisation")
    if cfg["safety"]["frozen_cycles"]:
        no("safety.frozen_cycles")
    if cfg["loop"]["rate_hz"] * 1e-3 != 1.0:
        no("a rate other than 1 kHz (the plant's nominal step)")


# ---- plants ---------------------------------------------------------------------------


class _Rk4Batch:
    """Fixed-step RK4 over a (states x N) array, as the scalar plants' step(): the input
    held, ceil(dt / h_max) substeps, the stops after each substep. The input, right-hand
    side and stops are the numpy forms generated from the plant's one set of equations
    (ehss_rt.plant.equations)."""

    model: equations.Model

    def __init__(self, plants: Sequence[Any], **flags: bool) -> None:
        c = np.array([p._c for p in plants], dtype=float).T  # constants x N
        self.c = [c[j].copy() for j in range(c.shape[0])]
        # The plant's own substep (shorter where Coulomb friction is stiff), the shortest
        # of any point's: the batch steps all points alike.
        self.inv_h_max = max(p._inv_h_max for p in plants)
        self._iref, self._rhs, self._limit = equations.batch(self.model, **equations.flags_of(
            True, plants[0]._signed, **flags))
        self.initial = np.array([p.state() for p in plants], dtype=float).T.copy()
        n, n_states = len(plants), len(self.model.states)
        self.k = [np.empty((n_states, n)) for _ in range(4)]
        self.stage = np.empty((n_states, n))
        self.reset()

    def reset(self) -> None:
        self.x = self.initial.copy()

    @property
    def position(self) -> np.ndarray:
        return self.x[self.model.states.index(self.POSITION)]

    @property
    def velocity(self) -> np.ndarray:
        return self.x[self.model.states.index(self.POSITION) + 1]

    def step(self, u: np.ndarray, dt_s: float) -> None:
        nsub = int(dt_s * self.inv_h_max - 1e-6) + 1
        h = dt_s / nsub
        hh = 0.5 * h
        h6 = h / 6.0
        c, rhs = self.c, self._rhs
        iref = self._iref(u, c)
        x = self.x
        k1, k2, k3, k4 = self.k
        y = self.stage
        for _ in range(nsub):
            rhs(x, iref, k1, c)
            np.multiply(k1, hh, out=y)
            y += x
            rhs(y, iref, k2, c)
            np.multiply(k2, hh, out=y)
            y += x
            rhs(y, iref, k3, c)
            np.multiply(k3, h, out=y)
            y += x
            rhs(y, iref, k4, c)
            k2 += k3
            k2 *= 2.0
            k2 += k1
            k2 += k4
            k2 *= h6
            x += k2
            self._limit(x, c)


class FullBatch(_Rk4Batch):
    """FullPlant (ehss_rt.plant.full) over N points: its step() with arrays."""

    model = equations.FULL
    POSITION = "xl"

    def __init__(self, plants: Sequence[Any]) -> None:
        c23 = [p._c[23] for p in plants]  # friction and dead band, where any point has them
        c24 = [p._c[24] for p in plants]
        super().__init__(plants, friction=any(v > 0.0 for v in c23),
                         dead_band=any(v > 0.0 for v in c24))


class IntervalBatch(_Rk4Batch):
    """IntervalPlant (Eq. 23, ehss_rt.plant.interval) over N points."""

    model = equations.INTERVAL
    POSITION = "x5"


def make_batch_plant(cfgs: Sequence[dict[str, Any]]) -> FullBatch | IntervalBatch:
    from ehss_rt.plant import make_plant

    plants = [make_plant({**cfg["plant"], "_base_dir": cfg.get("_base_dir", "")})
              for cfg in cfgs]
    return IntervalBatch(plants) if cfgs[0]["plant"]["model"] == "interval" else FullBatch(plants)


def identify_input_gain(cfgs: Sequence[dict[str, Any]], u_v: float | None = None,
                        seconds: float = 2.0, dt_s: float = 1e-3) -> np.ndarray:
    """ehss_rt.plant.identify_input_gain for every point at once."""
    from ehss_rt.plant import IDENTIFY_U_V, make_plant

    u_v = IDENTIFY_U_V if u_v is None else u_v
    plant = make_batch_plant(cfgs)
    # as the scalar test: a leg ends on its velocity when the load comes within 10 mm of an end
    stroke_m = np.array([make_plant({**c["plant"], "_base_dir": c.get("_base_dir", "")})
                         .params.stroke for c in cfgs])
    gains = []
    n = len(cfgs)
    for sign in (1.0, -1.0):
        plant.reset()
        u = np.full(n, sign * u_v)
        gain = np.zeros(n)
        ended = np.zeros(n, dtype=bool)
        for _ in range(round(seconds / dt_s)):
            plant.step(u, dt_s)
            pos = plant.position
            leaving = ~ended & ((pos < 0.01) | (pos > stroke_m - 0.01))
            gain[leaving] = plant.velocity[leaving] / (sign * u_v)
            ended |= leaving
            if ended.all():
                break
        gain[~ended] = plant.velocity[~ended] / (sign * u_v)
        gains.append(gain)
    return 0.5 * (gains[0] + gains[1])


# ---- control laws -------------------------------------------------------------------


class StaBatch:
    """SuperTwisting.update (Eq. 38, Euler) with its anti-windup, over N points: the numpy
    form generated from the law's one template (ehss_rt.control.equations.STA)."""

    def __init__(self, laws: Sequence[Any]) -> None:
        law = equations_control.STA
        # the gains in the template's order, one array each, read from the scalar laws
        self.gains = [np.array([getattr(s, attr) for s in laws]) for attr in law.gains.values()]
        self.h = laws[0].dt_s
        self.v = np.zeros(len(laws))
        self._update = equations_control.batch(law, IMPLICIT=False,
                                               ANTI_WINDUP=laws[0].anti_windup)

    def reset(self, mask: np.ndarray) -> None:
        self.v[mask] = 0.0

    def update(self, s: np.ndarray, offset: np.ndarray | float) -> np.ndarray:
        return self._update(self, s, offset)  # type: ignore[no-any-return]


class DiffBatch:
    """LevantDifferentiator.step (Eq. 40, Euler) over N points: the numpy form generated
    from the law's one template (ehss_rt.control.equations.DIFFERENTIATOR)."""

    def __init__(self, diffs: Sequence[Any]) -> None:
        law = equations_control.DIFFERENTIATOR
        self.gains = [np.array([getattr(d, attr) for d in diffs]) for attr in law.gains.values()]
        self.h = diffs[0].dt_s
        n = len(diffs)
        self.z = np.zeros(n)
        self.v = np.zeros(n)
        self.started = np.zeros(n, dtype=bool)
        self._step = equations_control.batch(law, IMPLICIT=False)

    def reset(self, mask: np.ndarray) -> None:
        self.started[mask] = False

    def step(self, f: np.ndarray) -> np.ndarray:
        return self._step(self, f)  # type: ignore[no-any-return]


class StaLaw:
    def __init__(self, laws: Sequence[Any]) -> None:
        self.sta = StaBatch(laws)

    def reset(self, mask: np.ndarray) -> None:
        self.sta.reset(mask)

    def step(self, ref: np.ndarray, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        return self.sta.update(pos - ref, 0.0)  # Eq. 34, 38


class StaDoLaw:
    """StaDo.step (Eq. 39-42; practical or paper form) over N points: the numpy form
    generated from the law's one template (ehss_rt.control.equations.STA_DO)."""

    def __init__(self, laws: Sequence[Any]) -> None:
        self.sta = StaBatch([law.sta for law in laws])
        self.diff = DiffBatch([law.diff for law in laws])
        law = equations_control.STA_DO
        self.gains = [np.array([getattr(x, attr) for x in laws]) for attr in law.gains.values()]
        n = len(laws)
        self.rho_hat = np.zeros(n)
        self.u_prev = np.zeros(n)
        self._step = equations_control.batch(law, PAPER=laws[0]._paper)

    def applied(self, u_out: np.ndarray) -> None:
        """The loop reports what the valve got: the observer's known input (Eq. 41)."""
        self.u_prev = u_out

    def reset(self, mask: np.ndarray) -> None:
        self.sta.reset(mask)
        self.diff.reset(mask)
        self.rho_hat[mask] = 0.0
        self.u_prev[mask] = 0.0

    def step(self, ref: np.ndarray, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        return self._step(self, ref, pos, vel)  # type: ignore[no-any-return]


class NtsmLaw:
    """NtsmSta.step (Eq. 43, 44) over N points: the numpy form generated from the law's one
    template (ehss_rt.control.equations.NTSM)."""

    def __init__(self, laws: Sequence[Any]) -> None:
        self.sta = StaBatch([law.sta for law in laws])
        self.diff = DiffBatch([law.diff for law in laws])
        law = equations_control.NTSM
        self.gains = [np.array([getattr(x, attr) for x in laws]) for attr in law.gains.values()]
        self.true_velocity = laws[0]._true_velocity
        self._step = equations_control.batch(law)

    def reset(self, mask: np.ndarray) -> None:
        self.sta.reset(mask)
        self.diff.reset(mask)

    def step(self, ref: np.ndarray, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        return self._step(self, ref, pos, vel)  # type: ignore[no-any-return]


class PidLaw:
    """Pid.step over N points: the numpy form generated from the law's one template
    (ehss_rt.control.equations.PID)."""

    def __init__(self, laws: Sequence[Any]) -> None:
        law = equations_control.PID
        self.gains = [np.array([getattr(x, attr) for x in laws]) for attr in law.gains.values()]
        self.dt = laws[0].dt_s
        n = len(laws)
        self.integral = np.zeros(n)
        self.x_f = np.zeros(n)
        self.started = np.zeros(n, dtype=bool)
        self._step = equations_control.batch(law)

    def reset(self, mask: np.ndarray) -> None:
        self.integral[mask] = 0.0
        self.x_f[mask] = 0.0
        self.started[mask] = False

    def step(self, ref: np.ndarray, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        return self._step(self, ref, pos, vel)  # type: ignore[no-any-return]


LAWS = {"sta": StaLaw, "sta_do": StaDoLaw, "ntsm": NtsmLaw, "pid": PidLaw}


def make_laws(cfgs: Sequence[dict[str, Any]]) -> tuple[Any, np.ndarray]:
    """The batch law and a mask of the points whose law could not be built (refused, as the
    runner refuses them: STA+DO with an identified b0 <= 0)."""
    from ehss_rt.control import make_controller

    kind = cfgs[0]["controller"]["kind"]
    n = len(cfgs)
    refused = np.zeros(n, dtype=bool)
    ctrl_cfgs = [cfg["controller"] for cfg in cfgs]
    if kind == "sta_do":
        from_file: dict[str, float] = {}  # the identified file's b0, one test per file
        for i, c in enumerate(ctrl_cfgs):
            if c["do"]["b0"] == B0_FROM_PLANT_FILE:
                plant_cfg = {**cfgs[i]["plant"], "_base_dir": cfgs[i].get("_base_dir", "")}
                key = f"{plant_cfg['_base_dir']}|{plant_cfg.get('parameters')}"
                if key not in from_file:
                    from_file[key] = b0_from_plant_file(plant_cfg)
                ctrl_cfgs[i] = {**c, "do": {**c["do"], "b0": from_file[key]}}
        need = [i for i, c in enumerate(ctrl_cfgs) if c["do"]["b0"] is None]
        if need:
            b0 = identify_input_gain([cfgs[i] for i in need])
            for i, g in zip(need, b0.tolist(), strict=True):
                ctrl_cfgs[i] = {**ctrl_cfgs[i], "do": {**ctrl_cfgs[i]["do"], "b0": g}}
    laws = []
    fallback = None
    for i, (cfg, ccfg) in enumerate(zip(cfgs, ctrl_cfgs, strict=True)):
        dt_s = 1.0 / cfg["loop"]["rate_hz"]
        u_max = command_limit(cfg).u_max_v  # the runner's one limit, for the anti-windup
        try:
            law = make_controller(ccfg, dt_s, u_max)
            fallback = fallback or (ccfg, dt_s, u_max)
        except ValueError:
            refused[i] = True
            law = None
        laws.append(law)
    if fallback is None:  # every point refused: any law keeps the arrays in shape
        ccfg = {**ctrl_cfgs[0], "do": {**ctrl_cfgs[0]["do"], "b0": 1.0}}
        fallback = (ccfg, 1.0 / cfgs[0]["loop"]["rate_hz"], cfgs[0]["safety"]["u_max_v"])
    stand_in = make_controller(*fallback)
    laws = [stand_in if law is None else law for law in laws]
    return LAWS[kind](laws), refused


# ---- the run ------------------------------------------------------------------------


class Supervisors:
    """The Supervisor's limits for every point (read from ehss_rt.core.safety.Supervisor)."""

    def __init__(self, cfgs: Sequence[dict[str, Any]], dt_s: float) -> None:
        from ehss_rt.core.safety import Supervisor

        sups = []
        for cfg in cfgs:  # as the runner builds it: the one command limit of the run
            limit = command_limit(cfg)
            sups.append(Supervisor({**cfg["safety"], "u_max_v": limit.u_max_v,
                                    "slew_v_per_s": limit.slew_v_per_s}, dt_s, None))
        self.u_max = np.array([s.u_max for s in sups])
        self.pos_min = np.array([s.pos_min for s in sups])
        self.pos_max = np.array([s.pos_max for s in sups])
        self.vel_max = np.array([s.vel_max for s in sups])
        self.slew = np.array([s.slew_per_cycle for s in sups])
        self.healthy_needed = np.array([s.healthy_needed for s in sups])
        self.ramp_step = np.array([s.ramp_step for s in sups])


class SensorModel:
    """SimPlant.read's delay, noise and quantisation (drivers/sim.py) over N points."""

    CHUNK = 1024

    def __init__(self, cfgs: Sequence[dict[str, Any]], initial: np.ndarray) -> None:
        self.noise_m = np.array([cfg["sensor"]["noise_m"] for cfg in cfgs])
        self.quantum = np.array([cfg["sensor"]["quantum_m"] for cfg in cfgs])
        self.delay = np.array([cfg["sensor"]["delay_cycles"] for cfg in cfgs], dtype=int)
        self.seeds = [cfg["sensor"]["noise_seed"] for cfg in cfgs]
        self.noisy = np.flatnonzero(self.noise_m > 0.0)
        self.gens = {int(i): np.random.default_rng(self.seeds[i]) for i in self.noisy}
        self.depth = int(self.delay.max()) + 1
        n = len(cfgs)
        self.hist_x0 = initial.copy()
        self.hist_x = np.repeat(initial[None, :], self.depth, axis=0)
        self.hist_v = np.zeros((self.depth, n))
        self.cols = np.arange(n)
        self.noise = np.zeros((self.CHUNK, n))
        self.any_q = bool((self.quantum > 0.0).any())
        self.q_safe = np.where(self.quantum > 0.0, self.quantum, 1.0)

    def read(self, k: int, x: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.depth > 1:
            slot = k % self.depth
            self.hist_x[slot] = x
            self.hist_v[slot] = v
            back = k - self.delay
            idx = back % self.depth
            early = back < 0  # before the history fills: the rest state (as SimPlant.open)
            x = np.where(early, self.hist_x0, self.hist_x[idx, self.cols])
            v = np.where(early, 0.0, self.hist_v[idx, self.cols])
        if self.noisy.size:
            j = k % self.CHUNK
            if j == 0:  # the same stream as SimPlant's one draw of n: PCG64 in order
                for i, gen in self.gens.items():
                    self.noise[:, i] = gen.standard_normal(self.CHUNK) * self.noise_m[i]
            x = x + self.noise[j]
        if self.any_q:
            xq = np.floor(x / self.q_safe + 0.5) * self.q_safe
            x = np.where(self.quantum > 0.0, xq, x)
        return x, v


def simulate(cfgs: Sequence[dict[str, Any]], trace: bool = False,
             progress: Callable[[float], None] | None = None) -> dict[str, np.ndarray]:
    """Run every point (configs that share ``structure``); per-point metrics as arrays.

    Keys: the metrics of ehss_rt.metrics.compute_metrics (settling_time_s NaN when not
    settled), ``cycles_live``, ``final_error_m``, ``trip`` (TRIP_* codes), ``trip_t_s``;
    with ``trace``, also ``t_s``, ``position_m``, ``reference_m``, ``u_out_v`` (cycles x N).
    """
    for cfg in cfgs:
        check_supported(cfg)
    first = structure(cfgs[0])
    if any(structure(cfg) != first for cfg in cfgs):
        raise ValueError("simulate: the points of one batch must share their structure")
    n = len(cfgs)
    cfg0 = cfgs[0]
    rate = cfg0["loop"]["rate_hz"]
    period_ns = round(1e9 / rate)
    dt = period_ns * 1e-9  # the loop's dt_s
    period_s = 1.0 / rate  # SimPlant's period_s
    n_cycles = round(cfg0["loop"]["duration_s"] * rate)

    plant = make_batch_plant(cfgs)
    law, refused = make_laws(cfgs)
    sup = Supervisors(cfgs, dt)
    sensor = SensorModel(cfgs, plant.position.copy())
    dist_on = cfg0["disturbance"]["kind"] == "sine"
    dist_a = np.array([cfg["disturbance"]["amplitude_v"] if dist_on else 0.0 for cfg in cfgs])
    dist_w = np.array([2.0 * math.pi * cfg["disturbance"]["frequency_hz"] for cfg in cfgs])
    ref_cfg = [cfg["reference"] for cfg in cfgs]
    relative = np.array([r["relative"] for r in ref_cfg])
    ref_offset = np.array([r["offset_m"] for r in ref_cfg])
    ref_amp = np.array([r["amplitude_m"] for r in ref_cfg])
    ref_start = np.array([r["start_s"] for r in ref_cfg])

    state = np.full(n, STARTING)
    trip = np.where(refused, TRIP_REFUSED, TRIP_NONE)
    state[refused] = TRIPPED  # never enabled
    trip_t = np.full(n, np.nan)
    healthy = np.zeros(n, dtype=int)
    enabled = np.zeros(n, dtype=bool)
    command = np.zeros(n)
    last_pos = np.full(n, np.nan)
    last_stamp = np.zeros(n, dtype=np.int64)
    ramp = np.zeros(n)
    last_out = np.zeros(n)
    base = np.full(n, np.nan)
    t_enable = np.zeros(n)
    sim_t = 0.0

    # metrics, accumulated over the live cycles
    n_live = np.zeros(n, dtype=int)
    k_first = np.full(n, -1)
    x_from = np.full(n, np.nan)
    x_to = np.full(n, np.nan)
    k_last_out = np.full(n, -1)
    out_now = np.zeros(n, dtype=bool)
    excursion = np.full(n, -np.inf)
    u2 = np.zeros(n)
    u_inf = np.zeros(n)
    e1 = np.zeros(n)
    tv = np.zeros(n)
    u_prev_live = np.zeros(n)
    e_last = np.full(n, np.nan)
    n_max_live = max(n_cycles, 1)
    ring_len = math.ceil(0.1 * n_max_live) + 1
    ring = np.zeros((ring_len + 1, n))  # the last row takes the writes of non-live points
    cols = np.arange(n)
    traces: dict[str, np.ndarray] = {}
    if trace:
        traces = {name: np.full((n_cycles, n), np.nan)
                  for name in ("position_m", "reference_m", "u_out_v")}
    report_every = max(1, n_cycles // 100)

    with np.errstate(all="ignore"):  # a point that ran away is tripped; its NaNs are its own
        for k in range(n_cycles):
            t_s = k * dt
            # -- read: SimPlant advances the plant over the period, command held
            if k:
                u_in = np.where(enabled, command + dist_a * np.sin(dist_w * sim_t), 0.0)
                plant.step(u_in, period_s)
                sim_t += period_s
            stamp = round(sim_t * 1e9)
            pos, vel = sensor.read(k, plant.position, plant.velocity)
            # -- control: the law runs while the valve is live
            ref = np.where(t_s - t_enable >= ref_start, base + ref_offset + ref_amp,
                           base + ref_offset)
            live_before = state == RUNNING
            u_cmd = law.step(ref, pos, vel)
            u_cmd = np.where(live_before, u_cmd, 0.0)
            # -- safety: Supervisor.check
            active = state < TRIPPED
            finite = np.isfinite(pos)
            bad_nf = active & ~finite
            bad_pos = active & finite & ((pos < sup.pos_min) | (pos > sup.pos_max))
            last = last_pos
            last_pos = np.where(finite, pos, last_pos)
            bad = bad_nf | bad_pos
            starting = active & ~bad & (state == STARTING)
            running = active & ~bad & (state == RUNNING)
            enable_now = np.zeros(n, dtype=bool)
            if starting.any():
                last_stamp = np.where(starting, stamp, last_stamp)
                healthy = np.where(starting, healthy + 1, healthy)
                enable_now = starting & (healthy >= sup.healthy_needed)
                state = np.where(enable_now, RUNNING, state)
                enabled = enabled | enable_now
            elapsed = stamp - last_stamp
            velocity = np.where(elapsed > 0, (pos - last) * 1e9 / np.maximum(elapsed, 1), 0.0)
            velocity = np.where(np.isnan(velocity), 0.0, velocity)
            last_stamp = np.where(running, stamp, last_stamp)
            bad_vel = running & ~((-sup.vel_max <= velocity) & (velocity <= sup.vel_max))
            bad_u = running & ~bad_vel & ~np.isfinite(u_cmd)
            ok = running & ~bad_vel & ~bad_u
            r_new = np.clip(ramp + sup.ramp_step, 0.0, 1.0)
            ramp = np.where(ok, r_new, ramp)
            u = np.clip(np.where(ok, u_cmd, 0.0) * ramp, -sup.u_max, sup.u_max)
            u = np.clip(u, last_out - sup.slew, last_out + sup.slew)
            last_out = np.where(ok, u, last_out)
            u_out = np.where(ok, u, 0.0)
            newly = bad | bad_vel | bad_u
            if newly.any():
                trip = np.where(newly, np.select(
                    [bad_nf, bad_pos, bad_vel, bad_u],
                    [TRIP_NOT_FINITE, TRIP_POSITION, TRIP_VELOCITY, TRIP_NOT_FINITE]), trip)
                trip_t = np.where(newly, t_s, trip_t)
                state = np.where(newly, TRIPPED, state)
                enabled = enabled & ~newly  # valve.safe(): 0 V, disabled
                command = np.where(newly, 0.0, command)
                last_out = np.where(newly, 0.0, last_out)
            # -- write
            command = np.where(ok, u_out, command)
            applied = getattr(law, "applied", None)
            if applied is not None:
                applied(u_out)  # what the valve got (0 V while not live)
            # -- the reference starts at enable, from the measured position
            if enable_now.any():
                t_enable = np.where(enable_now, t_s, t_enable)
                base = np.where(enable_now, np.where(relative, pos, 0.0), base)
                law.reset(enable_now)
                x_to = base + ref_offset + ref_amp
            # -- metrics over the live cycles (state running, reference defined)
            live = (state == RUNNING) & np.isfinite(ref)
            if live.any():
                fresh = live & (k_first < 0)
                if fresh.any():
                    k_first = np.where(fresh, k, k_first)
                    x_from = np.where(fresh, pos, x_from)
                step_m = x_to - x_from
                band = SETTLING_BAND * np.abs(step_m)
                outside = np.abs(pos - x_to) > band
                k_last_out = np.where(live & outside, k, k_last_out)
                out_now = np.where(live, outside, out_now)
                direction = np.where(step_m > 0.0, 1.0, -1.0)
                excursion = np.where(live, np.maximum(excursion, direction * (pos - x_to)),
                                     excursion)
                u2 = np.where(live, u2 + u_out * u_out, u2)
                u_inf = np.where(live, np.maximum(u_inf, np.abs(u_out)), u_inf)
                abs_e = np.abs(pos - ref)
                e1 = np.where(live, e1 + abs_e, e1)
                tv = np.where(live & (n_live > 0), tv + np.abs(u_out - u_prev_live), tv)
                u_prev_live = np.where(live, u_out, u_prev_live)
                e_last = np.where(live, abs_e, e_last)
                ring[np.where(live, n_live % ring_len, ring_len), cols] = abs_e
                n_live = n_live + live
            if trace:
                traces["position_m"][k] = pos
                traces["reference_m"][k] = ref
                traces["u_out_v"][k] = u_out
            if progress is not None and k % report_every == 0:
                progress(k / n_cycles)

    out = _finish(n_live, k_first, k_last_out, out_now, x_from, x_to, excursion, u2, u_inf,
                  e1, tv, e_last, ring, ring_len, dt)
    out["trip"] = trip
    out["trip_t_s"] = trip_t
    if trace:
        out["t_s"] = np.arange(n_cycles) * dt
        out.update(traces)
    if progress is not None:
        progress(1.0)
    return out


def _finish(n_live: np.ndarray, k_first: np.ndarray, k_last_out: np.ndarray,
            out_now: np.ndarray, x_from: np.ndarray, x_to: np.ndarray, excursion: np.ndarray,
            u2: np.ndarray, u_inf: np.ndarray, e1: np.ndarray, tv: np.ndarray,
            e_last: np.ndarray, ring: np.ndarray, ring_len: int,
            dt: float) -> dict[str, np.ndarray]:
    """compute_metrics' definitions on the accumulated sums (NaN where fewer than 2 live)."""
    n = n_live.size
    enough = n_live >= 2
    settled = enough & ~out_now
    settling = np.where(k_last_out < 0, 0.0, (k_last_out + 1) * dt - k_first * dt)
    settling = np.where(settled, settling, np.nan)
    step = np.abs(x_to - x_from)
    overshoot = np.maximum(0.0, excursion) / step * 100.0
    sse = np.full(n, np.nan)
    for i in np.flatnonzero(enough):
        m = int(n_live[i])
        tail = max(1, math.ceil(0.1 * m))
        idx = [(j % ring_len) for j in range(m - tail, m)]
        sse[i] = float(np.mean(ring[idx, i]))
    nan = np.nan
    return {
        "cycles_live": n_live,
        "settled": settled,
        "settling_time_s": settling,
        "overshoot_pct": np.where(enough, overshoot, nan),
        "steady_state_error_m": sse,
        "u_l2_sum": np.where(enough, np.sqrt(u2), nan),
        "u_l2_int": np.where(enough, np.sqrt(u2 * dt), nan),
        "u_inf": np.where(enough, u_inf, nan),
        "e_l1_sum": np.where(enough, e1, nan),
        "e_l1_int": np.where(enough, e1 * dt, nan),
        "u_total_variation": np.where(enough, tv, nan),
        "final_error_m": np.where(enough, e_last, nan),
    }
