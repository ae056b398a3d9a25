"""Turn a ``track`` request into a reference source the loop can run (built in the supervisor, so the
loop only unpickles a small object in its idle time)."""

from __future__ import annotations

from pzctl.daemon import reference as refs
from pzctl.errors import ConfigError, PzctlError


def build_source(req: dict, cfg):
    """``{"name": "circle", "options": {...}, "repeat": false}`` or ``{"csv": PATH}``."""
    from pzctl import trajectories as T

    gains = [a.gain_um_per_v for a in cfg.axes]
    repeat = bool(req.get("repeat", False))
    opts = req.get("options") or {}
    if not isinstance(opts, dict):
        raise ConfigError("track.options", opts, "a mapping of trajectory parameters")
    try:
        if req.get("csv"):
            traj = T.from_csv(req["csv"], n_axes=cfg.n_axes)
            name = f"csv:{req['csv']}"
        else:
            name = req.get("name")
            if not isinstance(name, str):
                raise ConfigError("track.name", name, "a trajectory name: " + ", ".join(T.TRAJECTORIES))
            traj = T.make_trajectory(name, gains, **opts)
    except TypeError as exc:
        raise ConfigError("track.options", opts, f"parameters of that trajectory ({exc})") from None
    except PzctlError:
        raise
    if getattr(traj, "n_axes", cfg.n_axes) != cfg.n_axes:
        raise ConfigError("track", name, f"a trajectory with {cfg.n_axes} axes")
    return refs.Trajectory(traj, name, repeat=repeat)
