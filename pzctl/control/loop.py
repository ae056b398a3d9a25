"""Simulation loops of the compensated stage (offline, deterministic): the shared engine of
``pzctl identify`` and ``pzctl sim table1``.

Tick order, as in the daemon: at tick k the loop knows the reference r_k and the position measured at
the previous tick, y_{k−1}; it computes y_d,k (= r_k, or the decoupler's output), the compensator's
command u_k, clips it to the amplifier input range, commits it, and the stage returns y_k.
So the plant the decoupler sees (y_d,k → y_{k−1}) contains one sample of loop delay.

Online identification over recursive databases (``OnlineIdentifier``) gets every (u_k, y_k) pair; a new
model is swapped into the compensator right after the database that produced it is complete (as if the
solver answered within the tick). Without feedback the stage can then run in blocks of n_k samples
(``Stage.simulate``), which gives the same result as the per-sample loop.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pzctl.ident import OnlineIdentifier, QPSettings, grids_from_stroke
from pzctl.mpi import Compensator, ModelSet


@dataclass
class IdentSettings:
    """Online identification: n_k samples per database, n_t databases in the window, n_play plays."""

    n_k: int = 500
    n_t: int = 8
    n_play: int = 10
    n_sup: int = 3  # inverse-superposition thresholds on each side of 0
    delay: int = 0
    ridge: float = 1e-9  # QPSettings.ridge (relative, on the scaled Hessian)
    min_excitation: float = 0.02  # OnlineIdentifier.min_excitation
    first_swap_after: int = 0  # keep the initial model until this many databases are complete

    def to_dict(self) -> dict:
        return {"n_k": self.n_k, "n_t": self.n_t, "n_play": self.n_play, "n_sup": self.n_sup, "delay": self.delay,
                "ridge": self.ridge,
                "min_excitation": self.min_excitation, "first_swap_after": self.first_swap_after}


def default_ident(rate_hz: float) -> IdentSettings:
    """The experiment's identification settings at a loop rate: databases of 0.5 s, a window of 12 (6 s, longer
    than the longest trajectory period, 5 s: a window always holds whole loops), 10 plays, 6 inverse-
    superposition thresholds per side (spacing ≈ 13 µm on the ±94 µm stroke, finer than the smallest
    trajectory amplitude, ±18.8 µm, so that S is not linear over a ±1 V trajectory), ridge 1e-9."""
    return IdentSettings(n_k=round(0.5 * rate_hz), n_t=12, n_play=10, n_sup=6, ridge=1e-9)


def stage_grids(stage, n_play: int = 10, n_sup: int = 3) -> list:
    """Operator grids from the amplifier input range, as the daemon builds them (pzctl.daemon.model)."""
    out = []
    for i in range(len(stage.axes)):
        vmin, vmax, uc, g = stage.v_min[i], stage.v_max[i], stage.u_center[i], stage.gain_um_per_v[i]
        out.append(grids_from_stroke((vmax - vmin) / 2.0, g * (vmin - uc), g * (vmax - uc), stage.ts,
                                     x0=float(uc), n_play=n_play, n_sup_pos=n_sup, n_sup_neg=n_sup))
    return out


def linear_model(stage, grids) -> ModelSet:
    return ModelSet.linear(stage.axes, list(stage.gain_um_per_v), list(stage.u_center), grids)


@dataclass
class LoopResult:
    R: np.ndarray  # reference (N, n)
    YD: np.ndarray  # compensator desired input (N, n)
    U: np.ndarray  # applied command (N, n)
    Y: np.ndarray  # measured position y_k after u_k (N, n)
    model: ModelSet
    swaps: int = 0
    swap_samples: list[int] = field(default_factory=list)
    counters: dict = field(default_factory=dict)


class CompensatedLoop:
    """The stage behind the compensator, with optional online identification and decoupler."""

    def __init__(self, stage, model: ModelSet | None = None, ident: IdentSettings | None = None):
        self.stage = stage
        self.settings = ident
        self.grids = stage_grids(stage, ident.n_play if ident else 10, ident.n_sup if ident else 3)
        self.model = model if model is not None else linear_model(stage, self.grids)
        self.comp = Compensator(self.model)
        self.ident = (OnlineIdentifier(self.grids, self.model, n_k=ident.n_k, n_t=ident.n_t, delay=ident.delay,
                                       min_excitation=ident.min_excitation,
                                       settings=QPSettings(ridge=ident.ridge))
                      if ident is not None else None)
        self._hold = ident.first_swap_after if ident is not None else 0
        self.swaps = 0
        self.swap_samples: list[int] = []
        self.k = 0
        self.y_prev = np.zeros(len(stage.axes))
        #: with a decoupler, identify on its decoupled measurement (I + M̃)⁻¹ y (see Decoupler.decouple)
        self.ident_decoupled = True

    def _feed(self, U: np.ndarray, Y: np.ndarray, decoupler=None) -> None:
        if self.ident is None:
            return
        if decoupler is not None and self.ident_decoupled:
            Y = decoupler.decouple(Y)
        for up in self.ident.push(U, Y):
            if up.model is not None and self.ident.counters["databases"] >= self._hold:
                self.comp.swap(up.model)
                self.model = up.model
                self.swaps += 1
                self.swap_samples.append(self.k)

    def freeze(self) -> None:
        """Stop identifying (keep the current model)."""
        self.ident = None

    def run(self, R: np.ndarray, decoupler=None, decoupler_on: int = 0) -> LoopResult:
        """Run the reference R (N, n) [µm]; with a decoupler, y_d = decoupler.update(r_k, y_{k−1}) from sample
        ``decoupler_on`` on (before it the decoupler runs alongside, its output unused: y_d = r_k, so its
        states are warm and the switch-on is bumpless)."""
        R = np.asarray(R, dtype=float)
        N, n = R.shape
        st = self.stage
        vmin, vmax = st.v_min, st.v_max
        YD = np.empty_like(R)
        U = np.empty_like(R)
        Y = np.empty_like(R)
        comp_step, comp_commit = self.comp.step, self.comp.commit
        u = np.empty(n)
        yd = np.empty(n)
        block = self.ident.n_k if self.ident is not None else 2048
        # keep database boundaries aligned with blocks when resuming mid-database
        first = block - (self.ident.samples % block) if self.ident is not None else block
        pos = 0
        while pos < N:
            end = min(N, pos + (first if pos == 0 else block))
            if decoupler is None:
                for k in range(pos, end):
                    comp_step(R[k], u)
                    np.clip(u, vmin, vmax, out=u)
                    comp_commit(u)
                    U[k] = u
                YD[pos:end] = R[pos:end]
                Y[pos:end] = st.simulate(U[pos:end])
                self.y_prev[:] = Y[end - 1]
            else:
                dec_update, stage_step = decoupler.update, st.step
                y_prev = self.y_prev
                for k in range(pos, end):
                    dec_update(R[k], y_prev, yd)
                    if k < decoupler_on:
                        yd[:] = R[k]
                    comp_step(yd, u)
                    np.clip(u, vmin, vmax, out=u)
                    comp_commit(u)
                    y = stage_step(u)
                    YD[k] = yd
                    U[k] = u
                    Y[k] = y
                    y_prev[:] = y
            self.k += end - pos
            self._feed(U[pos:end], Y[pos:end], decoupler)
            pos = end
        counters = dict(self.ident.counters) if self.ident is not None else {}
        return LoopResult(R, YD, U, Y, self.model, self.swaps, list(self.swap_samples), counters)


def open_loop(stage, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """No compensation: u = u_center + r/gain (clipped), batch. Returns (U, Y)."""
    U = np.clip(stage.u_center + R / stage.gain_um_per_v, stage.v_min, stage.v_max)
    return U, stage.simulate(U)
