#!/usr/bin/env bash
# A/B of the rasterizer's CUDA kernels across revisions, without torch in the build: each variant
# is the raster sources of one git revision (exported by `export`, on a machine with the git
# history) compiled with ab_api.cu into a plain shared library that run_ab.py loads with ctypes.
#   bash benchmarks/raster_kernel_ab/build.sh export NAME=REV [NAME=REV ...] [NAME=REV:-DFLAG ...]
#        (writes benchmarks/raster_kernel_ab/src/NAME/; carry that folder to the GPU machine)
#   bash benchmarks/raster_kernel_ab/build.sh build      (on the GPU machine: src/* -> lib_NAME.so)
#   python benchmarks/raster_kernel_ab/run_ab.py NAME,NAME,...   (first NAME is the baseline)
set -euo pipefail
cd "$(dirname "$0")"
case "${1:-}" in
  export)
    shift
    for spec in "$@"; do
      name=${spec%%=*}; rest=${spec#*=}; rev=${rest%%:*}; flags=""; [ "$rest" != "$rev" ] && flags=${rest#*:}
      rm -rf "src/$name" && mkdir -p "src/$name"
      git -C ../.. archive "$rev" csrc/include csrc/raster | tar x -C "src/$name"
      echo "$flags" > "src/$name/FLAGS"
      echo "exported $name = $rev ${flags}"
    done ;;
  build)
    NV="nvcc -std=c++17 -O3 --expt-relaxed-constexpr -arch=sm_90 -DIRGSPP_WITH_CUDA=1 -shared -Xcompiler -fPIC -lineinfo"
    for d in src/*/; do
      name=$(basename "$d")
      $NV $(cat "$d/FLAGS") -I"$d/csrc/raster" -I"$d/csrc/include" ab_api.cu -o "lib_$name.so" &
    done
    wait
    ls -la lib_*.so ;;
  *) echo "usage: build.sh export NAME=REV[:FLAGS] ... | build" >&2; exit 2 ;;
esac
