"""Step 5: a Markdown report with PNG figures (``pzctl analyze --report DIR``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, out: Path, figs: list[tuple[str, str]], name: str, dpi: int, caption: str) -> None:
    """Lay out, write ``out/name``, close the figure and list it with its caption (every figure the same)."""
    fig.tight_layout()
    fig.savefig(out / name, dpi=dpi)
    _plt().close(fig)
    figs.append((name, caption))


def _dec(n: int, target: int = 6000) -> slice:
    return slice(None, None, max(1, n // target))


def write_report(res, out_dir: str | Path) -> Path:
    """Write ``out_dir/report.md`` and its figures; returns the report's path."""
    from scipy.signal import welch

    plt = _plt()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ctx = res.ctx
    axes = ctx.nominal.axes
    t = ctx.t + float(res.record.t[0])
    Y, Yn = ctx.Y, ctx.Yh
    best = res.best
    Ye = best.candidate.model.simulate(ctx.U, best.candidate.states(ctx)) if best is not None else Yn
    nf = ctx.split.n_fit
    figs: list[tuple[str, str]] = []

    # 1) time: measured vs simulated, held-out part shaded
    fig, axs = plt.subplots(len(axes), 1, figsize=(11, 2.8 * len(axes)), squeeze=False, sharex=True)
    sl = _dec(t.size, 20000)
    for i, a in enumerate(axes):
        ax = axs[i, 0]
        ax.axvspan(t[nf], t[-1], color="0.92", label="held out")
        ax.plot(t[sl], Y[sl, i], "k", lw=0.8, label="measured")
        ax.plot(t[sl], Yn[sl, i], "C0", lw=0.7, label="nominal twin")
        if best is not None and a in best.axis:
            ax.plot(t[sl], Ye[sl, i], "C3", lw=0.7, label=f"twin + {best.cause}")
        ax.set_ylabel(f"y_{a} [µm]")
        ax.legend(loc="upper right", fontsize=8, ncol=4)
    axs[-1, 0].set_xlabel("t [s]")
    fig.suptitle("Measured vs simulated from the measured inputs")
    _save(fig, out, figs, "time.png", 90, "Measured position and the twin's free-run simulation (grey: held-out part).")

    # 2) hysteresis loops (held-out part)
    fig, axs = plt.subplots(1, len(axes), figsize=(5.2 * len(axes), 4.2), squeeze=False)
    h = slice(nf, None)
    for i, a in enumerate(axes):
        ax = axs[0, i]
        u = ctx.U[h, i]
        ax.plot(u, Y[h, i], "k", lw=0.4, label="measured")
        ax.plot(u, Yn[h, i], "C0", lw=0.4, label="nominal")
        if best is not None and a in best.axis:
            ax.plot(u, Ye[h, i], "C3", lw=0.4, label=f"+ {best.cause}")
        ax.set_xlabel(f"u_{a} [V]")
        ax.set_ylabel(f"y_{a} [µm]")
        ax.legend(fontsize=8)
        ax.set_title(f"axis {a}: hysteresis loops (held out)")
    _save(fig, out, figs, "loops.png", 90, "Input–output loops on the held-out part.")

    # 3) residual diagnostics: time, input, rate, other axis, spectrum
    R = Y - Yn
    ncol = 5 if len(axes) > 1 else 4
    fig, axs = plt.subplots(len(axes), ncol, figsize=(3.3 * ncol, 2.9 * len(axes)), squeeze=False)
    sl = _dec(t.size, 5000)
    du = np.gradient(ctx.U, axis=0) / ctx.ts
    for i, a in enumerate(axes):
        r = R[:, i]
        axs[i, 0].plot(t[sl], r[sl], lw=0.5)
        axs[i, 0].axvline(t[nf], color="k", ls=":")
        axs[i, 0].set_title(f"{a}: residual vs time", fontsize=9)
        axs[i, 1].plot(ctx.U[sl, i], r[sl], ".", ms=1, alpha=0.4)
        axs[i, 1].set_title(f"{a}: vs input u_{a}", fontsize=9)
        axs[i, 2].plot(du[sl, i], r[sl], ".", ms=1, alpha=0.4)
        axs[i, 2].set_title(f"{a}: vs rate du_{a}/dt [V/s]", fontsize=9)
        k = 3
        if len(axes) > 1:
            j = (i + 1) % len(axes)
            axs[i, 3].plot(Y[sl, j], r[sl], ".", ms=1, alpha=0.4)
            axs[i, 3].set_title(f"{a}: vs other axis y_{axes[j]}", fontsize=9)
            k = 4
        f, p = welch(r - r.mean(), fs=1 / ctx.ts, nperseg=min(r.size, 4096))
        axs[i, k].semilogy(f, p, lw=0.7, label="nominal")
        if best is not None and a in best.axis:
            re = Y[:, i] - Ye[:, i]
            f2, p2 = welch(re - re.mean(), fs=1 / ctx.ts, nperseg=min(r.size, 4096))
            axs[i, k].semilogy(f2, p2, "C3", lw=0.7, label="extended")
            axs[i, k].legend(fontsize=7)
        axs[i, k].set_title(f"{a}: residual spectrum [µm²/Hz]", fontsize=9)
        axs[i, k].set_xlabel("f [Hz]", fontsize=8)
    _save(fig, out, figs, "residuals.png", 85, "Residual of the nominal twin against time, input, rate, the "
          "other axis and frequency: where the structure of what is missing shows.")

    # 4) the ranking
    fig, ax = plt.subplots(figsize=(7.5, 3.4))
    names = [f"{r.cause} ({','.join(r.axis)})" for r in res.ranked]
    gains = [max(r.gain, -0.5) for r in res.ranked]
    colors = ["C3" if r.significant else "0.6" for r in res.ranked]
    ax.barh(names[::-1], gains[::-1], color=colors[::-1])
    ax.axvline(res.to_dict()["gain_min"], color="k", ls="--", lw=0.8, label="significance threshold (base)")
    ax.set_xlabel("held-out gain 1 − NRMSE_ext / NRMSE_nom")
    ax.legend(fontsize=8)
    _save(fig, out, figs, "ranking.png", 90, "Held-out gain of every candidate extension (red: significant).")

    # 5) cause-specific evidence
    if best is not None:
        ev = best.evidence
        i = axes.index(best.axis[0])
        fig, ax = plt.subplots(figsize=(7.5, 3.4))
        if best.cause == "delay":
            d = ev["fit_sse_vs_delay"]
            ks = sorted(int(k) for k in d)
            ax.plot(ks, [d[k] for k in ks], "o-")
            ax.set_xlabel("input delay [samples]")
            ax.set_ylabel("fit-part output error (SSE)")
        else:
            sl = slice(nf, None)
            ax.plot(t[sl], (Y - Yn)[sl, i], lw=0.5, label="nominal residual")
            ax.plot(t[sl], (Y - Ye)[sl, i], "C3", lw=0.5, label=f"with {best.cause}")
            ax.set_xlabel("t [s]")
            ax.set_ylabel(f"residual y_{best.axis[0]} [µm]")
            ax.legend(fontsize=8)
        ax.set_title(f"{best.cause}: before / after (held out)")
        _save(fig, out, figs, "evidence.png", 90, "The evidence for the named cause.")

    d = res.to_dict()
    lines = [
        "# Model-discrepancy analysis",
        "",
        f"Data: `{res.record.source}` — {len(axes)} axes ({', '.join(axes)}), {res.record.n} samples at "
        f"{1 / res.record.ts:g} Hz. Fit part 0–{res.holdout[0]:.2f} s, held out {res.holdout[0]:.2f}–"
        f"{res.holdout[1]:.2f} s. Analysis took {res.elapsed_s:.1f} s.",
        "",
        "## Finding",
        "",
    ]
    if res.cause == "none":
        lines.append(f"**none**: no extension improves the held-out NRMSE by at least {d['gain_min']:.0%} "
                     f"(nominal NRMSE {res.nrmse_nominal:.4f}).")
    else:
        lines.append(f"**{res.cause}** on axis {', '.join(res.axis)}: held-out NRMSE {res.nrmse_nominal:.4f} → "
                     f"{res.nrmse_extended:.4f}, gain **{res.gain:.1%}**.")
        lines.append("")
        lines.append(f"Fitted parameters: `{json.dumps(d['params'])}`")
        lines.append("")
        lines.append(f"Evidence: `{json.dumps(d['ranked'][0]['evidence'])[:600]}`")
    lines += ["", "## Nominal twin", "",
              "| axis | held-out NRMSE | mode [Hz] | damping |", "|---|---|---|---|"]
    for i, a in enumerate(axes):
        f, z = ctx.nominal.modes[i]
        lines.append(f"| {a} | {res.nominal_nrmse_per_axis[a]:.4f} | {f:.1f} | {z:.3f} |")
    if ctx.nominal.couplings:
        lines.append("")
        lines.append("Linear coupling gains: " + ", ".join(
            f"{axes[i]}←{axes[j]} {g:+.4f}" for (i, j), g in ctx.nominal.couplings.items()))
    lines += ["", "## All candidates", "",
              "Gain: alone against the nominal twin; *given top*: refitted on top of the named cause "
              "(what decides significance for all but the top one).", "",
              "| cause | axis | gain | given top | significant | parameters |", "|---|---|---|---|---|---|"]
    for r in d["ranked"]:
        sig = "yes" if r["significant"] else "no"
        g2 = "" if r.get("gain_given_top") is None else f"{r['gain_given_top']:.1%}"
        lines.append(f"| {r['cause']} | {','.join(r['axis'])} | {r['gain']:.1%} | {g2} | {sig} | "
                     f"`{json.dumps(r['params'])[:200]}` |")
    lines += ["", "## Figures", ""]
    for name, cap in figs:
        lines += [f"![{cap}]({name})", "", f"*{cap}*", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
