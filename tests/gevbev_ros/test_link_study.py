"""The link study's grid and plot (the passes themselves: test_link's demo through the link)."""

from __future__ import annotations

from pathlib import Path

import pytest
from PIL import Image

from gevbev_ros.link.study import StudyCell, plot_study, study_cells, study_table


def test_study_grid_is_every_rate_loss_and_mode_plus_the_cpm_all_variants() -> None:
    cells = study_cells()
    grid = [c for c in cells if c.variant == "fixed"]
    assert len(grid) == 3 * 4 * 3 and len(set(grid)) == len(grid)
    assert {(c.rate_mbit, c.loss) for c in grid} == {
        (r, p) for r in (27.0, 12.0, 6.0) for p in (0.0, 0.05, 0.10, 0.20)
    }
    adaptive = {(c.rate_mbit, c.loss) for c in cells if c.variant == "adaptive"}
    assert adaptive == {(6.0, p) for p in (0.0, 0.05, 0.10, 0.20)} | {(27.0, 0.05), (12.0, 0.05)}
    assert {c.mode for c in cells if c.variant != "fixed"} == {"cpm_all"}
    for v in ("best_effort", "dds_64k"):
        assert {(c.rate_mbit, c.loss) for c in cells if c.variant == v} == {
            (27.0, 0.05),
            (27.0, 0.2),
        }
    assert len(cells) == 36 + 6 + 2 + 2
    link = StudyCell(6.0, 0.05, "cpm_all", "dds_64k").link_config()
    assert link.packet_bytes == 65500 and link.reliability == "reliable" and not link.adaptive
    link = StudyCell(6.0, 0.05, "cpm_all", "best_effort").link_config()
    assert link.packet_bytes == 1400 and link.reliability == "best_effort"
    assert StudyCell(6.0, 0.05, "cpm_all", "adaptive").link_config().adaptive
    with pytest.raises(ValueError, match="variant"):
        study_cells(variants=["turbo"])


def test_plot_study_writes_a_png(tmp_path: Path) -> None:
    rows = []
    for i, c in enumerate(study_cells(rates=(27.0, 6.0), losses=(0.0, 0.2))):
        lat = {"p50": 10.0 + i, "p90": 20.0 + i, "max": 30.0 + i}
        rows.append(
            {**c.__dict__, "latency_ms": lat, "deadline_met": 1.0 - 0.1 * c.loss,
             "bytes_on_link": 8000 * (i + 1), "cpm_bytes": 8000, "iou_all": {"road": 40.0,
             "object": None}}
        )  # fmt: skip
    out = tmp_path / "study.png"
    study = {"rows": rows, "deadline_ms": 100.0, "frames": 8, "cavs": ["1", "2"]}
    plot_study(study, out)
    table = study_table(study)
    first = next(r for r in rows if (r["rate_mbit"], r["loss"], r["mode"], r["variant"])
                 == (27.0, 0.0, "share_all", "fixed"))  # fmt: skip
    p50, p90 = first["latency_ms"]["p50"], first["latency_ms"]["p90"]
    kb = first["bytes_on_link"] / 8 / 1e3
    assert f"| 27 | 0 % | 100 % · {p50:.0f} / {p90:.0f} ms · {kb:,.0f} kB |" in table, table
    assert "IoU 40.0 / n/a" in table and "| cpm_all | 1,000 | 0.3 / 0.7 / 1.3 ms |" in table
    with Image.open(out) as im:
        assert im.format == "PNG" and im.size[0] > 600
