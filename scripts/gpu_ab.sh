#!/usr/bin/env bash
# On the GPU machine, one command of at most ~9 minutes: build, the CUDA tests of the kernel
# variants that have only run on CPU so far, then their A/B benchmarks against the defaults in the
# same process where possible, then the per-iteration training profile at a realistic splat count.
# Every step has its own time limit and appends to $OUT/ab.log at once, and $OUT/results.tar is
# rewritten after each step, so a step that runs out of time loses only itself. Few files come
# back from the machine: everything is in ab.log and results.tar.
#   bash scripts/gpu_ab.sh                 all steps
#   STEPS="tests mesh gstrace" bash scripts/gpu_ab.sh      (BUDGET=570 s by default for all steps)
# RELIGHT_ARGS="--ab": the relight step times only the kernel variants' A/B rows.
# Steps, in the order they run (the most needed first, so a short budget still gets them): build,
# tests (mesh tracer / relight / 2DGRT / env lookup / fused finish / tile binning / SSIM CUDA tests),
# ssim (bench_ssim: SSIM's window as one 2-D convolution vs the separable pair),
# profile (profile_train, 150k splats on the demo scene's GT surface, exact tile binning),
# profile_capbin (the same with the sync-free capacity binning), profile800 / profile800_capbin (the
# goal's image size: an 8-view 800x800 copy of the demo scene rendered by make_scene_fast.py, then
# profile_train with 300k splats on its GT surface, both binnings; hostbound: the same at 200², and
# profile800_graph: stage 1 with its loss head as CUDA graphs, both needing profile800's scene), relight (bench_relight: default
# SAH tree + lbvh / bvh4 / bvh8q and minblocks8 rows), mesh (bench_mesh at 1M triangles: width
# 2 / 4 / 8q rows and the persistent schedule's *-persist rows), gstrace (bench_gstrace: local vs registers k-buffer rows), profile_noskip (stage
# 2 tracing every direction); gsplat (benchmarks/gsplat_semantics.py --cuda, the rasterizer's
# outputs against gsplat), stage2cost (a quarter stage 1 on the demo scene, then
# benchmarks/stage2_trace_cost.py on it: stage 2's tracing on trained vs GT-surface splats, k and
# stopping-threshold variants), profile_s2trained (profile_train's stage 2 on that checkpoint, SAH and
# split-reference trees, then grid vs persistent tracing launches), profile_s1trained (stage 1 on it,
# eager vs its loss head as CUDA graphs, then graphs with sync-free tile lists: trained splats are
# larger than GT-surface ones, so the rasterizer's share, and whether the host still shows, differ), ncu_mesh /
# mesh_times / mesh_times_primary (Nsight Compute and timings of the mesh trace kernels per schedule, incoherent / camera rays) and pipeline (the full-schedule training run, started and followed
# for what is left of the budget) only when STEPS names them.
set -uo pipefail
cd "$(dirname "$0")/.."
source_hash() {  # sha1 over csrc/, irgspp/ (py), benchmarks/, scripts/ and setup.py, by path
  find csrc irgspp benchmarks scripts setup.py -type f \( -name '*.py' -o -name '*.h' -o -name '*.cpp' -o -name '*.cu' \
    -o -name '*.sh' \) -not -path '*/__pycache__/*' | LC_ALL=C sort | xargs sha1sum | sha1sum | cut -c1-12
}
if [ "${1:-}" = "--source-hash" ]; then source_hash; exit 0; fi
OUTDIR=${OUT:-$PWD/out/ab}
mkdir -p "$OUTDIR" "$OUTDIR/results"
LOG="$OUTDIR/ab.log"
STEPS=${STEPS:-build tests ssim profile profile_capbin profile800 profile800_capbin relight mesh gstrace profile_noskip}
PY=${PY:-python3}
export PYTHONUNBUFFERED=1 MAX_JOBS=${MAX_JOBS:-16} TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0}
WHL=${WHL:-.whl}  # the carried wheels' folder (scripts/gpu_pipeline.sh says why another)
if ls "$WHL"/*.whl >/dev/null 2>&1 && ! ls /tmp/site/OpenEXR* >/dev/null 2>&1; then
  $PY -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site "$WHL"/*.whl
fi
[ -d /tmp/site ] && export PYTHONPATH=/tmp/site:${PYTHONPATH:-}
export PYTHONPATH=$PWD:${PYTHONPATH:-}
t_start=$(date +%s)

BUDGET=${BUDGET:-570}  # seconds for the whole script: a step gets at most what is left of it

step() {  # step NAME LIMIT_S COMMAND...: run COMMAND under a limit, log it, repack the results
  local name=$1 lim=$2
  shift 2
  echo " $STEPS " | grep -q " $name " || return 0
  local left=$(( BUDGET - ($(date +%s) - t_start) ))
  if [ "$left" -lt 20 ]; then echo "== $name: skipped (${left} s of the budget left)" | tee -a "$LOG"; return 0; fi
  [ "$lim" -gt "$left" ] && lim=$left
  echo "== $name (limit ${lim} s, $(( $(date +%s) - t_start )) s in, $(date -u +%FT%TZ))" | tee -a "$LOG"
  timeout "$lim" "$@" 2>&1 | tee -a "$LOG" | tail -n 40
  echo "== $name: exit ${PIPESTATUS[0]}" | tee -a "$LOG"
  tar cf "$OUTDIR/results.tar" -C "$OUTDIR" results
}

nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee -a "$LOG"
# The machine's copy of .git may lag the files sent with it, so also a hash of the sources themselves
# (bash scripts/gpu_ab.sh --source-hash prints the same here, for a checkout to compare).
git log -1 --format='commit %h %s (the .git copy; the sources may be newer)' 2>/dev/null | tee -a "$LOG"
echo "sources $(source_hash)" | tee -a "$LOG"
step build 240 env OUT="$OUTDIR/build" TESTS=none bash scripts/gpu_check.sh tests
if echo " $STEPS " | grep -q " build_ref "; then
  rm -f /tmp/ref_rc
  ( rm -rf /tmp/ref && mkdir -p /tmp/ref && tar xf "${REF_TAR:-.ref_src.tar}" -C /tmp/ref && cd /tmp/ref \
    && $PY setup.py build_ext --inplace -j "$MAX_JOBS" > "$OUTDIR/build_ref.log" 2>&1; echo $? > /tmp/ref_rc ) &
fi
# CUDA_TESTS narrows the tests step to some of its files (e.g. CUDA_TESTS=tests/test_ssim_fused.py).
CUDA_TESTS=${CUDA_TESTS:-tests/test_mesh_tracer.py tests/test_relight_cuda.py tests/test_gstrace.py tests/test_stage1_loss_head.py \
  tests/test_envlookup_native.py tests/test_relight_finish.py tests/test_raster_bin.py tests/test_raster_bin_capacity.py \
  tests/test_train_utils.py tests/test_ssim_fused.py}
# shellcheck disable=SC2086
step tests 150 $PY -m pytest -q -m cuda $CUDA_TESTS
# The fused SSIM op (the float32 default) vs the torch convolutions, the window as one 2-D
# convolution or the separable pair (irgspp.train.losses.SSIM_BACKEND / SSIM_FILTER).
step ssim 60 $PY benchmarks/bench_ssim.py --out "$OUTDIR/results/bench_ssim.json"
step profile 150 $PY scripts/profile_train.py --device cuda --config configs/full_gpu.yaml --scene assets/scenes/demo \
  --splats-from-gt 150000 --stage1-iters 0 --iters 10 --out "$OUTDIR/results/profile_150k"
# Both stages again with the sync-free capacity binning (opt-in; the profile step above uses the
# exact binning, one host sync per iteration): its A/B. If it wins, make it the default.
step profile_capbin 150 $PY scripts/profile_train.py --device cuda --config configs/full_gpu.yaml --scene assets/scenes/demo \
  --splats-from-gt 150000 --stage1-iters 0 --iters 10 --out "$OUTDIR/results/profile_150k_capbin" \
  stage1.sync_free_binning=true stage2.sync_free_binning=true
step profile800 200 bash -c "$PY scripts/make_scene_fast.py --like assets/scenes/demo --out /tmp/s800 --width 800 \
  --height 800 --n-train 8 --n-test 1 --device cuda --supersample 1 --spp 16 --quiet --force && $PY scripts/profile_train.py \
  --device cuda --config configs/full_gpu.yaml --scene /tmp/s800 --splats-from-gt 300000 --iters 10 \
  --out $OUTDIR/results/profile_800_300k"
# The same profile with SSIM_AB (default fused) as the SSIM backend: the fused op's A/B in a
# training iteration (the CUDA default is the torch convolutions until the op has been measured).
step profile800_ssim 120 env IRGSPP_SSIM_BACKEND="${SSIM_AB:-fused}" $PY scripts/profile_train.py --device cuda \
  --config configs/full_gpu.yaml --scene /tmp/s800 --splats-from-gt 300000 --iters 10 \
  --out "$OUTDIR/results/profile_800_300k_ssim_${SSIM_AB:-fused}"
# Is a training iteration bound by the host (Python + kernel launches) or by the GPU? The same
# 300k splats profiled at 800² and at 200² (data.resolution=4): equal wall times mean the host.
step hostbound 120 $PY scripts/profile_train.py --device cuda --config configs/full_gpu.yaml --scene /tmp/s800 \
  --splats-from-gt 300000 --iters 10 --out "$OUTDIR/results/profile_200_300k" data.resolution=4
# The 800² profile with stage 1's loss head captured as CUDA graphs (stage1.graph_loss): its A/B.
step profile800_graph 120 $PY scripts/profile_train.py --device cuda --config configs/full_gpu.yaml --scene /tmp/s800 \
  --splats-from-gt 300000 --iters 10 --stages 1 --out "$OUTDIR/results/profile_800_300k_graph" stage1.graph_loss=true
step profile800_capbin 120 $PY scripts/profile_train.py --device cuda --config configs/full_gpu.yaml --scene /tmp/s800 \
  --splats-from-gt 300000 --iters 10 --out "$OUTDIR/results/profile_800_300k_capbin" \
  stage1.sync_free_binning=true stage2.sync_free_binning=true
# Stage 2's tracing on a trained model vs splats on the GT surface (the 800² run traced ~3.4x slower
# per iteration than the GT-splat profile): a quarter stage-1 run on the demo scene, then
# benchmarks/stage2_trace_cost.py on its checkpoint (hits, traversal rounds, warp maxima, trace ms
# for k / T_min / opacity-floor variants, whole stage-2 steps for k 16/32/64 x T_min 1e-4/1e-2).
# S2COST_RUN=<run folder> measures that run's stage-1 checkpoint instead of training the quarter one.
# S2COST_ARGS replaces the measurement's options (default: every variant, GT splats, node walks, steps).
S2COST_ARGS=${S2COST_ARGS:---iters 5 --repeat 10 --gt-splats --walk-rays 200 --step-iters 20}
if [ -n "${S2COST_RUN:-}" ]; then
  step stage2cost 420 $PY benchmarks/stage2_trace_cost.py --run "$S2COST_RUN" --device cuda $S2COST_ARGS \
    --out "$OUTDIR/results/stage2_trace_cost_cuda.json"
else
  step stage2cost 420 bash -c "$PY train.py --config configs/full_gpu.yaml --out /tmp/s2cost --device cuda --quiet --stage 1 \
    data.path=assets/scenes/demo stage1.iterations=7500 stage1.pbr_from=750 stage1.normal_from=1750 \
    stage1.densify_until=3750 stage1.opacity_reset_every=750 stage1.sh_increase_every=250 eval_every=2500 && \
    $PY benchmarks/stage2_trace_cost.py --run /tmp/s2cost --device cuda $S2COST_ARGS \
    --out $OUTDIR/results/stage2_trace_cost_cuda.json"
fi
# Stage 2's operator profile on the splats just measured (trained, not a GT shell): the SAH tree,
# the split-reference one (the default) and the default with the persistent tracing launch.
S2RUN=${S2COST_RUN:-/tmp/s2cost}
# The split row with exact tile lists, the last with the sync-free capacity binning (no host wait
# per render; the host can then run ahead of the GPU across iterations; configs/full_gpu.yaml's
# choice since the H100 A/B of 2026-12-24): scripts/ab_pick.py compares those two.
step profile_s2trained 150 bash -c "$PY scripts/profile_train.py --device cuda --config configs/full_gpu.yaml \
  --checkpoint $S2RUN --stage1-iters 0 --stages 2 --iters 10 --out $OUTDIR/results/profile_s2trained stage2.trace_build=sah && \
  $PY scripts/profile_train.py --device cuda --config configs/full_gpu.yaml --checkpoint $S2RUN --stage1-iters 0 \
  --stages 2 --iters 10 --out $OUTDIR/results/profile_s2trained_split stage2.trace_build=sah_split \
  stage2.sync_free_binning=false && \
  $PY scripts/profile_train.py --device cuda --config configs/full_gpu.yaml --checkpoint $S2RUN --stage1-iters 0 \
  --stages 2 --iters 10 --out $OUTDIR/results/profile_s2trained_persist stage2.trace_schedule=persistent && \
  $PY scripts/profile_train.py --device cuda --config configs/full_gpu.yaml --checkpoint $S2RUN --stage1-iters 0 \
  --stages 2 --iters 10 --out $OUTDIR/results/profile_s2trained_capbin stage2.sync_free_binning=true"
step profile_s1trained 150 bash -c "$PY scripts/profile_train.py --device cuda --config configs/full_gpu.yaml \
  --checkpoint $S2RUN --stage1-iters 0 --stages 1 --iters 10 --out $OUTDIR/results/profile_s1trained \
  stage1.graph_loss=false && $PY scripts/profile_train.py --device cuda --config configs/full_gpu.yaml \
  --checkpoint $S2RUN --stage1-iters 0 --stages 1 --iters 10 --out $OUTDIR/results/profile_s1trained_graph \
  stage1.graph_loss=true stage1.sync_free_binning=false && $PY scripts/profile_train.py --device cuda \
  --config configs/full_gpu.yaml --checkpoint $S2RUN --stage1-iters 0 --stages 1 --iters 10 \
  --out $OUTDIR/results/profile_s1trained_capbin stage1.graph_loss=true stage1.sync_free_binning=true"
step relight 150 $PY benchmarks/bench_relight.py ${RELIGHT_ARGS:-} --out "$OUTDIR/results/bench_relight.json"
step mesh 150 $PY benchmarks/bench_mesh.py --sizes 1000000 --out "$OUTDIR/results/bench_mesh_1m.json"
# Nsight Compute on the mesh trace kernels alone (grid and persistent, widths 2 and 4; 1M triangles,
# 4M incoherent rays), and their median times outside the profiler; only when STEPS names ncu_mesh.
NCU=${NCU:-$(command -v ncu || echo /usr/local/cuda/bin/ncu)}
step ncu_mesh 240 "$NCU" -k regex:trace_ --section SpeedOfLight --section WarpStateStats --section SchedulerStats \
  --section Occupancy --section InstructionStats $PY benchmarks/profile_mesh_kernel.py --variants sah-2,sah-2-pb,sah-4,sah-4-pb
step mesh_times 90 $PY benchmarks/profile_mesh_kernel.py --variants sah-2,sah-2-pb,sah-4,sah-4-pb,lbvh-2,lbvh-2-pb --repeat 20 --any
step mesh_times_primary 60 $PY benchmarks/profile_mesh_kernel.py --variants sah-2,sah-2-pb,sah-4,sah-4-pb --repeat 20 --any --primary
# Where a 16-spp relighting frame's time goes (G-buffer low-pass modes with kernel profiles, shading
# with and without the mesh, the kernel's own sample rays traced alone per schedule and order),
# whether sorting bench_mesh's shuffled incoherent rays pays (benchmarks/mesh_ray_order.py), and
# Nsight Compute on the relighting kernel (only when STEPS names them).
step relight_breakdown 150 $PY benchmarks/relight_breakdown.py --out "$OUTDIR/results/relight_breakdown.json"
step ray_order 150 $PY benchmarks/mesh_ray_order.py --out "$OUTDIR/results/mesh_ray_order.json"
# The shading rows alone on this build and, with build_ref, on the reference build (same call).
step relight_ab 150 bash -c "$PY benchmarks/relight_breakdown.py --shade-ab --label new \
  --out '$OUTDIR/results/relight_ab_new.json' && if [ -f /tmp/ref/setup.py ]; then while [ ! -f /tmp/ref_rc ]; do sleep 2; done; PYTHONPATH=/tmp/ref:\$PYTHONPATH \
  $PY benchmarks/relight_breakdown.py --shade-ab --no-variants --label ref --out '$OUTDIR/results/relight_ab_ref.json'; fi"
step ncu_relight 180 "$NCU" -k regex:relight_kernel --launch-skip 1 --launch-count 1 --section SpeedOfLight \
  --section WarpStateStats --section SchedulerStats --section Occupancy --section InstructionStats \
  --section LaunchStats --section MemoryWorkloadAnalysis $PY benchmarks/relight_breakdown.py --shade-only
step gstrace 120 $PY benchmarks/bench_gstrace.py --out "$OUTDIR/results/bench_gstrace.json"
# The 2DGRT launch schedules (benchmarks/gstrace_schedules.py) on this build and, when REF_TAR names
# a carried tarball of an older commit's sources (git archive C csrc irgspp setup.py > .ref_src.tar),
# on that build too, in the same call: build_ref (only when STEPS names it) builds it in /tmp/ref,
# started in the background right after the build step so that it overlaps the tests; gs_sched
# times both.
step build_ref 300 bash -c "while [ ! -f /tmp/ref_rc ]; do sleep 2; done; tail -n 3 '$OUTDIR/build_ref.log'; exit \$(cat /tmp/ref_rc)"
step gs_sched 240 bash -c "$PY benchmarks/gstrace_schedules.py --label new --out '$OUTDIR/results/gstrace_schedules_new.json' \
  && if [ -f /tmp/ref/setup.py ]; then PYTHONPATH=/tmp/ref:\$PYTHONPATH $PY benchmarks/gstrace_schedules.py --label ref \
  --out '$OUTDIR/results/gstrace_schedules_ref.json'; fi"
# Stage 2 again with every MIS direction traced (the default skips those below the horizon).
step profile_noskip 90 $PY scripts/profile_train.py --device cuda --config configs/full_gpu.yaml --scene assets/scenes/demo \
  --splats-from-gt 150000 --stage1-iters 0 --stages 2 --iters 10 --out "$OUTDIR/results/profile_150k_noskip" \
  stage2.skip_below_horizon=false
# The rasterizer against the real gsplat (JIT-compiles it first, ~70-120 s): our render binned on
# gsplat's own depth keys and the float64 cut / stop / grazing diagnostics of every pixel > 1e-4.
# Not in the default steps (#4 settled at 52d4eb6); STEPS="... gsplat" runs it.
step gsplat 330 $PY benchmarks/gsplat_semantics.py --cuda --sizes 1000000 100000 300000 \
  --out "$OUTDIR/results/gsplat_check.json"
# The full-schedule pipeline (scripts/gpu_pipeline.sh start: train.py on the demo scene, relight,
# evaluate) in a detached process, followed here for the rest of the budget; follow it further
# with `bash scripts/gpu_pipeline.sh wait S` in the next call (the machine is released after 30 s
# idle). Last and not in the default steps: nothing else may run beside it while it is timed.
step pipeline 9999 bash -c "bash scripts/gpu_pipeline.sh start && OUT='$OUTDIR' bash scripts/gpu_pipeline.sh wait \
  \$(( $BUDGET - \$(date +%s) + $t_start - 15 ))"
echo "done in $(( $(date +%s) - t_start )) s" | tee -a "$LOG"
