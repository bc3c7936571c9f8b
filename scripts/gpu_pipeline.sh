#!/usr/bin/env bash
# On the GPU machine, after `bash scripts/gpu_check.sh tests` (or any in-place CUDA build): the
# pipeline's GPU test, a timed short run to extrapolate, then the full schedule in resumable
# chunks (so that no single command runs longer than 10 min: train.py --resume continues).
# Results go to $OUT (else ./out/pipeline_gpu): log.jsonl, metrics.{json,md}, relit images.
#   bash scripts/gpu_pipeline.sh test        pytest -m cuda tests/test_pipeline.py
#   bash scripts/gpu_pipeline.sh short       2000 + 500 iterations on the demo scene, evaluate (timing)
#   bash scripts/gpu_pipeline.sh full        full schedule (configs/full_gpu.yaml), resumable; rerun until done
#   SCENE=assets/scenes/tiny bash scripts/gpu_pipeline.sh full
#   bash scripts/gpu_pipeline.sh start       full schedule + relight + evaluate in a detached process
#                                            (setsid: it outlives this command while the machine is held),
#                                            in $RUNDIR (default /tmp/irgspp_pipeline: not under $OUT,
#                                            which may be a fresh folder for every command)
#   QUEUE="demo demo:stage1.lr_env=0.05 800" bash scripts/gpu_pipeline.sh queue
#                                            several full runs one after another, detached
#                                            ("demo": assets/scenes/demo, "800": the scene800 copy, made
#                                            first; or scene folders), GPU memory sampled by nvidia-smi
#   bash scripts/gpu_pipeline.sh wait [S]    follow that process for at most S s (default 560), then
#                                            pack log, config, metrics and relit PNGs into $OUT/full.tar
#                                            (CKPT=1: each finished queue entry's newest checkpoints too,
#                                            model-only, in $OUT/q<i>_<name>_ckpt.tar, cut into 15 MiB
#                                            parts .tar.part-aa, -ab, ... when larger: cat them back;
#                                            CKPT="q1 q3": those entries only)
#   bash scripts/gpu_pipeline.sh scene800    the goal's scene size: a 100-view 800x800 copy of the demo
#                                            scene (+ 8 test views with their relit images) rendered by
#                                            make_scene_fast.py into $SCENE800 (default /tmp/demo800;
#                                            SIZE / NTRAIN / NTEST change it); then
#                                            SCENE=/tmp/demo800 bash scripts/gpu_pipeline.sh start
#   DEVICE=cpu CONFIG=configs/demo_cpu.yaml SCENE=assets/scenes/tiny EXTRA="stage1.iterations=60 \
#     stage2.iterations=20" bash scripts/gpu_pipeline.sh start     the same chain, small, on a CPU (~25 s)
set -uo pipefail
cd "$(dirname "$0")/.."
OUTDIR=${OUT:-$PWD/out/pipeline_gpu}
SCENE=${SCENE:-assets/scenes/demo}
PY=${PY:-python3}
LIMIT=${LIMIT:-540}
# DEVICE / CONFIG / EXTRA (config overrides) let the same chain run small on a CPU to check it.
DEVICE=${DEVICE:-cuda}
CONFIG=${CONFIG:-configs/full_gpu.yaml}
EXTRA=${EXTRA:-}
RUNDIR=${RUNDIR:-/tmp/irgspp_pipeline}
export PYTHONUNBUFFERED=1
# Carried wheels (OpenEXR, plyfile, trimesh, ...), as gpu_check.sh installs them: that script's
# PYTHONPATH does not reach this one, and train.py needs OpenEXR for its env maps. WHL names
# another folder of them (e.g. one without embreex's 15 MB, to leave room for carried scenes).
WHL=${WHL:-.whl}
if ls "$WHL"/*.whl >/dev/null 2>&1 && ! ls /tmp/site/OpenEXR* >/dev/null 2>&1; then
  $PY -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site "$WHL"/*.whl
fi
[ -d /tmp/site ] && export PYTHONPATH=/tmp/site:${PYTHONPATH:-}
export PYTHONPATH=$PWD:${PYTHONPATH:-}
$PY -c "import OpenEXR" || { echo "OpenEXR is not importable: carry $WHL (bash ../shared/tools/device_wheels.sh)"; exit 2; }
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
    grep -E '"done"|"setup"|total_seconds' "$OUTDIR/short/log.jsonl" ;;
  full)
    # Each call trains for at most LIMIT seconds, then evaluates once training has finished.
    timeout "$LIMIT" $PY train.py --config "$CONFIG" --out "$OUTDIR/full" --device "$DEVICE" --quiet \
      --resume data.path="$SCENE" $EXTRA
    rc=$?
    if [ "$rc" = 124 ]; then echo "not finished: run 'full' again to resume"; exit 0; fi
    [ "$rc" = 0 ] || exit "$rc"
    $PY relight.py --run "$OUTDIR/full" --device "$DEVICE" --views 4 --materials \
      $(for f in assets/envmaps/city.exr assets/envmaps/night.exr; do echo --env $f; done)
    $PY evaluate.py --run "$OUTDIR/full" --device "$DEVICE"
    # Stage 1 alone as well (its own light and materials): what stage 2 adds or loses.
    s1=$(ls "$OUTDIR"/full/stage1_*.pt 2>/dev/null | sort | tail -n 1)
    [ -n "$s1" ] && $PY evaluate.py --run "$s1" --device "$DEVICE" --out "$OUTDIR/full/metrics_stage1.json" --no-figures
    grep -E '"done"|"setup"|total_seconds' "$OUTDIR/full/log.jsonl" ;;
  start)
    # The 'full' mode without its time limit, in a detached shell; its pid and exit status land
    # beside the run folder.
    mkdir -p "$RUNDIR/full"
    rm -f "$RUNDIR/full.rc"
    setsid bash -c 'OUT="$1" LIMIT=1000000 bash "$2" full; echo $? > "$1/full.rc"' _ "$RUNDIR" "$PWD/scripts/gpu_pipeline.sh" \
      >"$RUNDIR/full.log" 2>&1 </dev/null &
    echo $! > "$RUNDIR/full.pid"
    echo "started pid $(cat "$RUNDIR/full.pid"); log $RUNDIR/full.log" ;;
  wait)
    # Poll the pid recorded by 'start' (never a process-name search), print progress every 60 s.
    pid=$(cat "$RUNDIR/full.pid" 2>/dev/null || echo 0)
    end=$(( $(date +%s) + ${2:-560} )); last=0
    while [ ! -f "$RUNDIR/full.rc" ] && kill -0 "$pid" 2>/dev/null && [ "$(date +%s)" -lt "$end" ]; do
      sleep 5
      if [ $(( $(date +%s) - last )) -ge 60 ]; then
        last=$(date +%s)
        newest=$(ls -t "$RUNDIR"/full/log.jsonl "$RUNDIR"/q[0-9]*/full/log.jsonl 2>/dev/null | head -n 1)
        [ -n "$newest" ] && echo "$newest: $(tail -n 1 "$newest" | cut -c1-200)"
      fi
    done
    if [ -f "$RUNDIR/full.rc" ]; then echo "finished: exit $(cat "$RUNDIR/full.rc")"
    elif kill -0 "$pid" 2>/dev/null; then echo "still running"
    else echo "process gone without an exit status"; fi
    tail -n 25 "$RUNDIR/full.log"
    # One tar per run (files from a device machine: at most 8, 16 MiB each), without checkpoints,
    # EXRs, PLYs and relit material maps; the logs in full.tar.
    (cd "$RUNDIR" && tar cf "$OUTDIR/full.tar" --exclude='*.pt' --exclude='*.exr' --exclude='*.ply' \
      $(ls -d full.log full q[0-9]*.log scene800.log smi.txt after.log after 2>/dev/null)) && ls -la "$OUTDIR/full.tar"
    for d in "$RUNDIR"/q[0-9]*/; do
      [ -d "$d" ] || continue
      t=$(basename "$d")
      (cd "$RUNDIR" && tar cf "$OUTDIR/$t.tar" --exclude='*.pt' --exclude='*.exr' --exclude='*.ply' \
        --exclude='*_albedo.png' --exclude='*_normal.png' --exclude='*_roughness.png' --exclude='*_metallic.png' "$t") \
        && ls -la "$OUTDIR/$t.tar"
      # CKPT=1: the newest stage-1 and stage-2 checkpoints as well, model-only (no optimizer state:
      # scripts/strip_checkpoint.py; ~7 MB per 60k splats), for evaluate.py / relight_budget.py here.
      # A returned file holds at most 16 MiB, so a larger tar is cut into 15 MiB parts
      # ${t}_ckpt.tar.part-aa, -ab, ... (CKPT_PART_KB sets the size in KiB; join them with cat).
      # A reply returns at most 8 files in all: CKPT="q1 q3" packs only those entries.
      want=0
      case " ${CKPT:-0} " in " 1 ") want=1 ;; *" ${t%%_*} "*) want=1 ;; esac
      if [ "$want" = 1 ] && [ -f "$RUNDIR/$t.rc" -o -f "$RUNDIR/full.rc" ] && ls "$d"full/stage*_*.pt >/dev/null 2>&1; then
        rm -rf "$d/ckpt" "$OUTDIR/${t}_ckpt.tar"*
        if $PY scripts/strip_checkpoint.py "$d/full" "$d/ckpt" && (cd "$RUNDIR" && tar cf "$OUTDIR/${t}_ckpt.tar" "$t/ckpt"); then
          part=${CKPT_PART_KB:-15360}
          if [ "$(stat -c %s "$OUTDIR/${t}_ckpt.tar")" -gt $((part * 1024)) ]; then
            split -b "${part}K" "$OUTDIR/${t}_ckpt.tar" "$OUTDIR/${t}_ckpt.tar.part-" && rm "$OUTDIR/${t}_ckpt.tar"
          fi
          ls -la "$OUTDIR/${t}_ckpt.tar"*
        fi
      fi
    done ;;
  queue)
    # Several full-schedule runs one after another in one detached shell (QUEUE: scene folders, or
    # "demo" and "800" for assets/scenes/demo and the scene800 copy made first (once), each
    # optionally followed by ":key=value,key=value" config overrides for that run), each in
    # $RUNDIR/q<i>_<name>/full with its log in $RUNDIR/q<i>_<name>.log ("config=FILE" among an entry's
    # overrides runs it with that config instead of $CONFIG; values cannot contain commas, so list
    # values such as counts=[8,4,4] belong in a config file); AFTER="command" runs once the queue
    # is done, in the same process, with OUT=$RUNDIR/after (packed into full.tar by 'wait'), e.g.
    # AFTER='STEPS="stage2cost profile_s2trained" S2COST_RUN=/tmp/pf/q1_demo800/full bash scripts/gpu_ab.sh';
    # GPU memory in use (nvidia-smi,
    # every 10 s) in $RUNDIR/smi.txt. 'wait' follows it as it follows 'start'. PARALLEL=1 starts
    # all entries at once (their times are then shared-GPU times, not a single run's).
    rm -rf "$RUNDIR"; mkdir -p "$RUNDIR"
    setsid bash -c '
      rundir=$1 script=$2; shift 2
      (while true; do nvidia-smi --query-gpu=memory.used --format=csv,noheader >> "$rundir/smi.txt" 2>/dev/null; sleep 10; done) &
      smi=$!
      rc=0
      i=0
      for entry in "$@"; do
        i=$((i + 1))
        name=${entry%%:*}
        extra=""
        [ "$entry" != "$name" ] && extra=$(echo "${entry#*:}" | tr "," " ")
        # "config=FILE" among the overrides picks that run'"'"'s config (default $CONFIG).
        cfg=${CONFIG:-configs/full_gpu.yaml}
        for kv in $extra; do case $kv in config=*) cfg=${kv#config=} ;; esac; done
        extra=$(for kv in $extra; do case $kv in config=*) ;; *) printf "%s " "$kv" ;; esac; done)
        case $name in
          demo) sc=assets/scenes/demo ;;
          800) sc=${SCENE800:-/tmp/demo800}
               [ -d "$sc" ] || SCENE800=$sc bash "$script" scene800 > "$rundir/scene800.log" 2>&1 || { rc=$?; continue; } ;;
          *) sc=$name ;;
        esac
        tag=q${i}_$(basename "$sc")
        echo "$(date -u +%FT%TZ) start $sc $extra" >> "$rundir/full.log"
        if [ "${PARALLEL:-0}" = 1 ]; then
          # All entries at once on the one GPU (small scenes leave most of it idle); each run'"'"'s
          # exit status in $rundir/$tag.rc.
          ( OUT="$rundir/$tag" SCENE="$sc" CONFIG="$cfg" LIMIT=1000000 EXTRA="${EXTRA:-} $extra" bash "$script" full > "$rundir/$tag.log" 2>&1
            r=$?; echo $r > "$rundir/$tag.rc"
            echo "$(date -u +%FT%TZ) end $sc $extra (exit $r)" >> "$rundir/full.log" ) &
          pids="${pids:-} $!"
          continue
        fi
        OUT="$rundir/$tag" SCENE="$sc" CONFIG="$cfg" LIMIT=1000000 EXTRA="${EXTRA:-} $extra" bash "$script" full > "$rundir/$tag.log" 2>&1 || rc=$?
        echo "$(date -u +%FT%TZ) end $sc $extra (exit $rc)" >> "$rundir/full.log"
      done
      if [ "${PARALLEL:-0}" = 1 ]; then
        for p in ${pids:-}; do wait "$p"; done
        for f in "$rundir"/q*.rc; do [ "$(cat "$f")" = 0 ] || rc=$(cat "$f"); done
      fi
      kill $smi
      # AFTER: a command run once the queue is done, in the same detached shell (so the machine
      # stays busy between calls), with OUT=$rundir/after; e.g. benchmarks on the run just trained.
      if [ -n "${AFTER:-}" ]; then
        echo "$(date -u +%FT%TZ) after: $AFTER" >> "$rundir/full.log"
        mkdir -p "$rundir/after"
        OUT="$rundir/after" bash -c "$AFTER" > "$rundir/after.log" 2>&1
        echo "$(date -u +%FT%TZ) after: exit $?" >> "$rundir/full.log"
      fi
      echo $rc > "$rundir/full.rc"' _ "$RUNDIR" "$PWD/scripts/gpu_pipeline.sh" ${QUEUE:-demo 800} \
      >>"$RUNDIR/full.log" 2>&1 </dev/null &
    echo $! > "$RUNDIR/full.pid"
    echo "queued ${QUEUE:-demo 800} as pid $(cat "$RUNDIR/full.pid"); log $RUNDIR/full.log" ;;
  scene800)
    # In-model ground truth (irgspp's own renderer, not Mitsuba: make_scene_fast.py says so in gt.json).
    $PY scripts/make_scene_fast.py --like assets/scenes/demo --out "${SCENE800:-/tmp/demo800}" \
      --width "${SIZE:-800}" --height "${SIZE:-800}" --n-train "${NTRAIN:-100}" --n-test "${NTEST:-8}" \
      --device "$DEVICE" --quiet --force ;;
  *) echo "usage: $0 test|short|full|start|queue|wait|scene800"; exit 2 ;;
esac
