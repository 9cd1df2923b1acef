#!/usr/bin/env bash
# Regenerates bags/sample: one synthetic scenario (town 2021_08_18_18_21_30 of seed 2026), 3 CAVs,
# 32-beam LiDAR of the material sensor model (the previous weights were trained on it), 8
# frames at 10 Hz (0.8 s: the size limit of ~15 MB allows no more), points cropped to the
# +-50 m perception range, MCAP with zstd chunks. The town is drawn from the train seed block
# (`--split train`): the sample bag was made before each split had its own block, when --split
# did not change the town, and the train block kept those seeds. Seed 2026 is none of the
# shipped weights' training seeds (--seed 1, 12 towns), nor a validate or test town (--seed
# 5001). Deterministic: the same code gives the same messages (up to the CDR alignment
# padding bytes, which rclpy's serializer leaves uninitialised).
# Usage: bags/make_sample.sh   (from the repo root, after `make env`)
set -euo pipefail
cd "$(dirname "$0")/.."
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
.venv/bin/gevbev synth --out "$work" --scenarios 1 --frames 8 --cavs 3 --seed 2026 \
  --beams 32 --lidar material --split train --points bin --quiet
rm -rf bags/sample
.venv/bin/gevbev convert "$work"/train/* --out bags/sample --crop 50 --quiet
du -sh bags/sample
