"""Report figures (PNG, matplotlib's Agg canvas; no pyplot state):

* :func:`plot_utterance`: original and synthesised mouth opening with the closure thresholds and the
  closings of each marked (the seed's Fig. 5), the unit segmentations (reference, recognised) under it;
* :func:`plot_tolerance_curve`: pooled closure score, precision and F1 against the matching tolerance.
"""

from __future__ import annotations

import numpy as np

__all__ = ["plot_utterance", "plot_tolerance_curve"]


def _figure(w, h):
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as e:
        raise ImportError("report figures need matplotlib: pip install matplotlib") from e
    fig = Figure(figsize=(w, h), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path):
    fig.savefig(str(path), format="png")


def _segments(ax, units, y, colour, duration):
    for seg in units or ():
        ax.add_patch(_rect(seg.start, y, seg.end - seg.start, colour))
        if (seg.end - seg.start) >= 0.0065 * len(seg.label) * duration:  # label only where it fits
            ax.text((seg.start + seg.end) / 2, y + 0.4, seg.label, ha="center", va="center", fontsize=6,
                    clip_on=True)


def _rect(x, y, w, colour):
    from matplotlib.patches import Rectangle

    return Rectangle((x, y), max(w, 0.0), 0.8, facecolor=colour, edgecolor="k", linewidth=0.4, alpha=0.6)


def plot_utterance(path, pair, detail: dict, tolerance: int) -> None:
    """One utterance: opening over time (s), original (black) and synthesised (red), the close/open
    thresholds (dotted), original closings (▼, filled when a synthesised closing lies within ±tolerance
    frames) and synthesised closings (▲); under it the reference and the recognised units."""
    from torchlip.metrics import matched_pairs

    r, s = (x.numpy() for x in pair.opening())
    t = np.arange(len(r)) / pair.frame_rate
    has_units = pair.reference_units is not None or pair.recognized_units is not None
    fig = _figure(9, 4.2 if has_units else 3.2)
    if has_units:
        ax = fig.add_axes([0.08, 0.36, 0.9, 0.56])
        ux = fig.add_axes([0.08, 0.1, 0.9, 0.2], sharex=ax)
    else:
        ax, ux = fig.add_axes([0.08, 0.16, 0.9, 0.74]), None
    ax.plot(t, r, color="k", lw=1.2, label="original")
    ax.plot(t, s, color="C3", lw=1.2, ls="--", label="synthesised")
    th = detail["thresholds"]
    ax.axhline(th.close, color="0.4", lw=0.7, ls=":")
    ax.axhline(th.open, color="0.7", lw=0.7, ls=":")
    ev_r = [int(e) for e in detail["reference_events"]]
    ev_s = [int(e) for e in detail["synthesised_events"]]
    matched = {a for a, _ in matched_pairs(ev_r, ev_s, tolerance)}
    hit = [e in matched for e in ev_r]
    lo, hi = float(min(r.min(), s.min())), float(max(r.max(), s.max()))
    pad = 0.08 * (hi - lo or 1.0)
    for e, h in zip(ev_r, hit):
        ax.plot(t[e], lo - pad, marker="v", color="k", markerfacecolor="k" if h else "white", ms=6, clip_on=False)
    for e in ev_s:
        ax.plot(t[min(e, len(t) - 1)], hi + pad, marker="^", color="C3", ms=6, clip_on=False)
    ax.set_ylim(lo - 2 * pad, hi + 2 * pad)
    ax.set_xlim(0, max(t[-1], 1e-3))
    ax.set_ylabel("opening (mm)", fontsize=8)
    ax.tick_params(labelsize=7)
    n_hit = sum(hit)
    ax.set_title(f"{pair.id}: {n_hit} of {len(ev_r)} closings matched within ±{tolerance} frames, "
                 f"{len(ev_s)} synthesised", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    if ux is not None:
        duration = max(t[-1], 1e-3)
        _segments(ux, pair.reference_units, 1.0, "C0", duration)
        _segments(ux, pair.recognized_units, 0.0, "C1", duration)
        ux.set_ylim(0, 1.8)
        ux.set_yticks([0.4, 1.4])
        ux.set_yticklabels(["recognised", "reference"], fontsize=7)
        ux.tick_params(labelsize=7)
        ux.set_xlabel("time (s)", fontsize=8)
    else:
        ax.set_xlabel("time (s)", fontsize=8)
    _save(fig, path)


def plot_tolerance_curve(path, by_tolerance: dict, tolerance: int, title: str | None = None) -> None:
    """Closure score (%), precision and F1 (×100) against the tolerance (frames) from a report's
    ``closure_by_tolerance``; the report's tolerance is marked."""
    items = sorted(((int(k), v) for k, v in by_tolerance.items()), key=lambda kv: kv[0])
    x = [k for k, _ in items]

    def series(key, scale):
        return [np.nan if v[key] is None else scale * float(v[key]) for _, v in items]

    fig = _figure(5, 3.4)
    ax = fig.add_axes([0.13, 0.15, 0.82, 0.72])
    ax.plot(x, series("score", 1.0), "o-", color="k", label="score (recall)")
    ax.plot(x, series("precision", 100.0), "s--", color="C0", label="precision")
    ax.plot(x, series("f1", 100.0), "^-.", color="C2", label="F1")
    ax.axvline(tolerance, color="0.6", lw=0.8, ls=":")
    ax.set_xlabel("tolerance (± frames)", fontsize=8)
    ax.set_ylabel("%", fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_xticks(x)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title(f"Lip-closure score against tolerance{': ' + title if title else ''}", fontsize=9)
    _save(fig, path)
