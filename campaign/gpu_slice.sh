#!/usr/bin/env bash
# One stage-one training slice of issue 12's campaign on a GPU machine, resumable: the
# checkpoint and the log land in $OUT (on the workplace's lent device, what comes back).
#
#   bash campaign/gpu_slice.sh            # on the GPU machine, from the repository root
#
# It continues campaign/gpu_stage_one.pt when that exists (commit the returned checkpoint
# there; the next slice resumes it exactly), else starts from the CPU campaign's weights
# (campaign/finetune_mix.pt). Data: towns generated while it trains (--stream carla,material,
# new seeds), so nothing but this repository is needed. Where python lacks spconv and its
# helpers, carried cp312 wheels in .whl/ are installed first (campaign/README.md says how to
# fetch them). Settings (environment):
#   MINUTES   training minutes of this slice (default 6: a 15-minute lease leaves room for
#             the machine's start, the install and the transfers)
#   DEVICE    cuda (default) or cpu (to try the script on a machine without a GPU)
#   PYTHON    the interpreter (default python3); OUT where the files go (default data/gpu)
#   WORKERS   town-generating processes (default: cores - 4); THREADS torch CPU threads (1:
#             with OMP_WAIT_POLICY=PASSIVE and busy cores more were slower, platform-notes)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
OUT=${OUT:-data/gpu}
MINUTES=${MINUTES:-6}
DEVICE=${DEVICE:-cuda}
THREADS=${THREADS:-1}
WORKERS=${WORKERS:-$(($(nproc) > 6 ? $(nproc) - 4 : 2))}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 OMP_WAIT_POLICY=PASSIVE PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
if ! "$PY" -c "import spconv" 2>/dev/null; then
    if ! ls .whl/*.whl >/dev/null 2>&1; then
        echo "gpu_slice: $PY has no spconv and .whl/ holds no wheels (campaign/README.md)" >&2
        exit 2
    fi
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
        --target /tmp/gevbev-site .whl/*.whl
    export PYTHONPATH="$PYTHONPATH:/tmp/gevbev-site"
fi
ckpt="$OUT/gpu_stage_one.pt"
if [ -f campaign/gpu_stage_one.pt ] && [ ! -f "$ckpt" ]; then
    cp campaign/gpu_stage_one.pt "$ckpt"  # the run resumes from its --out
fi
{
    date -u +"gpu_slice: start %Y-%m-%d %H:%M:%S UTC, commit $(git rev-parse --short HEAD 2>/dev/null || echo '?')"
    if [ "$DEVICE" = cuda ]; then nvidia-smi --query-gpu=name,memory.total --format=csv,noheader; fi
    "$PY" -c "import torch, spconv; print('torch', torch.__version__, 'cuda', torch.cuda.is_available(), 'spconv', spconv.__version__)"
    echo "gpu_slice: $MINUTES min, device $DEVICE, $WORKERS workers, $THREADS threads -> $ckpt"
    "$PY" -m gevbev_ros.cli train --init campaign/finetune_mix.pt --stream carla,material \
        --seed 7401 --steps 6000 --batch-size 8 --lr 3e-4 --annealing 0.01 \
        --device "$DEVICE" --threads "$THREADS" --workers "$WORKERS" \
        --checkpoint-minutes 2 --stop-after-minutes "$MINUTES" --log-every 10 --out "$ckpt"
    "$PY" -c "
import sys, torch
s = torch.load(sys.argv[1], map_location='cpu', weights_only=False)
print(f\"gpu_slice: step {s['step']}, {s['samples_seen']} samples, {s['towns_seen']} towns, \"
      f\"{s['wall_seconds'] / 60:.1f} min wall, {s['cpu_seconds'] / 3600:.2f} CPU-h in all\")
" "$ckpt"
} 2>&1 | tee -a "$OUT/gpu_slice.log"
