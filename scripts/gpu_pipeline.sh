#!/usr/bin/env bash
# On the GPU machine, after `bash scripts/gpu_check.sh tests` (or any in-place CUDA build): the
# pipeline's GPU test, a timed short run to extrapolate, then the full schedule in resumable
# chunks (so that no single command runs longer than 10 min: train.py --resume continues).
# Results go to $OUT (else ./out/pipeline_gpu): log.jsonl, metrics.{json,md}, relit images.
#   bash scripts/gpu_pipeline.sh test        pytest -m cuda tests/test_pipeline.py
#   bash scripts/gpu_pipeline.sh short       2000 + 500 iterations on the demo scene, evaluate (timing)
#   bash scripts/gpu_pipeline.sh full        full schedule (configs/full_gpu.yaml), resumable; rerun until done
#   SCENE=assets/scenes/tiny bash scripts/gpu_pipeline.sh full
set -uo pipefail
cd "$(dirname "$0")/.."
OUTDIR=${OUT:-$PWD/out/pipeline_gpu}
SCENE=${SCENE:-assets/scenes/demo}
PY=${PY:-python3}
LIMIT=${LIMIT:-540}
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD:${PYTHONPATH:-}
mkdir -p "$OUTDIR"
case "${1:-short}" in
  test)
    $PY -m pytest -q -m cuda tests/test_pipeline.py -s 2>&1 | tee "$OUTDIR/pytest_pipeline_cuda.log" ;;
  short)
    rm -rf "$OUTDIR/short"
    $PY train.py --config configs/full_gpu.yaml --out "$OUTDIR/short" --device cuda --quiet \
      data.path="$SCENE" stage1.iterations=2000 stage1.densify_until=1500 stage2.iterations=500 \
      eval_every=500 checkpoint_every=500
    $PY evaluate.py --run "$OUTDIR/short" --device cuda
    grep '"done"' "$OUTDIR/short/log.jsonl" ;;
  full)
    # Each call trains for at most LIMIT seconds, then evaluates once training has finished.
    timeout "$LIMIT" $PY train.py --config configs/full_gpu.yaml --out "$OUTDIR/full" --device cuda --quiet \
      --resume data.path="$SCENE"
    rc=$?
    if [ "$rc" = 124 ]; then echo "not finished: run 'full' again to resume"; exit 0; fi
    [ "$rc" = 0 ] || exit "$rc"
    $PY relight.py --run "$OUTDIR/full" --device cuda --views 4 --materials \
      $(for f in assets/envmaps/city.exr assets/envmaps/night.exr; do echo --env $f; done)
    $PY evaluate.py --run "$OUTDIR/full" --device cuda
    grep '"done"' "$OUTDIR/full/log.jsonl" ;;
  *) echo "usage: $0 test|short|full"; exit 2 ;;
esac
