"""Linear decoupling (paper §3.3, §4.2): FRF estimation, low-order fits, the decoupling controller.

- :mod:`pzctl.control.frf`: multisine / sweep excitation and FRF estimators (MIMO least squares);
- :mod:`pzctl.control.lti_fit`: LTI model fits to an FRF (the paper's first-order all-pass, rational+delay);
- :mod:`pzctl.control.lti`: state-space toolkit (combine, invert, discretise, poles, per-tick filter);
- :mod:`pzctl.control.decoupler`: design, the per-tick ``Decoupler`` and its YAML form;
- :mod:`pzctl.control.law`: the control law, one step per tick (the daemon's loop and every experiment);
- :mod:`pzctl.control.fsm`: the measured FSM benchmark's FRF.

For the daemon: ``load_decoupler(path, axes=..., ts=...)`` → ``Decoupler`` with ``reset(r0, y0)``,
``update(r, y, out)`` / ``correction(r, y, out)`` per tick.
"""

from pzctl.control.decoupler import Decoupler, DecouplerDesign, design_blocks, load_decoupler
from pzctl.control.frf import FRF, frf_periodic, frf_sweep, log_sweep, multisine, multisine_bins
from pzctl.control.lti import SS, LTIFilter
from pzctl.control.lti_fit import TF, fit_allpass, fit_error, fit_rational

__all__ = [
    "FRF",
    "SS",
    "TF",
    "Decoupler",
    "DecouplerDesign",
    "LTIFilter",
    "design_blocks",
    "fit_allpass",
    "fit_error",
    "fit_rational",
    "frf_periodic",
    "frf_sweep",
    "load_decoupler",
    "log_sweep",
    "multisine",
    "multisine_bins",
]
