#!/usr/bin/env bash
# Regenerates bags/sample: one synthetic test scenario (seed 2026, not a training seed), 3 CAVs,
# 32-beam LiDAR of the material sensor model (what the shipped weights were trained on), 8
# frames at 10 Hz (0.8 s: the size limit of ~15 MB allows no more), points cropped to the
# +-50 m perception range, MCAP with zstd chunks. Deterministic: the same code gives the same
# messages.
# Usage: bags/make_sample.sh   (from the repo root, after `make env`)
set -euo pipefail
cd "$(dirname "$0")/.."
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
.venv/bin/gevbev synth --out "$work" --scenarios 1 --frames 8 --cavs 3 --seed 2026 \
  --beams 32 --lidar material --split test --points bin --quiet
rm -rf bags/sample
.venv/bin/gevbev convert "$work"/test/* --out bags/sample --crop 50 --quiet
du -sh bags/sample
