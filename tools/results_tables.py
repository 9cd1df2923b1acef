"""Markdown tables of docs/RESULTS.md from the JSON files of the evaluation commands.

Usage: python tools/results_tables.py eval EVAL_JSON
       python tools/results_tables.py cpm CPM_SWEEP_JSON [--u-ego 0.5]
       python tools/results_tables.py noise LOC_NOISE_JSON
       python tools/results_tables.py threshold EVAL_JSON ...   (one per score threshold)
       python tools/results_tables.py stage-two STAGE_TWO_ABLATION_JSON
       python tools/results_tables.py ablation ABLATION_JSON   (tools/equal_budget_ablation.py)

Prints the table to stdout (numbers as the JSON holds them, rounded for reading), so that
the tables in RESULTS are the measured figures and nothing typed by hand.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

LAYERS = ("road", "object")
APS = ("ap30", "ap50", "ap70")


def _f(v: Any, digits: int = 1) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}"


def _ci(part: dict[str, Any], key: str) -> str:
    ci = part.get(f"{key}_ci95")
    if not ci or None in ci:
        return _f(part.get(key))
    return f"{_f(part[key])} [{ci[0]:.1f}, {ci[1]:.1f}]"


def eval_table(r: dict[str, Any]) -> str:
    """Fused and ego-only figures of one `gevbev eval` JSON."""
    e = r["ego_only"]
    rows = [("", "fused", "ego only")]
    for layer in LAYERS:
        for key, name in (("iou_all", "IoU_all"), ("iou_obs", "IoU_obs")):
            rows.append((f"{layer} {name} (%)", _ci(r[layer], key), _ci(e[layer], key)))
        rows.append(
            (
                f"{layer} IoU_all ceiling (%)",
                _f(r[layer]["iou_all_ceiling"]),
                _f(e[layer]["iou_all_ceiling"]),
            )
        )
        rows.append(
            (
                f"{layer} IoU_all / IoU_obs, mean of frames (%)",
                f"{_f(r[layer]['iou_all_frame_mean'])} / {_f(r[layer]['iou_obs_frame_mean'])}",
                f"{_f(e[layer]['iou_all_frame_mean'])} / {_f(e[layer]['iou_obs_frame_mean'])}",
            )
        )
        rows.append(
            (
                f"{layer} calibration offset, bins / cell-weighted",
                f"{_f(r[layer]['calibration_offset'], 3)} / "
                f"{_f(r[layer]['calibration_offset_weighted'], 3)}",
                f"{_f(e[layer]['calibration_offset'], 3)} / "
                f"{_f(e[layer]['calibration_offset_weighted'], 3)}",
            )
        )
    d, de = r["detection"], e["detection"]
    for ap in APS:
        rows.append((f"AP@0.{ap[2]} (%), global ranking", _ci(d, ap), _ci(de, ap)))
    rows.append(
        (
            "AP@0.3 / 0.5 / 0.7 (%), OpenCOOD default ranking",
            " / ".join(_f(d["opencood_default"][a]) for a in APS),
            " / ".join(_f(de["opencood_default"][a]) for a in APS),
        )
    )
    if "stage_one" in d:
        rows.append(
            (
                "AP@0.3 / 0.5 / 0.7 (%), stage one (global)",
                " / ".join(_f(d["stage_one"][a]) for a in APS),
                " / ".join(_f(de["stage_one"][a]) for a in APS),
            )
        )
    return _md(rows)


def cpm_table(records: list[dict[str, Any]], u_ego: float) -> str:
    rows: list[tuple[str, ...]] = [
        (
            "layer",
            "strategy",
            "paper count (8 B/cell)",
            "COMPACT",
            "share-all (paper count)",
            "reduction vs share-all",
            "fused IoU_all",
            "share-all IoU_all",
            "share-all on the map: IoU_all / paper count",
        )
    ]
    for r in records:
        if abs(r["u_ego"] - u_ego) > 1e-9:
            continue
        name = "CPM_all" if r["strategy"] == "all" else "CPM_road (GT map)"
        red = 100 * (1 - r["bytes_paper"] / r["bytes_share_all"]) if r["bytes_share_all"] else None
        on_map = (
            f"{_f(r['iou_all_share_all_on_map'])} / {r['bytes_share_all_on_map']:,.0f} B"
            if r["strategy"] == "road"
            else ""
        )
        rows.append(
            (
                r["layer"],
                name,
                f"{r['bytes_paper']:,.0f} B",
                f"{r['bytes_compact']:,.0f} B",
                f"{r['bytes_share_all']:,.0f} B",
                f"{_f(red)} %",
                _f(r["iou_all"]),
                _f(r["iou_all_share_all"]),
                on_map,
            )
        )
    return _md(rows)


def noise_table(results: list[dict[str, Any]]) -> str:
    head = ["translation / rotation sigma"]
    head += [f"{r['loc_noise'][0]:g} m / {r['loc_noise'][1]:g} deg" for r in results]
    rows: list[tuple[str, ...]] = [tuple(head)]
    e = results[0]["ego_only"]
    for layer in LAYERS:
        name = f"{layer} IoU_all fused (%) (ego only {_f(e[layer]['iou_all'])})"
        rows.append((name, *(_f(r[layer]["iou_all"]) for r in results)))
    rows.append(
        (
            "AP@0.5 / AP@0.7 (%), stage two",
            *(f"{_f(r['detection']['ap50'])} / {_f(r['detection']['ap70'])}" for r in results),
        )
    )
    if "stage_one" in results[0]["detection"]:
        rows.append(
            (
                "AP@0.7 (%), stage one",
                *(_f(r["detection"]["stage_one"]["ap70"]) for r in results),
            )
        )
    return _md(rows)


def threshold_table(results: list[dict[str, Any]]) -> str:
    rows: list[tuple[str, ...]] = [
        (
            "stage-one score threshold",
            "AP@0.3 / 0.5 / 0.7, global (%)",
            "AP@0.3 / 0.5 / 0.7, OpenCOOD default (%)",
            "stage one, global (%)",
            "ego only AP@0.5 global / OpenCOOD (%)",
        )
    ]
    for r in sorted(results, key=lambda r: -r["protocol"]["detection"]["score_threshold"]):
        d, de = r["detection"], r["ego_only"]["detection"]
        rows.append(
            (
                f"{r['protocol']['detection']['score_threshold']:g}",
                " / ".join(_f(d[a]) for a in APS),
                " / ".join(_f(d["opencood_default"][a]) for a in APS),
                " / ".join(_f(d["stage_one"][a]) for a in APS) if "stage_one" in d else "",
                f"{_f(de['ap50'])} / {_f(de['opencood_default']['ap50'])}",
            )
        )
    return _md(rows)


def stage_two_table(r: dict[str, Any]) -> str:
    rows: list[tuple[str, ...]] = [
        ("keypoints per CAV", "score rule", "keypoint encoding", "AP@0.3 / 0.5 / 0.7 (%)")
    ]
    rules = {"product": "sqrt(s1 x IoU)", "iou": "predicted IoU", "stage_one": "stage-one score"}
    default = r["default"]
    for name, ap in r["ap"].items():
        aps = " / ".join(_f(ap[a]) for a in APS)
        if name == "stage_one":
            rows.append(("(stage one)", "", "", aps))
            continue
        tag = name[len("stage_two_cap") :]
        compact = "_compact_" in tag
        cap, rule = tag.split("_compact_" if compact else "_", 1)
        mark = " (default)" if int(cap) == default["max_keypoints"] else ""
        rule_mark = " (default)" if rule == default["score"] else ""
        rows.append(
            (
                f"{cap}{mark}",
                f"{rules.get(rule, rule)}{rule_mark}",
                "COMPACT" if compact else "float32",
                aps,
            )
        )
    return _md(rows)


def _md(rows: list[tuple[str, ...]]) -> str:
    out = ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(rows[0])]
    out += ["| " + " | ".join(r) + " |" for r in rows[1:]]
    return "\n".join(out)


#: the paper's module columns of Table ablation: point-based Gaussian, evidential loss, free space
MODULES = {
    "bev": "- / - / x",
    "evibev": "- / x / x",
    "gevbev-nofs": "x / x / -",
    "gevbev": "x / x / x",
}


def ablation_table(doc: dict[str, Any]) -> str:
    """The ablation at equal budget: per variant its run, fused IoU and calibration on each
    validate set (cells "set 1 / set 2 ..."), the paper's OPV2V figures beside them."""
    runs, paper = doc["runs"], doc["paper"]
    sets = list(next(iter(runs.values()))["val"])
    keys = ("road_all", "road_obs", "object_all", "object_obs", "road_cal", "object_cal")
    head = (
        "| model | G.s. / L_edl / Ag. | steps | CPU-min | "
        + " | ".join(f"{k.replace('_', ' ')}" for k in keys)
        + " | paper: road all / obs | paper: object all / obs | paper: calibration road / object |"
    )
    lines = [head, "|" + "---|" * (4 + len(keys) + 3)]
    for name, r in runs.items():
        cells = []
        for k in keys:
            digits = 3 if k.endswith("cal") else 1
            cells.append(" / ".join(_f(r["val"][v]["fused"][k], digits) for v in sets))
        pp = paper[name]
        lines.append(
            f"| {name} | {MODULES[name]} | {r['steps']} | {r['cpu_minutes']:.1f} | "
            + " | ".join(cells)
            + f" | {_f(pp['road_all'])} / {_f(pp['road_obs'])} | {_f(pp['object_all'])} / "
            f"{_f(pp['object_obs'])} | {_f(pp['road_cal'], 3)} / {_f(pp['object_cal'], 3)} |"
        )
    frames = " / ".join(str(next(iter(runs.values()))["val"][v]["frames"]) for v in sets)
    return "\n".join(lines) + f"\n\ncells: {' / '.join(sets)} validate ({frames} frames), fused"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("kind", choices=("eval", "cpm", "noise", "threshold", "stage-two", "ablation"))
    p.add_argument("json", type=Path, nargs="+")
    p.add_argument("--u-ego", type=float, default=0.5)
    args = p.parse_args(argv)
    docs = [json.loads(path.read_text()) for path in args.json]
    if args.kind == "eval":
        print(eval_table(docs[0]))
    elif args.kind == "cpm":
        print(cpm_table(docs[0], args.u_ego))
    elif args.kind == "noise":
        print(noise_table(docs[0]))
    elif args.kind == "threshold":
        print(threshold_table(docs))
    elif args.kind == "ablation":
        print(ablation_table(docs[0]))
    else:
        print(stage_two_table(docs[0]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
