"""Evaluation: BEV IoU_all / IoU_obs, calibration, JIoU, and detection AP."""

from gevbev_core.metrics.bev import (
    BevIouMeter,
    BevIouResult,
    CalibrationCurve,
    CalibrationMeter,
    calibration_curve,
    jiou,
    jiou_matched,
    positive_prediction,
)
from gevbev_core.metrics.detection import DetectionApMeter, match_frame, voc_ap

__all__ = [
    "BevIouMeter",
    "BevIouResult",
    "CalibrationCurve",
    "CalibrationMeter",
    "DetectionApMeter",
    "calibration_curve",
    "jiou",
    "jiou_matched",
    "match_frame",
    "positive_prediction",
    "voc_ap",
]
