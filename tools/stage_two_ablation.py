"""Fused AP of stage one vs stage two by score rule, keypoint cap and keypoint encoding.

Usage: python tools/stage_two_ablation.py [--data data/synth/validate] [--every 2]
           [--caps 4096,1024,512,256] [--json docs/results/stage_two_ablation.json]

A decision tool: it runs on the validate split by default (the test split is for final
tables only). Detection only (no maps): per frame the model runs once per CAV with the
evaluation's stage-one score threshold, the ego's own car is dropped from every CAV's boxes
(gevbev_core.boxes.ego, as `gevbev eval`), the boxes are late-fused in the ego frame and
refined with every CAV's keypoints, for each score rule of RoiHeadConfig and each keypoint
cap; the COMPACT keypoint encoding is applied to the keypoints (round trip) at the model's
own cap. Prints and writes AP@0.3/0.5/0.7 (%), global ranking and OpenCOOD's default.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

REPO = Path(__file__).resolve().parent.parent


def _ap(meter: Any) -> dict[str, Any]:
    def pct(ranking: str) -> dict[str, float]:
        return {f"ap{round(100 * t)}": round(100 * v, 2) for t, v in meter.ap(ranking).items()}

    return {**pct("global"), "opencood_default": pct("frame")}


def main(argv: list[str] | None = None) -> int:
    sys.path.insert(0, str(REPO))
    from gevbev_core.boxes.ego import drop_ego, drop_ego_per_cav, ego_box
    from gevbev_core.cpm.keypoint_encoding import decode_keypoints, encode_keypoints
    from gevbev_core.data.opv2v import Opv2vScenario
    from gevbev_core.data.sample import CropRange, build_sample
    from gevbev_core.eval.run import (
        EVAL_SCORE_THRESHOLD,
        data_split,
        predict_frame,
        scenario_folders,
        score_threshold_of,
    )
    from gevbev_core.metrics.detection import DetectionApMeter
    from gevbev_core.model.checkpoint import load_checkpoint
    from gevbev_core.model.heads.det import late_fusion
    from gevbev_core.model.heads.keypoints import Keypoints
    from gevbev_core.model.heads.roi import SCORE_MODES

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=REPO / "data" / "synth" / "validate")
    ap.add_argument("--ckpt", type=Path, default=REPO / "gevbev_core" / "weights" / "gevbev.pt")
    ap.add_argument("--every", type=int, default=2, help="every k-th frame of each scenario")
    ap.add_argument("--caps", default="4096,1024,512,256")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--score-threshold", type=float, default=EVAL_SCORE_THRESHOLD)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    model, _ = load_checkpoint(args.ckpt)
    head = model.roi_head
    if head is None:
        print(f"{args.ckpt}: the model has no stage two", file=sys.stderr)
        return 1
    base = head.config
    caps = [int(c) for c in args.caps.split(",")]
    crop = CropRange()
    meters: dict[str, Any] = {"stage_one": DetectionApMeter()}
    kept: dict[int, list[int]] = {c: [] for c in caps}
    packed: list[int] = []
    frames, start = 0, time.monotonic()
    with score_threshold_of(model, args.score_threshold):
        for sdir in scenario_folders(args.data):
            sc = Opv2vScenario(sdir)
            for fi in sc.frame_indices[:: args.every]:
                frame = sc.read_frame(fi)
                truth = build_sample(frame, crop=crop)
                tfs, gt, fid = truth.t_ego_from_cav, truth.boxes.data, truth.frame_id
                own = ego_box(frame)

                def add(
                    name: str,
                    boxes: np.ndarray,
                    scores: np.ndarray,
                    gt: np.ndarray = gt,
                    own: np.ndarray = own,
                ) -> None:
                    boxes, scores = drop_ego(boxes, scores, own)
                    keep = crop.contains_xy(boxes)
                    meters.setdefault(name, DetectionApMeter()).add(boxes[keep], scores[keep], gt)

                for cap in caps:
                    head.config = dataclasses.replace(base, max_keypoints=cap)
                    preds = predict_frame(model, frame)
                    parts = [p.keypoints for p in preds if p.keypoints is not None]
                    kept[cap] += [len(k) for k in parts]
                    boxes, scores = drop_ego_per_cav(
                        [p.detections.boxes for p in preds],
                        [p.detections.scores for p in preds],
                        list(tfs),
                        own,
                    )
                    fused = late_fusion(boxes, scores, list(tfs))
                    if cap == caps[0]:
                        add("stage_one", fused.boxes, fused.scores)
                    variants = {f"cap{cap}": parts}
                    if cap == base.max_keypoints:
                        packed += [len(encode_keypoints(k)) for k in parts]
                        variants[f"cap{cap}_compact"] = [
                            decode_keypoints(encode_keypoints(k), k.frame_id) for k in parts
                        ]
                    for tag, ks in variants.items():
                        kp = Keypoints.concat(
                            [k.transformed(t, fid) for k, t in zip(ks, tfs, strict=True)],
                            fid,
                            base.keypoint_channels,
                        )
                        modes = SCORE_MODES if tag == f"cap{base.max_keypoints}" else (base.score,)
                        for mode in modes:
                            head.config = dataclasses.replace(base, max_keypoints=cap, score=mode)
                            r = head.refine(fused.boxes, fused.scores, kp)
                            add(f"stage_two_{tag}_{mode}", r.boxes, r.scores)
                frames += 1
                print(f"frame {frames} ({time.monotonic() - start:.0f} s)", flush=True)
    head.config = base
    result = {
        "data": str(args.data),
        "split": data_split(args.data),
        "score_threshold": args.score_threshold,
        "every": args.every,
        "frames": frames,
        "default": {"max_keypoints": base.max_keypoints, "score": base.score},
        "keypoints_per_cav": {str(c): float(np.mean(kept[c])) for c in caps},
        "compact_keypoint_bytes_per_cav": float(np.mean(packed)) if packed else None,
        "ap": {name: _ap(m) for name, m in meters.items()},
    }
    print(json.dumps(result, indent=1))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
