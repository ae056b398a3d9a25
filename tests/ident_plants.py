"""Actuators outside the mPI class, written for the identification tests, and the lab-pair proxy.

- :func:`bouc_wen`: the Bouc–Wen hysteresis of a piezo stack, y = d·u − h with
  dh = α·d·du − β·|du|·|h|^(n−1)·h − γ·du·|h|^n (rate independent, a smooth loop whose shape depends on
  the amplitude, not a superposition of plays), integrated per sample on a fine grid;
- :func:`lab_actuator`: Bouc–Wen plus what makes a real actuator rate dependent at a 200 Hz sample rate —
  a first-order sensor/amplifier lag, a transport delay, a small log-like creep and sensor noise —
  simulated at 2 kHz and block-averaged (the ADC's anti-alias integration) to 200 Hz;
- :func:`lab_pair`: the held-back pair's situation (issue 11): an identification record (one trajectory,
  slow) and a test record with another trajectory and input rates up to 3× faster, same voltage range.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter

from pzctl.data import Record


def mpi_weights(g, seed: int, *, play: tuple[float, float], sup: float, sup0: float, creep: float | None = None,
                offset: float = 0.0, offset_sd: float | None = None) -> np.ndarray:
    """A weight vector on the grids ``g`` (pzctl.ident.grids.Grids) of an mPI actuator inside the model
    class, drawn with ``default_rng(seed)`` in this order: plays U(play), superposition U(±sup) with the
    central slope sup0, creep U(0, creep) if given, then the offset (``offset``, or N(0, offset_sd))."""
    rng = np.random.default_rng(seed)
    b = g.blocks()
    w = np.zeros(g.n_params)
    w[b["play"]] = rng.uniform(*play, g.n_h - 1)
    ws = rng.uniform(-sup, sup, g.n_s)
    ws[g.i0] = sup0
    w[b["sup"]] = ws
    if creep is not None:
        w[b["creep"]] = rng.uniform(0.0, creep, g.n_c)
    w[b["offset"]] = offset if offset_sd is None else rng.normal(0, offset_sd)
    return w


def bouc_wen(u: np.ndarray, *, d: float = 0.16, alpha: float = 0.45, beta: float = 0.012, gamma: float = 0.004,
             n: float = 1.0, h0: float = 0.0) -> np.ndarray:
    """Bouc–Wen output y = d·u − h [µm] for inputs u [V] (per-sample increments; the sample grid must be
    fine enough that d·|du| is small against the loop)."""
    u = np.asarray(u, dtype=float)
    du = np.diff(u, prepend=u[0])
    h = np.empty_like(u)
    hk = h0
    for k in range(u.size):
        a = abs(hk)
        hk = hk + alpha * d * du[k] - beta * abs(du[k]) * a ** (n - 1.0) * hk - gamma * du[k] * a**n
        h[k] = hk
    return d * u - h


def lab_actuator(u_fine: np.ndarray, fs_fine: float, *, decim: int, lag_s: float = 0.006, delay_s: float = 0.01,
                 creep: float = 0.02, noise_um: float = 0.02, seed: int = 0) -> np.ndarray:
    """The measured output at fs_fine/decim for inputs u_fine at fs_fine (the ADC averages each block)."""
    y = bouc_wen(u_fine)
    # log-like creep: equal weights over decades of first-order lags on the input (mpi-notes §3.2)
    for tau in (0.1, 1.0, 10.0):
        a = np.exp(-1.0 / (fs_fine * tau))
        y = y + creep * 0.16 * (lfilter([1 - a], [1, -a], u_fine, zi=[a * u_fine[0]])[0] - u_fine)
    a = np.exp(-1.0 / (fs_fine * lag_s))
    y = lfilter([1 - a], [1, -a], y, zi=[a * y[0]])[0]
    nd = round(delay_s * fs_fine)
    y = np.concatenate((np.full(nd, y[0]), y[: y.size - nd]))
    if decim == 1:
        return y
    nb = y.size // decim
    y = y[: nb * decim].reshape(nb, decim).mean(axis=1)
    rng = np.random.default_rng(seed)
    return y + rng.normal(0.0, noise_um, y.size)


def lab_pair(seed: int = 0, fs: float = 200.0, factor: int = 10) -> tuple[Record, Record]:
    """(A, B) cut from one continuous run of one actuator (so each record starts from the state the
    previous motion left, unknown to the fit):

    earlier use (random steps and sweeps) → 2 s rest → **A**: 60 s of a slow amplitude-modulated sine
    (≈0.3 Hz) → a return move and 1 s rest at the low end → **B**: 39 s of triangles at 2× A's peak input
    rate, then a sine chirp whose rate grows to 3× A's peak rate; both over the same voltage range."""
    rng = np.random.default_rng(seed)
    ff = fs * factor
    v_lo, v_hi = 0.0, 100.0
    mid, half = 0.5 * (v_lo + v_hi), 0.5 * (v_hi - v_lo)
    # earlier use: 8 s of smoothed random steps over most of the range, then back to the middle
    n_pre = int(8 * ff)
    steps = np.repeat(rng.uniform(v_lo + 5, v_hi - 5, 16), n_pre // 16)
    a = np.exp(-1.0 / (0.15 * ff))
    pre = lfilter([1 - a], [1, -a], steps, zi=[a * mid])[0]
    back = np.linspace(pre[-1], mid, int(1.0 * ff))
    rest_a = np.full(int(2 * ff), mid)
    # A
    ta = np.arange(int(60 * ff)) / ff
    f_a = 0.3 + 0.02 * rng.uniform()
    env = 0.75 + 0.25 * np.sin(2 * np.pi * ta / 20.0)
    ua = mid + half * 0.98 * env * np.sin(2 * np.pi * f_a * ta)
    peak_rate_a = float(np.max(np.abs(np.diff(ua))) * ff)
    # between: down to the low end, rest there
    low = v_lo + 0.02 * half
    between = np.concatenate((np.linspace(ua[-1], low, int(1.5 * ff)), np.full(int(1.0 * ff), low)))
    # B: triangles at 2× A's peak rate, then (from a triangle's low point) a chirp up to 3× A's peak rate
    tb = np.arange(int(39 * ff)) / ff
    r2 = 2.0 * peak_rate_a
    span = 0.96 * 2 * half
    period = 2 * span / r2
    tri = np.abs(((tb / period) % 1.0) * 2 - 1)  # 1 → 0 → 1
    ub = low + (1 - tri) * span
    t_sw = np.ceil(19.0 / period) * period
    tc = tb[tb >= t_sw] - t_sw
    amp = 0.5 * span
    f0, f1 = f_a, 3.0 * peak_rate_a / (2 * np.pi * amp)
    ph = 2 * np.pi * (f0 * tc + 0.5 * (f1 - f0) / (tb[-1] - t_sw) * tc**2)
    ub[tb >= t_sw] = low + amp * (1 - np.cos(ph))
    parts = [pre, back, rest_a, ua, between, ub]
    u_all = np.concatenate(parts)
    y_all = lab_actuator(u_all, ff, decim=1, seed=seed)  # the plant at the fine rate, noise added below
    starts = np.cumsum([0] + [p.size for p in parts])

    def cut(i0: int, i1: int, name: str, s: int) -> Record:
        i0 -= i0 % factor
        nb = (i1 - i0) // factor
        u = u_all[i0 : i0 + nb * factor].reshape(nb, factor)[:, 0]  # the command held over each block
        y = y_all[i0 : i0 + nb * factor].reshape(nb, factor).mean(axis=1)  # the ADC integrates the block
        return Record(t=np.arange(nb) / fs, u={"x": u}, y={"x": y + np.random.default_rng(s).normal(0, 0.02, nb)},
                      source=name)

    return cut(starts[2], starts[4], "lab-proxy-A", seed * 2 + 1), cut(starts[4] + int(1.5 * ff), starts[6],
                                                                         "lab-proxy-B", seed * 2 + 2)


# ---- the project's own stage ----------------------------------------------------------------------------

STAGE_TS = 1e-3
#: the stage's rate dependence and input latency on; its hysteresis (Preisach with a centre-dependent
#: density, fewer hysterons: amplitude-dependent gain) and log(t) creep are always on
STAGE_EFFECTS = {"effects": {"rate_dependence": {"enabled": True}, "delay": {"enabled": True}}}


def stage_record(name: str, periods: float, seed: int, *, rest_s: float = 1.0, speed: float = 1.0,
                 fade_in_s: float = 1.0) -> Record:
    """x and y of the stage (config/xyz200m-sim.yaml, 1 kHz) driven open loop through ``periods`` periods
    of a paper trajectory (at ``speed`` × its rate), after ``rest_s`` at rest; circle and the sines fade
    in over ``fade_in_s`` (no 2 V step into a piezo)."""
    from pzctl.reference import make_trajectory
    from sim.stage import load_stage

    st = load_stage("config/xyz200m-sim.yaml", seed=seed, ts=STAGE_TS, overrides=STAGE_EFFECTS)
    kw = {} if name == "rectangle" else {"fade_in_s": fade_in_s}
    tr = make_trajectory(name, st.gain_um_per_v, **kw)
    t = np.arange(round(periods * tr.period / speed / STAGE_TS)) * STAGE_TS
    r = tr.sample(t * speed)
    r = np.concatenate((np.zeros((round(rest_s / STAGE_TS), r.shape[1])), r))
    U = st.static_input(r)
    Y = st.simulate(U)
    return Record(t=np.arange(U.shape[0]) * STAGE_TS, u={"x": U[:, 0], "y": U[:, 1]}, y={"x": Y[:, 0], "y": Y[:, 1]},
                  source=f"stage:{name}")


def stage_cross_table(names=("circle", "rectangle", "lissajous1", "lissajous2"), periods: float = 3.0,
                      seed: int = 1) -> list[dict]:
    """Cross-trajectory against same-trajectory hold-out NRMSE on the stage, like for like: the hold-out
    is the last third of the target record; the same-trajectory model is fitted on its first two thirds,
    the cross model on the whole of another trajectory's record; both simulated through the target's
    whole input (its states driven from its start)."""
    from pzctl.ident.offline import fit_record, simulate
    from pzctl.metrics import nrmse_centred

    recs = {n: stage_record(n, periods, seed) for n in names}
    cut = {n: round(0.67 * r.n) for n, r in recs.items()}
    same = {n: fit_record(r, train_until=float(r.t[cut[n]]))[0] for n, r in recs.items()}
    whole = {n: fit_record(r)[0] for n, r in recs.items()}
    rows = []
    for src in names:
        for tg in names:
            if src == tg:
                continue
            r, k = recs[tg], cut[tg]
            for a in r.axes:
                e_s = nrmse_centred(r.y[a][k:], simulate(same[tg][a], r.u[a])[k:])
                e_x = nrmse_centred(r.y[a][k:], simulate(whole[src][a], r.u[a])[k:])
                rows.append({"from": src, "to": tg, "axis": a, "same": e_s, "cross": e_x, "ratio": e_x / e_s})
    return rows


def rate_dependence_scan(cs=(0.0, 0.005, 0.01, 0.02, 0.04), structure=("mpi", 8, 3, 3)) -> list[dict]:
    """What a rate-dependent model would gain on the stage (docs/core.md): an mPI whose play thresholds
    grow by c·ρ (ρ = |dx/dt| low-passed at 50 ms, the stage's form), the zero threshold with them
    (``shift0``, the stage's class, not invertible as a PI) or kept at 0, fitted on the circle (first
    two thirds for the same-record figure, all of it for the predictions) and evaluated on the same
    record's last third and on the circle at 3× the rate."""
    from pzctl.ident import offline as O
    from pzctl.ident.database import Database
    from pzctl.ident.qp import IdentQP
    from pzctl.ident.regressor import assemble
    from pzctl.metrics import nrmse_centred
    from pzctl.mpi.operators import clamp_scan, superposition
    from sim.effects import rate_rho

    ts = STAGE_TS

    def zh_of(x, r, c, shift0):
        add = c * rate_rho(x, ts, 0.05, x_prev=x[0])
        rr = r[None, :] + add[:, None] * (np.ones(r.size) if shift0 else (r > 0))
        return clamp_scan(x[:, None] - rr, x[:, None] + rr)

    def xd_of(u, g, d):
        x = u - g.x0
        return np.concatenate((np.full(d, x[0]), x[: x.size - d])) if d else x

    def fit(u, y, seg, s, c, shift0):
        g = s.grids(u[seg.lo : seg.hi], y[seg.lo : seg.hi], ts, (seg.hi - seg.lo) * ts)
        zh = zh_of(xd_of(u, g, s.delay), g.r_h, c, shift0)
        phi = assemble(zh[: seg.hi], np.zeros((seg.hi, 0)), y[: seg.hi], g)
        sw = np.sqrt(seg.weights[seg.b0 : seg.hi])
        db = Database.from_regressor(phi[seg.b0 : seg.hi] * sw[:, None], zh[seg.b0 : seg.hi, 0] * sw)
        return g, IdentQP(g, O.OFFLINE_QP).solve(db, delay=s.delay).params

    def sim(g, p, u, c, shift0):
        zh = zh_of(xd_of(u, g, p.delay), g.r_h, c, shift0)
        return p.y0 + superposition(zh @ p.w_h + p.offset, p.r_s, p.w_s)

    circ = stage_record("circle", 3, seed=1)
    fast = stage_record("circle", 6, seed=2, speed=3.0)
    s = O.Structure(*structure)
    rows = []
    for a in circ.axes:
        u, y = circ.u[a], circ.y[a]
        hi = int(0.67 * circ.n)
        seg = O.segments(u, ts, 0, circ.n, detect_burn_in=True, n_folds=5)
        seg_a = O.segments(u, ts, 0, hi, detect_burn_in=True, n_folds=5)
        for shift0 in (False, True):
            for c in cs:
                g, p = fit(u, y, seg, s, c, shift0)
                ga, pa = fit(u, y, seg_a, s, c, shift0)
                rows.append({"axis": a, "shift0": shift0, "c_s": c,
                             "same": nrmse_centred(y[hi:], sim(ga, pa, u, c, shift0)[hi:]),
                             "fast_3x": nrmse_centred(fast.y[a], sim(g, p, fast.u[a], c, shift0))})
    return rows
