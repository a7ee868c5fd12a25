"""PNG plots of a bag analysis (`qmlp bag analyze BAG --plot DIR`), drawn with matplotlib's Agg backend.

| file            | what |
|-----------------|------|
| returns.png     | return per episode (recomputed from the step rewards); incomplete episodes hatched |
| latency.png     | histogram of observation-to-action latency (recorder times), p50/p99 marked |
| swap_<n>.png    | each action dimension over the steps +-SWAP_WINDOW around swap n's effect step |

A plot without data (no episodes, no paired actions) is not written; `write_plots` returns
the files it wrote.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .analysis import MS, SWAP_WINDOW, BagAnalysis


def write_plots(a: BagAnalysis, out_dir: Path | str) -> list[Path]:
    """Write the plots of one analysis into out_dir (created); returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")  # files only, no display; must come before pyplot
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    title = Path(a.bag).name or "bag"

    def save(fig, name: str) -> None:
        path = out / name
        fig.tight_layout()
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)

    # --- returns per episode ------------------------------------------------------------
    if a.episodes:
        fig, ax = plt.subplots(figsize=(8, 4))
        x = np.arange(len(a.episodes))
        complete = [e["end"] in ("terminated", "truncated") for e in a.episodes]
        bars = ax.bar(x, [e["return"] for e in a.episodes], color=["C0" if c else "C7" for c in complete],
                      edgecolor="k", linewidth=0.5)
        for bar, c in zip(bars, complete, strict=True):
            if not c:
                bar.set_hatch("//")
        if a.returns["mean"] is not None:
            ax.axhline(a.returns["mean"], color="C1", linestyle="--", label=f"mean {a.returns['mean']:.1f}")
            ax.legend()
        ax.set_xticks(x, [str(e["episode"]) for e in a.episodes])
        ax.set(xlabel="episode", ylabel="return", title=f"{title}: return per episode")
        save(fig, "returns.png")

    # --- latency histogram ----------------------------------------------------------------
    if a.latencies_ns.size:
        assert a.latency_ms is not None  # analyze() sets it whenever there are latencies
        fig, ax = plt.subplots(figsize=(8, 4))
        ms = a.latencies_ns / MS
        ax.hist(ms, bins=min(100, max(10, ms.size // 20)), color="C0")
        for q, style in (("p50", "--"), ("p99", ":")):
            ax.axvline(a.latency_ms[q], color="C3", linestyle=style, label=f"{q} {a.latency_ms[q]:.3f} ms")
        ax.legend()
        ax.set(xlabel="observation to action, ms (recorder reception times)", ylabel="actions",
               title=f"{title}: latency ({ms.size} pairs)")
        save(fig, "latency.png")

    # --- action traces around each swap ----------------------------------------------------
    steps = sorted(a.records.steps, key=lambda s: s.stamp_ns)
    for w in a.swaps:
        eff = w["effect"]
        if eff is None or not steps or not steps[0].action:
            continue
        lo, hi = max(0, eff["index"] - SWAP_WINDOW), min(len(steps), eff["index"] + SWAP_WINDOW + 1)
        window = steps[lo:hi]
        acts = np.array([s.action for s in window], dtype=float)
        rel = np.arange(lo, hi) - eff["index"]
        fig, ax = plt.subplots(figsize=(8, 4))
        for d in range(acts.shape[1]):
            ax.plot(rel, acts[:, d], linewidth=1, label=f"a[{d}]")
        ax.axvline(0, color="k", linestyle="--", linewidth=1)
        for i, s in enumerate(window):  # episode boundaries inside the window
            if i and s.episode != window[i - 1].episode:
                ax.axvline(rel[i], color="C7", linestyle=":", linewidth=1)
        ax.set(xlabel=f"steps from the swap's effect (episode {eff['episode']}, step {eff['step']})",
               ylabel="applied action", title=f"{title}: swap {w['swap']} to {Path(str(w['path'])).name}")
        if acts.shape[1] <= 8:
            ax.legend(fontsize="small", ncol=min(4, acts.shape[1]))
        save(fig, f"swap_{w['swap']}.png")
    return written
