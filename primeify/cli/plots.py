"""PNG figures for `bench` and `eval`, when matplotlib is installed (the optional extra ``plots``)."""

from __future__ import annotations

from typing import Any

from ..errors import MissingPackageError

__all__ = ["pyplot", "plot_routing", "plot_latency", "plot_layer_scaling", "plot_head_damage"]


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the file-only Agg backend; a `MissingPackageError` naming the install command without it.

    The CLI calls this before any work, so that ``--plot`` without matplotlib fails at once, not after the run.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise MissingPackageError(f"--plot needs matplotlib, which cannot be imported ({exc}); install it with "
                                  "pip install 'primeify[plots]' (or pip install matplotlib), or drop --plot") from exc
    return plt


def plot_routing(report: dict, path: str) -> None:
    """The paper's layer-wise routing figure: the share of heads per mode, layer by layer."""
    plt = pyplot()
    layers = report["routing"]["layers"]
    totals = [max(1, sum(c.values())) for c in layers.values()]
    fig, ax = plt.subplots(figsize=(max(6, len(layers) * 0.35), 4))
    bottom = [0.0] * len(layers)
    for mode in ("mean", "surrogate", "strided", "exact"):
        share = [c.get(mode, 0) / t for c, t in zip(layers.values(), totals)]
        ax.bar(range(len(layers)), share, bottom=bottom, label=mode)
        bottom = [b + v for b, v in zip(bottom, share)]
    ax.set(xlabel="global-attention layer", ylabel="share of heads", title=f"{report['backbone']}: routing per layer",
           xticks=range(len(layers)), ylim=(0, 1))
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"plot written to {path}")


def plot_latency(rows: list, path: str, title: str) -> None:
    plt = pyplot()
    good = [r for r in rows if r.error is None]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([r.frames for r in good], [r.original_s for r in good], "o-", label="original")
    ax.plot([r.frames for r in good], [r.prime_s for r in good], "o-", label="Prime")
    ax.set(xlabel="frames", ylabel="latency (s)", title=f"{title}: full forward pass", xscale="log", yscale="log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"plot written to {path}")


def plot_layer_scaling(results: list, path: str) -> None:
    """`bench layer`'s sweep: seconds against tokens on log-log axes for the original, Prime and the floor, with
    reference slopes (linear through the floor's first point, quadratic through the original's) to tell which
    curve Prime follows. Rows that failed (out of memory) are left out.

    Args:
        results: `primeify.bench.LayerBenchResult` rows.
        path: the PNG to write.
    """
    plt = pyplot()
    good = sorted((r for r in results if r.error is None), key=lambda r: r.tokens)
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for attr, label, style in (("original_s", "original", "o-"), ("prime_s", "Prime", "s-"), ("floor_s", "floor", "^-")):
        ax.plot([r.tokens for r in good], [getattr(r, attr) for r in good], style, label=label)
    if good:
        n0, last = good[0].tokens, good[-1].tokens
        for attr, power, label in (("floor_s", 1, "linear (slope 1)"), ("original_s", 2, "quadratic (slope 2)")):
            t0 = getattr(good[0], attr)
            ax.plot([n0, last], [t0, t0 * (last / n0) ** power], ":", color="grey" if power == 1 else "black",
                    label=label)
        mix = "/".join(map(str, good[0].counts))
        ax.set_title(f"one layer, dim {good[0].dim}, {good[0].heads} heads (mean/surrogate/exact {mix})")
    ax.set(xlabel="tokens", ylabel="seconds (median)", xscale="log", yscale="log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"plot written to {path}")


def plot_head_damage(report: dict, path: str) -> None:
    """A layer x head map of the measured damage (output error) of the first measured cheap mode."""
    plt = pyplot()
    mode = report["measured_mode"]
    layers = list(dict.fromkeys(h["layer"] for h in report["heads"]))
    heads = max(h["head"] for h in report["heads"]) + 1
    grid = [[0.0] * heads for _ in layers]
    for h in report["heads"]:
        grid[layers.index(h["layer"])][h["head"]] = h["damage"][mode]["output"]
    fig, ax = plt.subplots(figsize=(max(4, heads * 0.6), max(3, len(layers) * 0.45)))
    image = ax.imshow(grid, cmap="viridis", aspect="auto")
    fig.colorbar(image, ax=ax, label=f"relative output error, one head on {mode}")
    ax.set(xlabel="head", ylabel="global-attention layer", xticks=range(heads), yticks=range(len(layers)),
           title="measured head damage")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
