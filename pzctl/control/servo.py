"""The strain-gauge servo: per-axis PI(D) on the measured position with a notch at the axis's structural
mode and anti-windup at the voltage limits — what a commercial piezo controller runs (issue 16).

**Law** (per axis, continuous form; e = r − y [µm], output v [µm of desired-input correction])::

    v = N(s) · (K_p + K_i/s + K_d s/(1 + τ_d s)) · e,
    N(s) = (s² + 2ζ_z ω_n s + ω_n²) / (s² + 2ζ_p ω_n s + ω_n²)

The output is a correction of the desired position: the control law adds ``w_servo·v`` to what it feeds
the compensator (mode comp+servo: Γ⁻¹(r + v)) or the linear open-loop path (mode servo:
u_center + (r + v)/gain). So the plant the servo sees is the one ``pzctl identify`` measures (desired
input → position, unit gain at DC), in both modes; in mode servo the open-loop path r/gain is the
feed-forward and the servo corrects what the stage's hysteresis and creep leave.

**Discretisation** at the loop's sample time T (scipy.signal conventions): the notch by the bilinear
transform (``scipy.signal.bilinear``) with the frequency pre-warped, ω_n' = (2/T)·tan(ω_n T/2), so that
the discrete notch is centred exactly on ω_n; the integrator and the filtered derivative by Tustin
(I(z) = K_i T/2 · (z + 1)/(z − 1)). Per tick: one biquad (direct form II transposed), one first-order
section, one integrator, all as numpy ufuncs over preallocated per-axis arrays: no allocation.

**Anti-windup: conditional integration** (clamping). The integrator does not take this tick's increment
when the law's limits (range or slew) clipped the output and the increment points further into the
clipped direction. Why not back-calculation: the servo's output reaches the voltage through the
inverse-mPI compensator (nonlinear, with memory), so the saturation excess in the servo's units (µm)
is not known — back-calculation would need Γ⁻¹'s local slope and a tracking time constant, a second
tuning parameter. Clamping needs only the sign, and Γ⁻¹ is monotone increasing (the compensator's
invertibility constraints), so "more v ⇒ more u" holds in every mode.

**Tuning rule** (:func:`tune`), from the identified diagonal model G_ii (``pzctl identify``'s rational
fit, the loop's sample delay included):

1. Notch on the least-damped complex pole pair of G_ii (the first structural mode, ω_m, ζ_m):
   ω_n = ω_m, ζ_z = ζ_m (its zeros cancel the resonance), ζ_p = 0.5 (a well-damped pair in its place);
   depth ζ_z/ζ_p. No complex pair → no notch.
2. PI: over a grid of K_i (1/s) and PI-zero ratios K_p/K_i (including pure I control), the largest K_i
   whose loop L = C·G has a phase margin ≥ 45°, a gain margin ≥ 6 dB (a factor 2: the stage's local
   hysteresis slope varies around the fitted small-signal gain, more so in mode servo, without the
   compensator) and stable closed-loop poles (discrete plant model, as the decoupler is checked).
   K_i is the figure of merit because the paper's trajectories (0.2–12 Hz at 20× speed) lie far below
   the crossover, where the tracking error is |S(jω)| ≈ ω/K_i times what the feed-forward leaves. The
   crossover is as high as these margins allow. K_d = 0: with 1–1.5 samples of loop delay a
   derivative's lead is lost to the delay at the frequencies where it would help; the term stays
   available for hand-written files.
3. A design (tuned or hand-written in a servo file) is checked at load: closed-loop poles inside the
   unit circle against its stored plant model at the loop's rate, else refused with
   :class:`~pzctl.errors.ModelError`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from scipy.signal import bilinear

from pzctl.control.decoupler import Decoupler, plant_ss
from pzctl.control.frf import FRF
from pzctl.control.lti import SS, block_diag, feedback_poles
from pzctl.control.lti_fit import TF
from pzctl.errors import ConfigError, ModelError

FORMAT = "pzctl-servo/1"
#: the tuning rule's margins (module docstring)
PM_MIN_DEG = 45.0
GM_MIN_DB = 6.0
NOTCH_ZETA_POLE = 0.5


@dataclass(frozen=True)
class AxisServo:
    """One axis's continuous servo parameters (module docstring); ``notch_hz`` None: no notch."""

    kp: float
    ki: float  # [1/s]
    kd: float = 0.0  # [s]
    tau_d: float = 0.0  # [s] derivative filter (needed > 0 when kd ≠ 0)
    notch_hz: float | None = None
    zeta_z: float = 0.05
    zeta_p: float = NOTCH_ZETA_POLE

    def check(self, where: str) -> None:
        for k in ("kp", "ki", "kd", "tau_d", "zeta_z", "zeta_p"):
            v = getattr(self, k)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"{where}.{k}", v, "a finite number >= 0")
        if self.kd > 0 and not self.tau_d > 0:
            raise ConfigError(f"{where}.tau_d", self.tau_d, "a derivative filter time > 0 s when kd > 0")
        if self.notch_hz is not None:
            if not (math.isfinite(self.notch_hz) and self.notch_hz > 0):
                raise ConfigError(f"{where}.notch.freq_hz", self.notch_hz, "a frequency > 0 Hz (or no notch)")
            if not self.zeta_p > 0:
                raise ConfigError(f"{where}.notch.zeta_pole", self.zeta_p, "a damping > 0")

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"kp": float(self.kp), "ki": float(self.ki), "kd": float(self.kd),
                             "tau_d": float(self.tau_d)}
        d["notch"] = None if self.notch_hz is None else {
            "freq_hz": float(self.notch_hz), "zeta_zero": float(self.zeta_z), "zeta_pole": float(self.zeta_p)}
        return d

    @classmethod
    def from_dict(cls, d: Any, where: str) -> AxisServo:
        if not isinstance(d, Mapping):
            raise ConfigError(where, d, "a mapping with kp, ki[, kd, tau_d, notch]")
        unknown = set(d) - {"kp", "ki", "kd", "tau_d", "notch", "plant", "check"}
        if unknown:
            raise ConfigError(f"{where}.{sorted(unknown)[0]}", d[sorted(unknown)[0]], "one of kp, ki, kd, tau_d, notch")
        notch = d.get("notch")
        if notch is not None and not isinstance(notch, Mapping):
            raise ConfigError(f"{where}.notch", notch, "a mapping with freq_hz, zeta_zero, zeta_pole (or null)")

        def num(m: Mapping[str, Any], k: str, path: str, default: float | None = None) -> float:
            v = m.get(k, default)
            if v is None or isinstance(v, bool) or not isinstance(v, int | float):
                raise ConfigError(f"{path}.{k}", v, "a number")
            return float(v)

        s = cls(num(d, "kp", where), num(d, "ki", where), num(d, "kd", where, 0.0), num(d, "tau_d", where, 0.0),
                None if notch is None else num(notch, "freq_hz", f"{where}.notch"),
                0.05 if notch is None else num(notch, "zeta_zero", f"{where}.notch", 0.05),
                NOTCH_ZETA_POLE if notch is None else num(notch, "zeta_pole", f"{where}.notch", NOTCH_ZETA_POLE))
        s.check(where)
        return s


