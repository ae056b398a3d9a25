"""The daemon's model plumbing: grids and the initial model from the config, the weight-buffer layout.

Both the loop process and the solver process call :func:`build_initial` with the same config, so they
agree on the grids (and hence on the vector sizes) without sending objects between them.

Weight buffer (``SeqBuffer``, solver → loop) layout, float64::

    [0] version   [1] t_db (CLOCK_MONOTONIC s when the database that produced it was complete)
    [2] solve_s   [3] n_model   [4] n_prepared
    [5 : 5+n_model]                      ModelSet.to_vector()   (for status, weights save)
    [5+n_model : 5+n_model+n_prepared]   prepared compensator buffers (pzctl.daemon.swap)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pzctl.daemon.config import DaemonConfig
from pzctl.mpi.params import ModelSet

W_HDR = 5


@dataclass
class ModelPlumbing:
    grids: list
    model: ModelSet
    n_model: int
    n_prepared: int

    @property
    def buffer_size(self) -> int:
        return W_HDR + self.n_model + self.n_prepared


#: the daemon's default grid (``model.grid`` in the config overrides any of these)
DEFAULT_GRID = {"n_sup_pos": 3, "n_sup_neg": 3, "creep_r_frac": (0.0, 1.0 / 3.0), "creep_taus": (0.01, 0.1, 1.0, 10.0)}


def build_grids(cfg: DaemonConfig, model=None) -> list:
    """Per-axis grids: those of the initial model when it is a fitted parameter set (``pzctl fit
    --save``: online identification continues on the structure the fit chose, and its results can be
    swapped into the compensator, which needs the same grids), else the one grid rule
    (``Grids.from_stroke``) over the configured amplifier range."""
    from pzctl.ident.grids import Grids

    if model is not None:
        return [Grids.from_params(p) for p in model.params]

    opts = dict(cfg.model_options)
    n_play = int(opts.get("n_plays", 10))
    grid_kw = {**DEFAULT_GRID, **dict(opts.get("grid") or {})}
    n_sup = (int(grid_kw.pop("n_sup_neg")), int(grid_kw.pop("n_sup_pos")))
    out = []
    for i, a in enumerate(cfg.axes):
        out.append(Grids.from_stroke(a.v_min, a.v_max, a.u_center, a.gain_um_per_v, 1.0 / cfg.rate_hz,
                                     n_play=n_play, n_sup=n_sup, path=f"axes[{i}].model", **grid_kw))
    return out


def build_initial(cfg: DaemonConfig) -> ModelPlumbing:
    from pzctl.daemon.swap import prepared_size
    from pzctl.mpi.compensator import Compensator
    from pzctl.mpi.params import ModelSet

    if cfg.model_initial == "linear":
        grids = build_grids(cfg)
        model = ModelSet.linear(cfg.axis_names, [a.gain_um_per_v for a in cfg.axes],
                                [a.u_center for a in cfg.axes], grids)
    else:
        model = ModelSet.from_yaml(cfg.resolve(cfg.model_initial))
        if model.axes != tuple(cfg.axis_names):
            from pzctl.errors import ConfigError

            raise ConfigError("model.initial", cfg.model_initial,
                              f"a model of the configured axes {list(cfg.axis_names)} (it has {list(model.axes)})")
        grids = build_grids(cfg, model)
    comp = Compensator(model)
    return ModelPlumbing(grids, model, model.to_vector().size, prepared_size(comp))


def pack_weights(plumb: ModelPlumbing, model, version: int, t_db: float, solve_s: float) -> np.ndarray:
    """The weight-buffer content for ``model`` (solver side; builds a compensator, allocates)."""
    from pzctl.daemon.swap import export_prepared
    from pzctl.mpi.compensator import Compensator

    mv = model.to_vector()
    if mv.size != plumb.n_model:
        raise ValueError(f"model vector has {mv.size} values, the daemon's grids need {plumb.n_model}")
    pv = export_prepared(Compensator(model)) if plumb.n_prepared else np.zeros(0)
    return np.concatenate(([float(version), t_db, solve_s, float(plumb.n_model), float(plumb.n_prepared)], mv, pv))


def unpack_model(plumb: ModelPlumbing, buf: np.ndarray):
    from pzctl.mpi.params import ModelSet

    version = int(buf[0])
    return ModelSet.from_vector(plumb.model, buf[W_HDR : W_HDR + plumb.n_model], version)
