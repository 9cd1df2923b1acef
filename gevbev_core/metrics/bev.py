"""BEV map metrics: IoU_all / IoU_obs, uncertainty calibration, JIoU of evidence mass."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from gevbev_core.boxes.ops import points_in_any_box, points_in_boxes

__all__ = [
    "BevIouMeter",
    "BevIouResult",
    "CalibrationCurve",
    "CalibrationMeter",
    "calibration_curve",
    "jiou",
    "jiou_matched",
    "positive_prediction",
]

B = NDArray[np.bool_]
F64 = NDArray[np.float64]
Fl = NDArray[np.floating]


def positive_prediction(probs: Fl, unc: Fl | None = None, u_thr: float | None = None) -> B:
    """Bool[...]: p_fg > p_bg (probs [..., 2] in (fg, bg) order) and, with u_thr, u <= u_thr."""
    p = np.asarray(probs)
    pos = p[..., 0] > p[..., 1]
    if u_thr is not None:
        if unc is None:
            raise ValueError("positive_prediction: u_thr given without unc")
        pos &= np.asarray(unc) <= u_thr
    return np.asarray(pos, np.bool_)


@dataclass(frozen=True)
class BevIouResult:
    """IoUs in [0, 1] (nan when undefined).

    iou_all / iou_obs pool the dataset: sum of intersections over sum of unions. The
    *_frame_mean variants average per-frame IoUs over frames with a non-empty union, which
    is what the GevBEV reference code reports (use them to compare with the paper).
    iou_all_ceiling: the pooled IoU_all of a perfect classifier of the observed cells (right on
    every observed cell, negative elsewhere): |GT & observed| / |GT|, the sensing limit.
    """

    iou_all: float
    iou_obs: float
    iou_all_frame_mean: float
    iou_obs_frame_mean: float
    frames: int
    iou_all_ceiling: float = float("nan")


@dataclass
class BevIouMeter:
    """Accumulates IoU_all (whole grid) and IoU_obs (observed cells only) over frames.

    counts: per frame (intersection, union, intersection_obs, union_obs, GT & observed, GT).
    """

    counts: list[tuple[int, int, int, int, int, int]] = field(default_factory=list)

    def add(self, pred_pos: B, gt: B, observed: B) -> None:
        """One frame: bool masks of the same shape over the grid's cells.

        pred_pos: positive predictions (positive_prediction); forced negative where not
        observed (no guess is made there). gt: ground-truth foreground. observed: a centre
        within nu of the cell centre (EvidenceField.observed).
        """
        p, g, o = (np.asarray(x, np.bool_) for x in (pred_pos, gt, observed))
        if not (p.shape == g.shape == o.shape):
            raise ValueError(f"BevIouMeter.add: shapes {p.shape}, {g.shape}, {o.shape} differ")
        p = p & o
        self.counts.append(
            (
                int((p & g).sum()),
                int((p | g).sum()),
                int((p & g).sum()),  # p is inside o already
                int(((p | g) & o).sum()),
                int((g & o).sum()),
                int(g.sum()),
            )
        )

    def _counts(self) -> NDArray[np.float64]:
        return np.array(self.counts, np.float64).reshape(-1, 6)

    def resampled(self, frame_weights: NDArray[np.integer]) -> tuple[F64, F64]:
        """Pooled (iou_all float64[B], iou_obs float64[B]) of B resampled sets of frames:
        frame_weights int[B, F] = how often each of the F frames is drawn (nan: empty union)."""
        w = np.asarray(frame_weights, np.float64)
        c = self._counts()
        if w.ndim != 2 or w.shape[1] != len(c):
            raise ValueError(f"BevIouMeter.resampled: weights [B, {len(c)}] needed, not {w.shape}")
        s = w @ c
        with np.errstate(invalid="ignore", divide="ignore"):
            return s[:, 0] / s[:, 1], s[:, 2] / s[:, 3]

    def result(self) -> BevIouResult:
        c = self._counts()

        def pooled(i: int, u: int) -> float:
            return float(c[:, i].sum() / c[:, u].sum()) if c[:, u].sum() > 0 else float("nan")

        def frame_mean(i: int, u: int) -> float:
            ok = c[:, u] > 0
            return float((c[ok, i] / c[ok, u]).mean()) if ok.any() else float("nan")

        return BevIouResult(
            pooled(0, 1),
            pooled(2, 3),
            frame_mean(0, 1),
            frame_mean(2, 3),
            len(c),
            pooled(4, 5),
        )


@dataclass(frozen=True)
class CalibrationCurve:
    """Accuracy against uncertainty: bins [k/n, (k+1)/n) (last bin closed at 1, so u = 1, a
    cell observed but without any evidence, counts in the last bin [1 - 1/n, 1]).

    bin_centers float64[n]; accuracy float64[n] (nan for empty bins); counts int64[n];
    ideal = 1 - u/2 at the bin centres; average_offset = mean over non-empty bins of
    |accuracy - ideal| (the paper's Table uncq figure); average_offset_weighted = the same
    weighted by the bins' sample counts (what a sample sees on average); u_one: samples with
    u == 1 (in the last bin).
    """

    bin_centers: F64
    accuracy: F64
    counts: NDArray[np.int64]
    ideal: F64
    average_offset: float
    average_offset_weighted: float = float("nan")
    u_one: int = 0


@dataclass
class CalibrationMeter:
    """Histogram of (uncertainty bin, GT class, correct) over observed cells of many frames.

    balance="bin" weights each sample by 1 / (count of its GT class in its bin), as the
    reference code does, so a bin's accuracy is the mean of its per-class accuracies;
    "global" uses the class counts over all samples instead.
    """

    n_bins: int = 10
    balance: str = "bin"
    hist: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    u_one: int = 0

    def __post_init__(self) -> None:
        if self.balance not in ("bin", "global"):
            raise ValueError(
                f"CalibrationMeter.balance must be 'bin' or 'global', got {self.balance!r}"
            )
        self.hist = np.zeros((self.n_bins, 2, 2), np.int64)

    def add(self, pred_fg: B, unc: Fl, gt_fg: B) -> None:
        """Samples bool[N] prediction (fg = True), float[N] u in [0, 1], bool[N] GT."""
        p = np.asarray(pred_fg, np.bool_).ravel()
        u = np.asarray(unc, np.float64).ravel()
        g = np.asarray(gt_fg, np.bool_).ravel()
        if not (len(p) == len(u) == len(g)):
            raise ValueError("CalibrationMeter.add: pred_fg, unc and gt_fg lengths differ")
        k = np.clip(np.floor(u * self.n_bins).astype(np.int64), 0, self.n_bins - 1)
        self.u_one += int((u >= 1.0).sum())
        flat = (k * 2 + g) * 2 + (p == g)
        self.hist += np.bincount(flat, minlength=self.n_bins * 4).reshape(self.n_bins, 2, 2)

    def curve(self) -> CalibrationCurve:
        h = self.hist.astype(np.float64)
        n_cls = h.sum(2)  # [bins, class]
        correct = h[:, :, 1]
        if self.balance == "bin":
            w = np.where(n_cls > 0, 1.0 / np.maximum(n_cls, 1), 0.0)
        else:
            tot = n_cls.sum(0)
            w = np.broadcast_to(np.where(tot > 0, 1.0 / np.maximum(tot, 1), 0.0), n_cls.shape)
        num = (correct * w).sum(1)
        den = (n_cls * w).sum(1)
        counts = self.hist.sum((1, 2))
        acc = np.where(counts > 0, num / np.where(den > 0, den, 1.0), np.nan)
        centers = (np.arange(self.n_bins) + 0.5) / self.n_bins
        ideal = 1.0 - centers / 2
        ok = counts > 0
        gap = np.abs(acc[ok] - ideal[ok])
        off = float(gap.mean()) if ok.any() else float("nan")
        off_w = float((gap * counts[ok]).sum() / counts[ok].sum()) if ok.any() else float("nan")
        return CalibrationCurve(centers, acc, counts, ideal, off, off_w, self.u_one)


def calibration_curve(
    pred_fg: B, unc: Fl, gt_fg: B, *, n_bins: int = 10, balance: str = "bin"
) -> CalibrationCurve:
    """Calibration curve of one set of samples (see CalibrationMeter)."""
    meter = CalibrationMeter(n_bins, balance)
    meter.add(pred_fg, unc, gt_fg)
    return meter.curve()


def jiou(points_xy: Fl, weight: Fl, pred_boxes: Fl, gt_boxes: Fl) -> tuple[float, float]:
    """(JIoU, IoU) of the BEV regions covered by pred_boxes and by gt_boxes, on sample points.

    points_xy float[P, 2]: sample points, e.g. the observed cell centres of a raster;
    weight float[P] >= 0: their evidence mass (e.g. foreground evidence e_fg). With P the
    points inside any predicted box and G those inside any GT box (BEV, boundary included):
    JIoU = sum(weight over P & G) / sum(weight over P | G), IoU = |P & G| / |P | G|;
    nan when the denominator is 0.
    """
    pts = np.asarray(points_xy, np.float64).reshape(-1, 2)
    w = np.asarray(weight, np.float64).ravel()
    if len(w) != len(pts):
        raise ValueError(f"jiou: {len(pts)} points but {len(w)} weights")
    in_p = points_in_any_box(pts, pred_boxes)
    in_g = points_in_any_box(pts, gt_boxes)
    return _ratio(w, in_p & in_g, in_p | in_g)


def jiou_matched(points_xy: Fl, weight: Fl, boxes_a: Fl, boxes_b: Fl) -> tuple[F64, F64]:
    """Per matched pair (boxes_a[i], boxes_b[i]), both [N, 7]: JIoU float64[N] and IoU
    float64[N] on the sample points, as jiou (nan where a pair covers no weight / no point)."""
    pts = np.asarray(points_xy, np.float64).reshape(-1, 2)
    w = np.asarray(weight, np.float64).ravel()
    ma, mb = points_in_boxes(pts, boxes_a), points_in_boxes(pts, boxes_b)  # [P, N]
    if ma.shape != mb.shape:
        raise ValueError(f"jiou_matched: {ma.shape[1]} boxes_a but {mb.shape[1]} boxes_b")
    inter, union = ma & mb, ma | mb
    wi, wu = w @ inter, w @ union
    ni, nu = inter.sum(0), union.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        j = np.where(wu > 0, wi / wu, np.nan)
        i = np.where(nu > 0, ni / nu, np.nan)
    return j, i


def _ratio(w: F64, inter: B, union: B) -> tuple[float, float]:
    wu = float(w[union].sum())
    nu = int(union.sum())
    j = float(w[inter].sum()) / wu if wu > 0 else float("nan")
    i = int(inter.sum()) / nu if nu > 0 else float("nan")
    return j, i