@dataclass(frozen=True, eq=False)
class ServoDesign:
    """The servo of every axis, the plant models it was designed on (diagonal, for the load-time check)
    and the design's sample time; ``meta``: the rule and its computed margins."""

    axes: tuple[str, ...]
    params: tuple[AxisServo, ...]
    plant: tuple[TF | None, ...]
    ts: float
    meta: dict[str, Any] = field(default_factory=dict)

    def subset(self, axes: Sequence[str]) -> ServoDesign:
        idx = [self.axes.index(a) for a in axes]
        return ServoDesign(tuple(axes), tuple(self.params[i] for i in idx), tuple(self.plant[i] for i in idx),
                           self.ts, dict(self.meta))


# ---- discretisation (scipy.signal conventions) ------------------------------------------------------------


def notch_tf(p: AxisServo) -> tuple[np.ndarray, np.ndarray]:
    """Continuous notch N(s) as (num, den), descending powers (scipy.signal)."""
    if p.notch_hz is None:
        return np.array([1.0]), np.array([1.0])
    w = 2 * np.pi * p.notch_hz
    return np.array([1.0, 2 * p.zeta_z * w, w * w]), np.array([1.0, 2 * p.zeta_p * w, w * w])


def notch_biquad(p: AxisServo, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Discrete notch (b, a) of length 3 (a[0] = 1): bilinear with ω_n pre-warped (centred exactly)."""
    if p.notch_hz is None:
        return np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])
    if not p.notch_hz < 0.5 / ts:
        raise ConfigError("servo.notch.freq_hz", p.notch_hz, f"a frequency below Nyquist ({0.5 / ts:g} Hz)")
    w = 2 * np.pi * p.notch_hz
    wp = 2.0 / ts * math.tan(w * ts / 2.0)
    b, a = bilinear([1.0, 2 * p.zeta_z * wp, wp * wp], [1.0, 2 * p.zeta_p * wp, wp * wp], fs=1.0 / ts)
    return np.asarray(b, dtype=float) / a[0], np.asarray(a, dtype=float) / a[0]


def pid_dtf(p: AxisServo, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Discrete PI(D) (b, a), descending powers of z, by Tustin: K_p + K_i T/2 (z+1)/(z−1)
    + K_d·(2/T)(z−1)/((1+2τ/T) z + (1−2τ/T))."""
    num_i, den_i = np.array([p.kp + p.ki * ts / 2, -p.kp + p.ki * ts / 2]), np.array([1.0, -1.0])
    if p.kd == 0.0:
        return num_i, den_i
    c = p.kd * 2 / ts
    num_d, den_d = np.array([c, -c]), np.array([1 + 2 * p.tau_d / ts, 1 - 2 * p.tau_d / ts])
    num = np.polyadd(np.polymul(num_i, den_d), np.polymul(num_d, den_i))
    return num / den_d[0], np.polymul(den_i, den_d) / den_d[0]


def controller_dtf(p: AxisServo, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """The whole discrete controller e → v as (b, a), descending powers of z."""
    bn, an = notch_biquad(p, ts)
    bp, ap = pid_dtf(p, ts)
    return np.polymul(bn, bp), np.polymul(an, ap)


def controller_freqresp(p: AxisServo, ts: float, freqs: np.ndarray) -> np.ndarray:
    b, a = controller_dtf(p, ts)
    z = np.exp(2j * np.pi * np.asarray(freqs, dtype=float) * ts)
    return np.polyval(b, z) / np.polyval(a, z)


def controller_ss(p: AxisServo, ts: float) -> SS:
    """Discrete state space of e → v (for the closed-loop pole check)."""
    from scipy.signal import tf2ss

    b, a = controller_dtf(p, ts)
    b = np.concatenate([np.zeros(a.size - b.size), b])
    A, B, C, D = tf2ss(b, a)
    return SS(A, B, C, D, ts)


# ---- checks -----------------------------------------------------------------------------------------------


def _margins(L: np.ndarray, f: np.ndarray) -> dict[str, float]:
    """Crossover, phase margin, gain margin and sensitivity peak of loop responses L (..., F) at f."""
    mag = np.abs(L)
    ph = np.unwrap(np.angle(L), axis=-1)
    ms = np.max(1.0 / np.abs(1.0 + L), axis=-1)
    # the first crossing of |L| = 1 from above (gain crossover)
    above = mag >= 1.0
    cross = above[..., :-1] & ~above[..., 1:]
    has = cross.any(axis=-1)
    i = np.argmax(cross, axis=-1)
    idx = np.indices(i.shape)
    fc = np.where(has, f[i], np.nan)
    pm = np.where(has, _pm(ph[(*idx, i)]), np.nan)
    # gain margin: 1/|L| where the phase crosses −180° (mod 360°)
    wr = (np.degrees(ph) + 180.0) / 360.0
    k = np.floor(wr)
    pc = k[..., :-1] != k[..., 1:]
    gm_all = np.where(pc, 1.0 / np.maximum(mag[..., :-1], 1e-300), np.inf)
    gm = gm_all.min(axis=-1)
    return {"fc": fc, "pm": pm, "gm": gm, "ms": ms}


def _pm(ph: np.ndarray) -> np.ndarray:
    """Phase margin [°] from the loop phase [rad] at crossover: 180° + φ wrapped to (−360°, 0°]."""
    d = np.degrees(ph)
    d = (d + 360.0) % 360.0 - 360.0  # in [−360, 0)
    pm: np.ndarray = 180.0 + d
    return pm


def margins(p: AxisServo, g: TF, ts: float, n_freq: int = 3000) -> dict[str, float]:
    """Margins of L = C(e^{jωT})·G(jω) on [0.01 Hz, Nyquist): crossover [Hz], phase margin [°], gain
    margin [dB], sensitivity peak, closed-loop max |z| (discrete plant model)."""
    f = np.geomspace(0.01, 0.4999 / ts, n_freq)
    m = _margins(controller_freqresp(p, ts, f) * g(f), f)
    poles = closed_loop_poles(p, g, ts)
    return {"crossover_hz": _f(m["fc"]), "phase_margin_deg": _f(m["pm"]),
            "gain_margin_db": _f(20 * np.log10(m["gm"])) if np.isfinite(m["gm"]) else math.inf,
            "sensitivity_peak": _f(m["ms"]), "closed_loop_max_abs_pole": float(np.abs(poles).max())}


def margins_frf(p: AxisServo, freqs: np.ndarray, h: np.ndarray, ts: float) -> dict[str, float]:
    """The same margins on measured FRF lines (the multisine's) instead of the fitted model."""
    m = _margins(controller_freqresp(p, ts, freqs) * h, np.asarray(freqs, dtype=float))
    return {"crossover_hz": _f(m["fc"]), "phase_margin_deg": _f(m["pm"]),
            "gain_margin_db": _f(20 * np.log10(m["gm"])) if np.isfinite(m["gm"]) else math.inf,
            "sensitivity_peak": _f(m["ms"])}


def _f(x: Any) -> float:
    return float(np.asarray(x).reshape(-1)[0])


def closed_loop_poles(p: AxisServo, g: TF, ts: float) -> np.ndarray:
    """Poles of y = G v, v = C (r − y) with G discretised as the decoupler's check does (ZOH, delay in
    samples, ``pzctl.control.decoupler.plant_ss``)."""
    from pzctl.control.decoupler import plant_ss

    return feedback_poles(plant_ss([[g]], ts), -controller_ss(p, ts))


def check_design(d: ServoDesign, ts: float | None = None) -> list[dict[str, float] | None]:
    """Every axis's margins at ``ts`` (default the design's); ModelError if a closed loop is unstable."""
    ts = d.ts if ts is None else ts
    out: list[dict[str, float] | None] = []
    for a, p, g in zip(d.axes, d.params, d.plant, strict=True):
        if g is None:
            out.append(None)
            continue
        m = margins(p, g, ts)
        if not m["closed_loop_max_abs_pole"] < 1.0:
            raise ModelError(f"servo axis {a}: closed loop unstable at {1 / ts:g} Hz (max |z| = "
                             f"{m['closed_loop_max_abs_pole']:.6f}; kp {p.kp:g}, ki {p.ki:g}): refused")
        out.append(m)
    return out


# ---- the tuning rule ----------------------------------------------------------------------------------------


def structural_mode(g: TF) -> tuple[float, float] | None:
    """(f [Hz], ζ) of the least-damped complex pole pair of ``g``, None without one."""
    p = g.poles
    p = p[np.abs(p.imag) > 1e-9 * np.maximum(np.abs(p), 1.0)]
    if p.size == 0:
        return None
    z = -p.real / np.abs(p)
    i = int(np.argmin(z))
    return float(np.abs(p[i]) / (2 * np.pi)), float(z[i])


def tune(g: TF, ts: float, *, pm_min_deg: float = PM_MIN_DEG, gm_min_db: float = GM_MIN_DB,
         n_ki: int = 100, where: str = "servo") -> tuple[AxisServo, dict[str, Any]]:
    """The tuning rule (module docstring) for one axis's identified model ``g`` at sample time ``ts``.
    Returns the parameters and the design record (mode, margins); ModelError if no gain meets them."""
    if not (g.k > 0 and math.isfinite(g.k)):
        raise ModelError(f"{where}: the identified DC gain {g.k:g} is not positive: a servo on it would "
                         "feed back with the wrong sign")
    mode = structural_mode(g)
    base = AxisServo(0.0, 0.0) if mode is None or mode[0] >= 0.5 / ts else \
        AxisServo(0.0, 0.0, notch_hz=mode[0], zeta_z=max(mode[1], 1e-3), zeta_p=NOTCH_ZETA_POLE)
    f = np.geomspace(0.01, 0.4999 / ts, 800)
    G = g(f)
    N = controller_freqresp(replace(base, kp=1.0, ki=0.0), ts, f)  # the notch alone (kp = 1, ki = 0)
    z = np.exp(2j * np.pi * f * ts)
    integ = ts / 2 * (z + 1) / (z - 1)  # Tustin 1/s
    ki = np.geomspace(1.0, 2 * np.pi * 0.5 / ts, n_ki)
    ratio = np.concatenate([[0.0], np.geomspace(1e-4, 1e-1, 16)])  # kp/ki [s] (PI zero at 1/ratio rad/s)
    KI, RT = np.meshgrid(ki, ratio, indexing="ij")
    L = (KI[..., None] * (RT[..., None] + integ)) * (N * G)
    m = _margins(L, f)
    ok = (m["pm"] >= pm_min_deg) & (20 * np.log10(m["gm"]) >= gm_min_db) & np.isfinite(m["fc"])
    order = np.argsort(-KI, axis=None, kind="stable")
    for flat in order:
        i, j = np.unravel_index(flat, KI.shape)
        if not ok[i, j]:
            continue
        p = replace(base, kp=float(KI[i, j] * RT[i, j]), ki=float(KI[i, j]))
        # on a finer grid, with the closed-loop poles: the record must meet the rule too
        rec: dict[str, Any] = dict(margins(p, g, ts))
        if (rec["closed_loop_max_abs_pole"] < 1.0 and rec["phase_margin_deg"] >= pm_min_deg
                and rec["gain_margin_db"] >= gm_min_db):
            rec["structural_mode_hz"] = None if mode is None else mode[0]
            rec["structural_mode_zeta"] = None if mode is None else mode[1]
            return p, rec
    raise ModelError(f"{where}: no PI gain gives a phase margin >= {pm_min_deg:g}° and a gain margin >= "
                     f"{gm_min_db:g} dB with a stable closed loop on the identified model ({g.describe()})")


def design(axes: Sequence[str], plant_diag: Sequence[TF], ts: float, *, frf: FRF | None = None,
           pm_min_deg: float = PM_MIN_DEG, gm_min_db: float = GM_MIN_DB,
           meta: dict[str, Any] | None = None) -> ServoDesign:
    """Tune every axis from its identified diagonal model; ``frf`` (pzctl.control.frf.FRF of the same
    plant): the margins are also computed on its measured lines and recorded."""
    params, checks = [], {}
    for i, (a, g) in enumerate(zip(axes, plant_diag, strict=True)):
        p, rec = tune(g, ts, pm_min_deg=pm_min_deg, gm_min_db=gm_min_db, where=f"servo axis {a}")
        if frf is not None:
            rec["measured_frf"] = margins_frf(p, frf.freqs, frf.H[:, i, i], ts)
        params.append(p)
        checks[a] = rec
    md = {"rule": {"objective": "max integral gain ki", "phase_margin_min_deg": pm_min_deg,
                   "gain_margin_min_db": gm_min_db, "notch": "zeros on the least-damped mode, zeta_pole "
                   f"{NOTCH_ZETA_POLE}", "kd": 0.0, "anti_windup": "conditional integration"},
          "check": checks}
    md.update(meta or {})
    return ServoDesign(tuple(axes), tuple(params), tuple(plant_diag), float(ts), md)


# ---- persistence ----------------------------------------------------------------------------------------------


def to_dict(d: ServoDesign) -> dict[str, Any]:
    from pzctl.control.decoupler import _plain

    ax: dict[str, Any] = {}
    for a, p, g in zip(d.axes, d.params, d.plant, strict=True):
        e = p.to_dict()
        e["plant"] = None if g is None else g.to_dict()
        ax[a] = e
    return {"format": FORMAT, "ts": float(d.ts), "axes": ax, "meta": _plain(d.meta)}


def to_yaml(d: ServoDesign, path: str | Path | None = None) -> str:
    text = ("# pzctl servo (issue 16): per-axis PI + notch on the measured position, tuned by the rule in\n"
            "# pzctl/control/servo.py from the identified plant (plant: the diagonal model it was designed on)\n"
            + yaml.safe_dump(to_dict(d), sort_keys=False, width=120))
    if path is not None:
        Path(path).write_text(text)
    return text


def from_dict(d: Any, *, where: str = "<dict>") -> ServoDesign:
    if not isinstance(d, Mapping) or d.get("format") != FORMAT:
        raise ConfigError("format", d.get("format") if isinstance(d, Mapping) else d, FORMAT, where)
    ts = d.get("ts")
    if isinstance(ts, bool) or not isinstance(ts, int | float) or not ts > 0:
        raise ConfigError("ts", ts, "the design's sample time > 0 s", where)
    axd = d.get("axes")
    if not isinstance(axd, Mapping) or not axd:
        raise ConfigError("axes", axd, "a mapping axis → {kp, ki, notch, plant}", where)
    names, params, plant = [], [], []
    for a, e in axd.items():
        try:
            params.append(AxisServo.from_dict(e, f"axes.{a}"))
            pl = e.get("plant")
            plant.append(None if pl is None else TF.from_dict(pl))
        except ConfigError as exc:
            raise ConfigError(exc.path, exc.value, exc.expected, where) from None
        except (KeyError, TypeError, ValueError):
            raise ConfigError(f"axes.{a}.plant", "…", "a model (k, num, den, delay_s)", where) from None
        names.append(str(a))
    return ServoDesign(tuple(names), tuple(params), tuple(plant), float(ts), dict(d.get("meta") or {}))


def load_servo(path: str | Path, axes: Sequence[str], ts: float) -> Servo:
    """A servo file for a loop with these axes at sample time ``ts``: checked there (refused if unstable)."""
    from pzctl.validate import read_referenced_yaml

    des = from_dict(read_referenced_yaml(path, "control.servo", "a servo YAML file"), where=str(path))
    if not set(axes) <= set(des.axes):
        raise ConfigError("axes", list(des.axes), f"the loop's axes {list(axes)}", str(path))
    try:
        return Servo(des.subset(axes), ts)
    except ModelError as exc:
        raise ModelError(f"{path}: {exc}") from None


# ---- per tick -------------------------------------------------------------------------------------------------


class Servo:
    """The discrete servo of every axis over preallocated arrays (no allocation per tick).

    ``output(r, y, v)`` computes v from the error (notch, P, D, integrator state); ``commit(u_want, u,
    integrate)`` after the law's limits advances the integrator by conditional integration."""

    def __init__(self, design_: ServoDesign, ts: float, *, check: bool = True) -> None:
        self.design = design_
        self.axes = design_.axes
        self.ts = float(ts)
        n = self.n = len(design_.axes)
        self.margins = check_design(design_, self.ts) if check else [None] * n
        nb = [notch_biquad(p, self.ts) for p in design_.params]
        self.b0 = np.array([b[0] for b, _ in nb])
        self.b1 = np.array([b[1] for b, _ in nb])
        self.b2 = np.array([b[2] for b, _ in nb])
        self.a1 = np.array([a[1] for _, a in nb])
        self.a2 = np.array([a[2] for _, a in nb])
        self.kp = np.array([p.kp for p in design_.params])
        self.ki_half = np.array([p.ki * self.ts / 2 for p in design_.params])
        cd = np.array([p.kd * 2 / self.ts / (1 + 2 * p.tau_d / self.ts) if p.kd else 0.0 for p in design_.params])
        self.d_b0 = cd
        self.d_a1 = np.array([(1 - 2 * p.tau_d / self.ts) / (1 + 2 * p.tau_d / self.ts) if p.kd else 0.0
                              for p in design_.params])
        self.z1 = np.zeros(n)
        self.z2 = np.zeros(n)
        self.zd = np.zeros(n)
        self.xi = np.zeros(n)  # the integrator state (what the integral term holds before this tick)
        self.e = np.zeros(n)
        self.en = np.zeros(n)
        self.inc = np.zeros(n)
        self.t1 = np.zeros(n)
        self.t2 = np.zeros(n)
        self.v = np.zeros(n)
        self.b_hi = np.zeros(n, dtype=bool)
        self.b_lo = np.zeros(n, dtype=bool)
        self.b_pos = np.zeros(n, dtype=bool)

    def reset(self) -> None:
        """Zero every state: the next output is the proportional term of the error alone."""
        for a in (self.z1, self.z2, self.zd, self.xi, self.inc, self.v):
            a[:] = 0.0

    def output(self, r: np.ndarray, y: np.ndarray, out: np.ndarray) -> None:
        e, en, t1, t2 = self.e, self.en, self.t1, self.t2
        np.subtract(r, y, out=e)
        # notch, direct form II transposed: en = b0 e + z1; z1 = b1 e − a1 en + z2; z2 = b2 e − a2 en
        np.multiply(self.b0, e, out=en)
        np.add(en, self.z1, out=en)
        np.multiply(self.b1, e, out=t1)
        np.multiply(self.a1, en, out=t2)
        np.subtract(t1, t2, out=t1)
        np.add(t1, self.z2, out=self.z1)
        np.multiply(self.b2, e, out=t1)
        np.multiply(self.a2, en, out=t2)
        np.subtract(t1, t2, out=self.z2)
        # P + Tustin integrator (xi + ki T/2 en) + filtered D (first order, DF2T: d = b0 en + zd,
        # zd = −b0 en − a1 d)
        np.multiply(self.ki_half, en, out=self.inc)
        np.multiply(self.kp, en, out=out)
        np.add(out, self.xi, out=out)
        np.add(out, self.inc, out=out)
        np.multiply(self.d_b0, en, out=t1)
        np.add(t1, self.zd, out=t2)  # t2 = d
        np.add(out, t2, out=out)
        np.multiply(self.d_a1, t2, out=t2)
        np.add(t1, t2, out=t2)
        np.negative(t2, out=self.zd)
        np.copyto(self.v, out)

    def commit(self, u_want: np.ndarray, u: np.ndarray, integrate: bool = True) -> None:
        """Advance the integrator by 2·(K_i T/2)·e_n, except on axes whose output the limits clipped in the
        direction the increment pushes (conditional integration), and not at all when ``integrate`` is
        False (outputs overridden: safe state, hold, an invalid measurement)."""
        if not integrate:
            return
        inc, hi, lo, pos = self.inc, self.b_hi, self.b_lo, self.b_pos
        np.less(u, u_want, out=hi)  # clipped down: at the upper range or slew bound
        np.greater(u, u_want, out=lo)  # clipped up
        np.greater(inc, 0.0, out=pos)
        np.logical_and(hi, pos, out=hi)
        np.logical_not(pos, out=pos)
        np.logical_and(lo, pos, out=lo)
        np.logical_or(hi, lo, out=hi)
        np.logical_not(hi, out=hi)  # integrate where not blocked
        np.multiply(inc, hi, out=inc)
        np.add(self.xi, inc, out=self.xi)
        np.add(self.xi, inc, out=self.xi)

    def summary(self) -> dict[str, Any]:
        return {a: {**p.to_dict(), "margins": m} for a, p, m in zip(self.axes, self.design.params, self.margins,
                                                                   strict=True)}


def poles_with_decoupler(servo: Servo, dec: Decoupler) -> np.ndarray:
    """Closed-loop poles of mode comp+dec+servo: both feedbacks on the measured position at once,
    y_d = C(G_a r − G_f y) + S(r − y), y = G y_d, with the decoupler's MIMO plant model (the servo's axes
    must be the decoupler's). All |z| < 1 ⇔ the combined nominal loop is stable."""
    if tuple(servo.axes) != tuple(dec.axes) or abs(servo.ts - dec.ts) > 1e-12:
        raise ConfigError("control.servo", list(servo.axes), f"the decoupler's axes {list(dec.axes)} at its rate")
    S = block_diag(*[controller_ss(p, servo.ts) for p in servo.design.params])
    K = -(dec.blocks.Gf.then(dec.blocks.C)) - S
    return feedback_poles(plant_ss(dec.design.plant, servo.ts), K)
