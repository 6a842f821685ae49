"""Nonlinear model predictive control (NMPC) on CasADi: the control engineer's standard answer.

A peer baseline for the fixed-time experts: at every control period, from the measured plant state
``x = e + x_ref(t)``, solve

    min   sum_{k=1..N} sum_i q_i ((X_k - X_ref,k)_i / eps_i)^2
        + sum_{k=0..N-1} sum_j [ r_j ((U_k - U_ref,k)_j / u_scale_j)^2 + r_rate_j ((U_k - U_{k-1})_j / u_scale_j)^2 ]
        + (q_terminal - 1) sum_i q_i ((X_N - X_ref,N)_i / eps_i)^2
    s.t.  X_0 = x,   X_{k+1} = F(X_k, U_k + d_hat),   |U_k,j| <= u_max_j

by *multiple shooting* (states and inputs of all ``N`` stages are decision variables, the model
an equality constraint per stage) and apply ``U_0``. ``F`` is the plant's **sampled** model, the
zero-order hold over ``dt`` that :mod:`chained_env.dynamics` integrates, with the input
``w = U + d_hat`` held (paper eq. 5 with ``d`` constant over a period)::

    x1+ = x1 + x2 dt + w1 dt^2/2             x2+ = x2 + w1 dt
    x3+ = x3 + x4 x2 dt + (x4 w1 + x2 w2) dt^2/2 + w1 w2 dt^3/3             x4+ = x4 + w2 dt

exact for x1, x2, x4 and exact for x3 as well (x3' = x4 x2 is a polynomial in s over the period:
no quadrature error, the env's ``"exact"`` step with ``d = 0`` agrees to round-off).

- ``u_scale`` is ``u_max`` unless given; ``eps`` are the success bands of
  :func:`chained_env.metrics.default_band` at ``dt`` (the errors are weighted relative to what
  "settled" means); ``U_ref`` is the reference's feedforward
  ``u_ref(t + k dt)`` (input effort is the deviation from it), ``X_ref`` the reference states.
- Disturbance (``disturbance=``): ``"nominal"`` predicts with ``d_hat = 0``; ``"estimate"`` uses
  the one-step estimate of :class:`baselines.implicit.ImplicitFixedTimeExpert` (the previous
  period's mean disturbance read from the measured x2 and x4, clipped at the declared bounds; the
  d2 part linearly extrapolated, ``2 m2_k - m2_{k-1}``), held over the horizon.
- Warm start: the previous solution shifted by one stage (primal and dual), the last stage
  repeated; the first solve of an episode starts from the reference trajectory.
- Fallbacks, counted in :attr:`NonlinearMPC.counters`: a failed solve (solver status not
  successful, an exception, or a non-finite result) applies the previous solution's next input
  (shifted, as often as that solution has stages left); without one, the memoryless implicit
  expert's control; if that is not finite (or the observation is not), the clipped feedforward
  ``clip(u_ref - d_hat, -u_max, u_max)``.

Memory (the warm start and the estimate) travels through ``predict``'s ``state`` as one float64
row per env, reset by ``episode_start``, as in SB3's recurrent policies; each row is solved on its
own, so a batch gives the very same actions as its rows one by one. Solve times (wall clock of the
solver call, per row and control period) are kept in :attr:`NonlinearMPC.solve_times`;
:meth:`NonlinearMPC.solve_time_summary` gives mean, p99 and max against ``dt``.

CasADi is an optional extra: ``pip install "chained-env[mpc]"``. It is imported on construction,
not with :mod:`baselines`. The solvers are plugins of the CasADi wheel; nothing is downloaded.
See ``docs/nmpc.md`` for the horizon, weights and solver choice, with measurements.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from chained_env.metrics import default_band
from chained_env.references import Reference

from .policy import ChainedPolicy, EnvFacts, bounded_facts, unpack_obs

__all__ = ["DISTURBANCE_MODES", "OUTCOMES", "SOLVERS", "NonlinearMPC", "import_casadi", "solve_time_summary"]

#: Solvers (names of this module, each a CasADi plugin shipped in the wheel).
SOLVERS = ("fatrop", "sqp_qrqp", "ipopt")
DISTURBANCE_MODES = ("nominal", "estimate")
#: Memory columns before the warm start: samples seen, previous x2, x4, applied u1, u2, previous
#: mean of d2, whether a solution is stored, how many times it has been shifted since it was solved.
HEAD_FIELDS = ("n_seen", "x2", "x4", "u1", "u2", "m2", "has_solution", "shifts")
COUNTERS = ("steps", "solves", "failures", "fallback_shifted", "fallback_expert", "fallback_feedforward")
#: What each row did in a control period (codes of :attr:`NonlinearMPC.outcomes`).
OUTCOMES = ("solved", "shifted", "expert", "feedforward")

INSTALL_HINT = 'NonlinearMPC needs CasADi: pip install "chained-env[mpc]" (or pip install "casadi>=3.6")'


def import_casadi():
    """``casadi``, or an ``ImportError`` with the install hint."""
    try:
        import casadi
    except ImportError as err:  # pragma: no cover - exercised by monkeypatching in the tests
        raise ImportError(INSTALL_HINT) from err
    return casadi


def _number(name: str, v, lo: float, hi: float = math.inf, lo_open: bool = False) -> float:
    ok = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and math.isfinite(v)
    if ok:
        ok = (v > lo if lo_open else v >= lo) and v <= hi
    if not ok:
        rng = f"{'(' if lo_open else '['}{lo}, {hi}{']' if math.isfinite(hi) else ')'}"
        raise ValueError(f"`{name}` must be a finite number in {rng}, got {v!r}")
    return float(v)


def _weights(name: str, v, n: int) -> np.ndarray:
    try:
        arr = np.broadcast_to(np.asarray(v, dtype=np.float64).reshape(-1), (n,)).copy()
    except (TypeError, ValueError):
        raise ValueError(f"`{name}` must be a number or {n} numbers >= 0, got {v!r}") from None
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(f"`{name}` must be a number or {n} finite numbers >= 0, got {v!r}")
    return arr


class NonlinearMPC(ChainedPolicy):
    """Multiple-shooting NMPC on the sampled model (see the module docstring for the problem).

    :param horizon: prediction horizon ``N`` in control periods, an int in [1, 200].
    :param q: weights of the four errors, each relative to its band ``eps_i`` (number or 4, >= 0,
        not all 0).
    :param r: weights of the input deviation from the feedforward, relative to ``u_max`` (number or 2, >= 0).
    :param r_rate: weights of the input change between stages (and from the applied input), relative
        to ``u_max`` (number or 2, >= 0).
    :param q_terminal: the terminal stage's error weight is ``q_terminal * q``, >= 0.
    :param disturbance: ``"nominal"`` (predict with ``d = 0``) or ``"estimate"`` (the implicit
        expert's one-step estimate, held over the horizon).
    :param solver: ``"fatrop"`` (structure-exploiting interior point for optimal control, the
        default: fastest worst case, no failures in the measurements of ``docs/nmpc.md``),
        ``"sqp_qrqp"`` (CasADi's SQP with its active-set QP solver qrqp: the fastest mean at short
        horizons, but slow and failing with many active input bounds at long ones) or ``"ipopt"``.
    :param max_iter: solver iterations per control period, an int >= 1 (a solve that runs out is a
        failure and falls back).
    :param tol: solver tolerance (> 0).
    :param dt: the env's control period in s, in (0, 1].
    :param u_max: the env's physical bound per input, > 0: the input bounds of the problem.
    :param d1max: declared bound of ``|d1|``, >= 0 (the estimate's clip).
    :param d2max: declared bound of ``|d2|``, >= 0.
    :param reference: the env's :class:`~chained_env.references.Reference` (``for_env`` hands it);
        ``None``: predict the reference with the observed ``u_ref`` held over the horizon.
    :param band: the error scales ``eps (4,)`` of the cost; ``None``: ``default_band(dt)``.
    :param u_scale: the input scales of the cost (number or 2, > 0); ``None``: ``u_max`` (give it when
        ``u_max`` is huge, "unsaturated", so that the effort weights keep their meaning).
    :param snap_time: snap the float32 observed ``t`` to the nearest multiple of ``dt`` (within
        ``0.1 dt``), as the implicit expert does.
    :param solver_options: extra CasADi options merged into the solver's (advanced).
    """

    def __init__(
        self,
        *,
        horizon: int = 10,
        q: float | tuple[float, ...] = 1.0,
        r: float | tuple[float, float] = 1e-4,
        r_rate: float | tuple[float, float] = 0.0,
        q_terminal: float = 1.0,
        disturbance: str = "estimate",
        solver: str = "fatrop",
        max_iter: int = 50,
        tol: float = 1e-8,
        dt: float = 1e-2,
        u_max: float | tuple[float, float] = (50.0, 2500.0),
        d1max: float = 1.0,
        d2max: float = 10.0,
        reference: Reference | None = None,
        band: tuple[float, float, float, float] | None = None,
        u_scale: float | tuple[float, float] | None = None,
        snap_time: bool = True,
        solver_options: dict[str, Any] | None = None,
    ):
        super().__init__(u_max)
        if not (isinstance(horizon, (int, np.integer)) and not isinstance(horizon, bool) and 1 <= horizon <= 200):
            raise ValueError(f"`horizon` must be an int in [1, 200] (control periods), got {horizon!r}")
        if not (isinstance(max_iter, (int, np.integer)) and not isinstance(max_iter, bool) and max_iter >= 1):
            raise ValueError(f"`max_iter` must be an int >= 1, got {max_iter!r}")
        if disturbance not in DISTURBANCE_MODES:
            raise ValueError(f"`disturbance` must be one of {DISTURBANCE_MODES}, got {disturbance!r}")
        if solver not in SOLVERS:
            raise ValueError(f"`solver` must be one of {SOLVERS}, got {solver!r}")
        if reference is not None and not isinstance(reference, Reference):
            raise ValueError(f"`reference` must be a chained_env Reference or None, got {reference!r}")
        if solver_options is not None and not isinstance(solver_options, dict):
            raise ValueError(f"`solver_options` must be a dict or None, got {solver_options!r}")
        self.horizon = int(horizon)
        self.q = _weights("q", q, 4)
        if not np.any(self.q > 0):
            raise ValueError(f"`q` must not be all 0, got {q!r}")
        self.r = _weights("r", r, 2)
        self.r_rate = _weights("r_rate", r_rate, 2)
        self.q_terminal = _number("q_terminal", q_terminal, 0.0)
        self.dt = _number("dt", dt, 0.0, 1.0, lo_open=True)
        self.d1max = _number("d1max", d1max, 0.0)
        self.d2max = _number("d2max", d2max, 0.0)
        self.tol = _number("tol", tol, 0.0, lo_open=True)
        self.max_iter = int(max_iter)
        self.disturbance = disturbance
        self.solver = solver
        self.reference = reference
        if band is None:
            self.band = default_band(self.dt, (self.d1max, self.d2max))
        else:
            self.band = _weights("band", band, 4)
            if np.any(self.band <= 0):
                raise ValueError(f"`band` must be 4 numbers > 0, got {band!r}")
        if u_scale is None:
            self.u_scale = self.u_max.copy()
        else:
            self.u_scale = _weights("u_scale", u_scale, 2)
            if np.any(self.u_scale <= 0):
                raise ValueError(f"`u_scale` must be a number or 2 numbers > 0, got {u_scale!r}")
        self.snap_time = bool(snap_time)
        self.solver_options = dict(solver_options or {})
        self._build()
        from .implicit import ImplicitFixedTimeExpert

        self._fallback = ImplicitFixedTimeExpert(
            dt=self.dt, u_max=tuple(self.u_max), d1max=self.d1max, d2max=self.d2max, reference=reference, estimate=False,
            backend="numpy",
        )
        self.counters = dict.fromkeys(COUNTERS, 0)
        #: one ``(n,)`` array per ``predict`` call: wall time (s) of each row's solver call (NaN: no solve).
        self.solve_times: list[np.ndarray] = []
        #: one ``(n,)`` int array per ``predict`` call: the index in :data:`OUTCOMES` of what each row applied.
        self.outcomes: list[np.ndarray] = []

    @classmethod
    def _from_facts(cls, facts: EnvFacts) -> dict[str, Any]:
        return {**bounded_facts(facts), "dt": facts.dt, "reference": facts.reference}

    # -- the problem -----------------------------------------------------------------------------
    def _build(self) -> None:
        ca = import_casadi()
        N, dt = self.horizon, self.dt
        x = ca.SX.sym("x", 4)
        w = ca.SX.sym("w", 2)
        x1, x2, x3, x4 = x[0], x[1], x[2], x[3]
        w1, w2 = w[0], w[1]
        h2, h3 = dt * dt / 2.0, dt**3 / 3.0
        step = ca.vertcat(
            x1 + x2 * dt + w1 * h2,
            x2 + w1 * dt,
            x3 + x4 * x2 * dt + (x4 * w1 + x2 * w2) * h2 + w1 * w2 * h3,
            x4 + w2 * dt,
        )
        F = ca.Function("F", [x, w], [step])
        self._F = F

        # Parameters: x0 (4), X_ref (N+1, 4), U_ref (N, 2), d_hat (2), u_prev (2).
        p_x0 = ca.SX.sym("x0", 4)
        p_xr = ca.SX.sym("xr", 4, N + 1)
        p_ur = ca.SX.sym("ur", 2, N)
        p_d = ca.SX.sym("d", 2)
        p_up = ca.SX.sym("up", 2)
        X = [ca.SX.sym(f"X{k}", 4) for k in range(N + 1)]
        U = [ca.SX.sym(f"U{k}", 2) for k in range(N)]
        wq = self.q / self.band**2
        wr = self.r / self.u_scale**2
        wrr = self.r_rate / self.u_scale**2
        J = 0
        g = [X[0] - p_x0]
        z = []
        u_last = p_up
        for k in range(N):
            z += [X[k], U[k]]
            du = U[k] - p_ur[:, k]
            J += ca.dot(wr, du * du)
            if np.any(wrr > 0):
                dd = U[k] - u_last
                J += ca.dot(wrr, dd * dd)
            u_last = U[k]
            g.append(X[k + 1] - F(X[k], U[k] + p_d))
            ek = X[k + 1] - p_xr[:, k + 1]
            scale = self.q_terminal if k == N - 1 else 1.0
            J += scale * ca.dot(wq, ek * ek)
        z.append(X[N])
        Z, G = ca.vertcat(*z), ca.vertcat(*g)
        P = ca.vertcat(p_x0, ca.reshape(p_xr, -1, 1), ca.reshape(p_ur, -1, 1), p_d, p_up)
        self.nz, self.ng, self.np_ = Z.shape[0], G.shape[0], P.shape[0]
        nlp = {"x": Z, "f": J, "g": G, "p": P}
        opts = self._solver_opts()
        name, opts = opts
        self._nlpsol = ca.nlpsol("nmpc", name, nlp, {**opts, **self.solver_options})
        # Input bounds on the U blocks of Z, free states.
        lbz = np.full(self.nz, -np.inf)
        ubz = np.full(self.nz, np.inf)
        # A huge u_max ("unsaturated", e.g. 1e300) is no bound at all: as a finite bound it wrecks
        # the interior-point barrier (FATROP then never returns).
        bound = np.where(self.u_max >= 1e19, np.inf, self.u_max)
        for k in range(N):
            i = 6 * k + 4
            lbz[i : i + 2], ubz[i : i + 2] = -bound, bound
        self._lbz, self._ubz = lbz, ubz
        self._zero_g = np.zeros(self.ng)
        self.memory_width = len(HEAD_FIELDS) + 2 * self.nz + self.ng

    def _solver_opts(self) -> tuple[str, dict[str, Any]]:
        quiet = {"print_time": False}
        if self.solver == "ipopt":
            return "ipopt", {
                **quiet, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.max_iter": self.max_iter,
                "ipopt.tol": self.tol, "ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-3,
                "ipopt.warm_start_bound_push": 1e-6, "ipopt.warm_start_mult_bound_push": 1e-6,
            }
        if self.solver == "fatrop":
            return "fatrop", {
                **quiet, "structure_detection": "auto", "equality": [True] * self.ng,
                "fatrop.print_level": 0, "fatrop.max_iter": self.max_iter, "fatrop.tol": self.tol,
                "fatrop.mu_init": 1e-3,
            }
        return "sqpmethod", {
            **quiet, "qpsol": "qrqp", "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False},
            "print_header": False, "print_iteration": False, "print_status": False, "max_iter": self.max_iter,
            "tol_pr": self.tol, "tol_du": self.tol, "error_on_fail": False,
        }

    # -- memory ----------------------------------------------------------------------------------
    def initial_state(self, n: int) -> np.ndarray:
        """A fresh memory for ``n`` envs (what ``state=None`` means)."""
        return np.zeros((n, self.memory_width))

    def _memory(self, state, episode_start, n: int) -> np.ndarray:
        if state is None:
            return self.initial_state(n)
        mem = np.array(state, dtype=np.float64)
        if mem.shape != (n, self.memory_width):
            raise ValueError(
                f"`state` must be None or the array this policy returned, shape ({n}, {self.memory_width}) "
                f"for {n} observation(s), got shape {mem.shape}"
            )
        if episode_start is not None:
            start = np.broadcast_to(episode_start, (n,))
            mem[start] = 0.0
        return mem

    # -- the reference over the horizon ----------------------------------------------------------
    def _time(self, t: np.ndarray) -> np.ndarray:
        if self.snap_time:
            k = np.rint(t / self.dt)
            t = np.where(np.abs(t / self.dt - k) < 0.1, k * self.dt, t)
        return t

    def _reference_row(self, o_row: dict[str, float], t: float) -> tuple[np.ndarray, np.ndarray]:
        """``X_ref (N+1, 4)`` and ``U_ref (N, 2)`` from ``t``."""
        N, dt = self.horizon, self.dt
        if self.reference is not None:
            ts = t + dt * np.arange(N + 1)
            return np.asarray(self.reference.state(ts), dtype=np.float64), np.asarray(self.reference.control(ts[:-1]), dtype=np.float64)
        # Without the reference object: hold the observed u_ref and propagate the reference exactly.
        x_ref0 = np.array([0.0, o_row["x2_ref"], 0.0, o_row["x4_ref"]])
        u_ref = np.array([o_row["u1_ref"], o_row["u2_ref"]])
        xr = np.empty((N + 1, 4))
        xr[0] = x_ref0
        for k in range(N):
            xr[k + 1] = np.asarray(self._F(xr[k], u_ref)).ravel()
        # x1_ref, x3_ref are unknown without the reference: only the errors matter, so shift both
        # trajectories by the same amount (the plant state is built as e + x_ref with this x_ref).
        return xr, np.tile(u_ref, (N, 1))

    # -- the law ---------------------------------------------------------------------------------
    def control(self, obs, state=None, episode_start=None):
        n = obs.shape[0]
        o = unpack_obs(obs)
        dt = self.dt
        mem = self._memory(state, episode_start, n)
        t = self._time(o["t"])
        e = np.stack([o["e1"], o["e2"], o["e3"], o["e4"]], axis=-1)

        # The implicit expert's one-step disturbance estimate (computed for the memory either way).
        x2 = o["e2"] + o["x2_ref"]
        x4 = o["e4"] + o["x4_ref"]
        seen = mem[:, 0]
        with np.errstate(invalid="ignore", over="ignore"):
            m1 = np.clip((x2 - mem[:, 1] - mem[:, 3] * dt) / dt, -self.d1max, self.d1max)
            m2 = np.clip((x4 - mem[:, 2] - mem[:, 4] * dt) / dt, -self.d2max, self.d2max)
        m1 = np.where(seen >= 1, m1, 0.0)
        m2 = np.where(seen >= 1, m2, 0.0)
        d2_hat = np.where(seen >= 2, np.clip(2.0 * m2 - mem[:, 5], -self.d2max, self.d2max), m2)
        if self.disturbance == "estimate":
            d_hat = np.stack([m1, d2_hat], axis=-1)
        else:
            d_hat = np.zeros((n, 2))

        u = np.empty((n, 2))
        times = np.full(n, np.nan)
        codes = np.zeros(n, dtype=np.int8)
        new = np.empty_like(mem)
        for i in range(n):
            row = {k: float(v[i]) for k, v in o.items()}
            u[i], new[i], times[i], codes[i] = self._control_row(obs[i], row, float(t[i]), e[i], d_hat[i], mem[i])
        applied = np.clip(u, -self.u_max, self.u_max)
        head = np.stack([np.minimum(seen + 1.0, 2.0), x2, x4, applied[:, 0], applied[:, 1], m2], axis=-1)
        new[:, :6] = np.where(np.isfinite(head), head, 0.0)
        self.solve_times.append(times)
        self.outcomes.append(codes)
        self.counters["steps"] += n
        return u, new

    def _solve(self, p: np.ndarray, z0: np.ndarray, lam_x0: np.ndarray, lam_g0: np.ndarray):
        """One NLP solve: ``(z, lam_x, lam_g, ok)`` (``ok`` False on failure; never raises)."""
        try:
            sol = self._nlpsol(x0=z0, p=p, lbx=self._lbz, ubx=self._ubz, lbg=self._zero_g, ubg=self._zero_g,
                               lam_x0=lam_x0, lam_g0=lam_g0)
            ok = bool(self._nlpsol.stats().get("success", False))
        except Exception:  # noqa: BLE001 - a solver error must not end the episode: fall back
            return None, None, None, False
        z = np.asarray(sol["x"]).ravel()
        lam_x = np.asarray(sol["lam_x"]).ravel()
        lam_g = np.asarray(sol["lam_g"]).ravel()
        ok = ok and bool(np.all(np.isfinite(z)))
        return z, lam_x, lam_g, ok

    def _shift(self, v: np.ndarray, block: int, tail: int) -> np.ndarray:
        """Drop the first stage (``block`` entries), repeat the last one; ``tail`` entries at the end."""
        N = self.horizon
        stages = v[: N * block].reshape(N, block)
        last = v[N * block :]
        shifted = np.concatenate([stages[1:], stages[-1:]], axis=0).ravel()
        if tail:
            return np.concatenate([shifted, last])
        return shifted

    def _control_row(self, obs_row, row, t, e, d_hat, mem):
        """``(u, new memory row, solve time, outcome code)`` of one env."""
        N, nh, nz, ng = self.horizon, len(HEAD_FIELDS), self.nz, self.ng
        new = mem.copy()
        has_sol, shifts = mem[6] > 0, mem[7]
        z_prev = mem[nh : nh + nz]
        lx_prev = mem[nh + nz : nh + 2 * nz]
        lg_prev = mem[nh + 2 * nz :]
        u_ref0 = np.array([row["u1_ref"], row["u2_ref"]])
        feedforward = np.clip(u_ref0 - d_hat, -self.u_max, self.u_max)
        if not (np.all(np.isfinite(obs_row)) and math.isfinite(t)):
            self.counters["fallback_feedforward"] += 1
            new[6] = 0.0
            return np.where(np.isfinite(feedforward), feedforward, 0.0), new, math.nan, 3
        xr, ur = self._reference_row(row, t)
        x0 = e + xr[0]
        u_prev = mem[3:5] if mem[0] >= 1 else u_ref0
        p = np.concatenate([x0, xr.ravel(), ur.ravel(), d_hat, u_prev])
        if has_sol:
            # z = [X0 U0 X1 U1 ... X_{N-1} U_{N-1} X_N]: blocks of 6, then 4; the shifted guess.
            z0 = np.concatenate([self._shift(z_prev[: 6 * N], 6, 0), z_prev[6 * N :]])
            z0[6 * (N - 1) : 6 * (N - 1) + 4] = z_prev[6 * N :]
            z0[:4] = x0
            lx0 = np.concatenate([self._shift(lx_prev[: 6 * N], 6, 0), lx_prev[6 * N :]])
            lg0 = np.concatenate([lg_prev[4:], lg_prev[-4:]])
        else:
            z0 = np.concatenate([np.concatenate([xr[k], np.clip(ur[k], -self.u_max, self.u_max)]) for k in range(N)] + [xr[N]])
            z0[:4] = x0
            lx0, lg0 = np.zeros(nz), np.zeros(ng)
        t0 = time.perf_counter()
        z, lam_x, lam_g, ok = self._solve(p, z0, lx0, lg0)
        elapsed = time.perf_counter() - t0
        self.counters["solves"] += 1
        if ok:
            new[6], new[7] = 1.0, 0.0
            new[nh : nh + nz], new[nh + nz : nh + 2 * nz], new[nh + 2 * nz :] = z, lam_x, lam_g
            return z[4:6].copy(), new, elapsed, 0
        self.counters["failures"] += 1
        if has_sol and shifts + 1 < N:
            # The previous solution's next input; keep it, shifted, for the next failure.
            self.counters["fallback_shifted"] += 1
            z_shift = np.concatenate([self._shift(z_prev[: 6 * N], 6, 0), z_prev[6 * N :]])
            new[nh : nh + nz] = z_shift
            new[nh + nz : nh + 2 * nz] = np.concatenate([self._shift(lx_prev[: 6 * N], 6, 0), lx_prev[6 * N :]])
            new[nh + 2 * nz :] = np.concatenate([lg_prev[4:], lg_prev[-4:]])
            new[7] = shifts + 1
            return np.clip(z_prev[10:12], -self.u_max, self.u_max), new, elapsed, 1
        new[6], new[7] = 0.0, 0.0
        with np.errstate(all="ignore"):
            u_exp, _ = self._fallback.control(obs_row[None])
        u_exp = np.clip(u_exp[0], -self.u_max, self.u_max)
        if np.all(np.isfinite(u_exp)):
            self.counters["fallback_expert"] += 1
            return u_exp, new, elapsed, 2
        self.counters["fallback_feedforward"] += 1
        return feedforward, new, elapsed, 3

    # -- statistics ------------------------------------------------------------------------------
    def row_solve_times(self, i: int) -> np.ndarray:
        """Solve times (s) of env row ``i`` over every ``predict`` so far (NaN where it did not solve)."""
        return np.array([ts[i] for ts in self.solve_times if ts.shape[0] > i])

    def episode_stats(self, i: int) -> dict[str, Any]:
        """Row ``i``'s record for a comparison: ``solve_times`` (s, one per control period, NaN where it
        did not solve), ``dt``, ``outcomes`` (per period, the index in :data:`OUTCOMES`), and
        ``fallbacks``: how many periods each fallback was applied."""
        codes = np.array([c[i] for c in self.outcomes if c.shape[0] > i], dtype=np.int8)
        return {"solve_times": self.row_solve_times(i), "dt": self.dt, "outcomes": codes,
                "fallbacks": {name: int(np.sum(codes == k)) for k, name in enumerate(OUTCOMES) if k > 0}}

    def solve_time_summary(self) -> dict[str, float]:
        """Solve time per control step over every row and call: ``mean``, ``p50``, ``p99``, ``max`` (s),
        ``dt``, ``realtime`` (p99 < dt), ``n`` solves, and the fallback counters."""
        return solve_time_summary(
            np.concatenate(self.solve_times) if self.solve_times else np.empty(0), self.dt, dict(self.counters)
        )

    def reset_statistics(self) -> None:
        self.counters = dict.fromkeys(COUNTERS, 0)
        self.solve_times = []
        self.outcomes = []


def solve_time_summary(times: np.ndarray, dt: float, counters: dict[str, int] | None = None) -> dict[str, Any]:
    """``mean``, ``p50``, ``p99``, ``max`` of solve times (s), ``dt`` and ``realtime = p99 < dt``."""
    times = np.asarray(times, dtype=np.float64)
    times = times[np.isfinite(times)]
    if times.size:
        stats = {"n": int(times.size), "mean": float(times.mean()), "p50": float(np.median(times)),
                 "p99": float(np.quantile(times, 0.99)), "max": float(times.max())}
    else:
        stats = {"n": 0, "mean": math.nan, "p50": math.nan, "p99": math.nan, "max": math.nan}
    stats["dt"] = float(dt)
    stats["realtime"] = bool(times.size and stats["p99"] < dt)
    if counters:
        stats.update(counters)
    return stats
