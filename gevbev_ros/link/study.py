"""`gevbev link-study`: the link demo over rates x losses x modes, a table and a plot.

Every cell of the grid (27 / 12 / 6 Mbit/s x loss 0 / 5 / 10 / 20 % x share_all, cpm_all,
cpm_road; deadline 100 ms) is one pass of `gevbev demo --link` (gevbev_ros.link.stack) on the
sample bag; beside the grid, variants of CPM_all: rate-adaptive answers (the ego's byte budget),
best-effort CPMs (instead of reliable) and 64 KB DDS datagrams (instead of 1,400 B radio
packets). One namespace set per rate; the loss changes between passes. The JSON is rewritten
after every pass (an interrupted study keeps what it measured); progress with ETA.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from gevbev_ros.demo import MODES, DemoConfig, fmt_or_na
from gevbev_ros.link.netns import Link, LinkSpec
from gevbev_ros.link.profile import PACKET_DEFAULT, PACKET_RADIO
from gevbev_ros.link.stack import LinkDemoConfig, run_pass

__all__ = ["StudyCell", "plot_study", "run_study", "study_cells", "study_table"]

RATES = (27.0, 12.0, 6.0)
LOSSES = (0.0, 0.05, 0.10, 0.20)
VARIANTS = ("fixed", "adaptive", "best_effort", "dds_64k")


@dataclass(frozen=True)
class StudyCell:
    """One pass: the link's rate and loss, the request mode and the variant (fixed: the
    demo's CPMs, reliable, radio packets; adaptive: with the ego's byte budget; best_effort:
    best-effort CPM QoS; dds_64k: 65,500-byte DDS datagrams)."""

    rate_mbit: float
    loss: float
    mode: str
    variant: str = "fixed"

    def link_config(self) -> LinkDemoConfig:
        return LinkDemoConfig(
            LinkSpec(self.rate_mbit, self.loss),
            packet_bytes=PACKET_DEFAULT if self.variant == "dds_64k" else PACKET_RADIO,
            modes=(self.mode,),
            reliability="best_effort" if self.variant == "best_effort" else "reliable",
            adaptive=self.variant == "adaptive",
        )


def study_cells(
    rates: Sequence[float] = RATES,
    losses: Sequence[float] = LOSSES,
    modes: Sequence[str] = MODES,
    variants: Sequence[str] = VARIANTS[1:],
) -> list[StudyCell]:
    """The grid (every rate x loss x mode, fixed) and the CPM_all variants: adaptive at the
    slowest rate at every loss and at the others at the second loss (5 %); best-effort and
    64 KB datagrams at the fastest rate at the second and the largest loss."""
    cells = [StudyCell(r, p, m) for r in rates for p in losses for m in modes]
    slow, fast = min(rates), max(rates)
    second = sorted(losses)[min(1, len(losses) - 1)]
    for variant in variants:
        if variant == "adaptive":
            cells += [StudyCell(slow, p, "cpm_all", variant) for p in losses]
            cells += [StudyCell(r, second, "cpm_all", variant) for r in rates if r != slow]
        elif variant in ("best_effort", "dds_64k"):
            some = dict.fromkeys((second, max(losses)))
            cells += [StudyCell(fast, p, "cpm_all", variant) for p in some]
        else:
            raise ValueError(f"unknown study variant {variant!r} (one of {VARIANTS[1:]})")
    return sorted(cells, key=lambda c: _priority(c, rates, losses))


def _priority(cell: StudyCell, rates: Sequence[float], losses: Sequence[float]) -> tuple[int, ...]:
    """Run order (an interrupted study keeps the most telling passes): the second loss (5 %)
    first, then no loss, the largest, the rest; the slowest rate first, then the fastest."""
    by_loss = sorted(losses)
    order = [by_loss[min(1, len(by_loss) - 1)], by_loss[0], by_loss[-1], *by_loss]
    by_rate = sorted(rates)
    rate_order = [by_rate[0], by_rate[-1], *by_rate]
    return (order.index(cell.loss), rate_order.index(cell.rate_mbit), VARIANTS.index(cell.variant))


def run_study(
    config: DemoConfig, cells: Sequence[StudyCell], json_out: Path, plot_out: Path | None
) -> dict[str, Any]:
    """Run every cell (one Link per rate, its loss set per pass); rows in json_out."""
    from gevbev_ros.demo import demo_inputs

    ckpt, cavs, frames = demo_inputs(config)
    rows: list[dict[str, Any]] = []
    out: dict[str, Any] = {
        "bag": str(config.bag),
        "frames": frames,
        "cavs": cavs,
        "deadline_ms": config.deadline_ms,
        "rows": rows,
    }
    started = time.monotonic()
    done = 0
    with contextlib.ExitStack() as stack:
        net: Link | None = None
        for cell in cells:
            if net is None or net.spec.rate_mbit != cell.rate_mbit:
                stack.close()  # one namespace set at a time, per rate
                net = stack.enter_context(Link(LinkSpec(cell.rate_mbit), cavs))
            net.set_loss(cell.loss)
            t0 = time.monotonic()
            result = run_pass(
                config, link=cell.link_config(), net=net, mode=cell.mode, ckpt=ckpt,
                cavs=cavs, frames=frames,
            )  # fmt: skip
            rows.append({**asdict(cell), **result, "pass_s": round(time.monotonic() - t0, 1)})
            json_out.write_text(json.dumps(out, indent=1))
            done += 1
            elapsed = time.monotonic() - started
            eta = elapsed / done * (len(cells) - done)
            lat = result["latency_ms"]["p50"]
            print(
                f"link-study {done}/{len(cells)}: {cell.rate_mbit:g} Mbit/s, loss "
                f"{100 * cell.loss:g} %, {cell.mode} {cell.variant}: deadline met "
                f"{100 * result['deadline_met']:.0f} %, p50 "
                f"{fmt_or_na(lat, '.0f')} ms; "
                f"{elapsed / 60:.0f} min, ETA {eta / 60:.0f} min",
                flush=True,
            )
    out["seconds"] = round(time.monotonic() - started, 1)
    json_out.write_text(json.dumps(out, indent=1))
    if plot_out is not None:
        plot_study(out, plot_out)
    print(study_table(out), flush=True)
    return out


def plot_study(study: dict[str, Any], path: Path) -> None:
    """Latency (p50, p90 as the bar's top) and deadline met vs loss: a column per rate, a
    line per mode (fixed) and per CPM_all variant."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows = study["rows"]
    rates = sorted({r["rate_mbit"] for r in rows}, reverse=True)
    series = [(m, "fixed") for m in MODES] + [("cpm_all", v) for v in VARIANTS[1:]]
    fig = Figure(figsize=(4.2 * len(rates), 7.5), constrained_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, len(rates), squeeze=False)
    deadline = study["deadline_ms"]
    for col, rate in enumerate(rates):
        lat_ax, met_ax = axes[0][col], axes[1][col]
        for i, (mode, variant) in enumerate(series):
            pts = sorted(
                (r["loss"], r) for r in rows
                if r["rate_mbit"] == rate and r["mode"] == mode and r["variant"] == variant
            )  # fmt: skip
            if not pts:
                continue
            label = mode if variant == "fixed" else f"{mode} {variant}"
            x = [100 * p + 0.4 * (i - len(series) / 2) for p, _ in pts]  # side by side
            p50 = [r["latency_ms"]["p50"] or float("nan") for _, r in pts]
            p90 = [r["latency_ms"]["p90"] or float("nan") for _, r in pts]
            line = lat_ax.plot(x, p50, marker="o", label=label)[0]
            lat_ax.vlines(x, p50, p90, color=line.get_color(), alpha=0.5)
            met_ax.plot(x, [100 * r["deadline_met"] for _, r in pts], marker="o", label=label)
        lat_ax.axhline(deadline, color="k", ls="--", lw=0.8)
        lat_ax.set_yscale("log")
        lat_ax.set_title(f"{rate:g} Mbit/s")
        lat_ax.set_ylabel("request -> fused map, ms (p50; line to p90)")
        met_ax.set_ylabel(f"deadline ({deadline:g} ms) met, %")
        met_ax.set_ylim(-5, 105)
        for ax in (lat_ax, met_ax):
            ax.set_xlim(-2, 22)
            ax.set_xlabel("packet loss per receiver, % (series side by side)")
            ax.grid(alpha=0.3)
    axes[1][0].legend(fontsize=7)
    fig.suptitle(
        f"gevbev link study: {study['frames']} frames, CAVs {', '.join(study['cavs'])} "
        f"(ego first), each vehicle a network namespace"
    )
    fig.savefig(path, dpi=110)


def study_table(study: dict[str, Any]) -> str:
    """Markdown tables of a study: per rate and loss, each mode's deadline met, latency p50 /
    p90 and link bytes per frame; the CPM_all variants beside fixed CPM_all; the air time of
    the metered CPM bytes per frame (what the paper's 28 ms / 0.8 ms estimate counts)."""
    rows, frames = study["rows"], max(study["frames"], 1)

    def cell(r: dict[str, Any] | None) -> str:
        if r is None:
            return "-"
        lat = r["latency_ms"]
        p50, p90 = fmt_or_na(lat["p50"], ".0f"), fmt_or_na(lat["p90"], ".0f")
        return (
            f"{100 * r['deadline_met']:.0f} % · {p50} / {p90} ms · "
            f"{r['bytes_on_link'] / frames / 1e3:,.0f} kB"
        )

    def find(rate: float, loss: float, mode: str, variant: str) -> dict[str, Any] | None:
        return next(
            (r for r in rows if (r["rate_mbit"], r["loss"], r["mode"], r["variant"])
             == (rate, loss, mode, variant)),
            None,
        )  # fmt: skip

    keys = sorted({(r["rate_mbit"], r["loss"]) for r in rows}, key=lambda k: (-k[0], k[1]))
    out = [
        "deadline met · latency p50 / p90 · bytes on the link per frame (all radios)",
        "",
        "| Mbit/s | loss | " + " | ".join(MODES) + " |",
        "|---|---|" + "---|" * len(MODES),
    ]
    for rate, loss in keys:
        cells = [cell(find(rate, loss, m, "fixed")) for m in MODES]
        out.append(f"| {rate:g} | {100 * loss:g} % | " + " | ".join(cells) + " |")
    variants = [v for v in VARIANTS if any(r["variant"] == v for r in rows)]
    out += [
        "",
        "CPM_all variants (fixed: reliable, 1,400 B datagrams, no budget); IoU_all road / object",
        "",
        "| Mbit/s | loss | " + " | ".join(variants) + " |",
        "|---|---|" + "---|" * len(variants),
    ]
    for rate, loss in keys:
        cells = []
        for v in variants:
            r = find(rate, loss, "cpm_all", v)
            iou = "" if r is None else (
                f" · IoU {_pct(r['iou_all']['road'])} / {_pct(r['iou_all']['object'])}"
            )  # fmt: skip
            cells.append(cell(r) + iou)
        out.append(f"| {rate:g} | {100 * loss:g} % | " + " | ".join(cells) + " |")
    clean = [r for r in rows if r["loss"] == 0 and r["variant"] == "fixed"]
    if clean:
        out += [
            "",
            "air time of the metered CPMs per frame (requests + responses) at the link rate, "
            "vs measured",
            "",
            "| mode | CPM bytes / frame | air time 27 / 12 / 6 Mbit/s | measured p50 (0 % loss) |",
            "|---|---|---|---|",
        ]
        for mode in MODES:
            rs = sorted((r for r in clean if r["mode"] == mode), key=lambda r: -r["rate_mbit"])
            if not rs:
                continue
            per_frame = rs[0]["cpm_bytes"] / frames
            air = " / ".join(f"{per_frame * 8 / (rate * 1e6) * 1e3:.1f}" for rate in RATES)
            measured = " / ".join(fmt_or_na(r["latency_ms"]["p50"], ".0f") for r in rs)
            out.append(f"| {mode} | {per_frame:,.0f} | {air} ms | {measured} ms |")
    return "\n".join(out)


def _pct(v: float | None) -> str:
    return fmt_or_na(v, ".1f")
