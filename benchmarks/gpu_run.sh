#!/usr/bin/env bash
# The GPU benchmarks of benchmarks/RESULTS.md, on any CUDA machine where this package and gsplat are
# installed (gsplat compiles its CUDA code on first use: CUDA_HOME, TORCH_CUDA_ARCH_LIST). Results go to
# OUT (default gpu_out/): one log per step, the JSON rows of bench_gpu_fit.py, the reference's table.
#
#   bash benchmarks/gpu_run.sh [STEP ...]        default: gputest fit pack
#
# Steps:
#   gputest     the GPU tests: gsplat against the reference rasterizer, packs against single fits, the
#               graphed step against the eager one (GPUTEST_K: a pytest -k expression)
#   fit         the anchor clip, whole offline profile at A6: eager fp32, the graphed step (fp32), and the
#               graphed step with TF32 + bf16 MLP, one after another on this card
#   pack        PACK (16) copies of the anchor clip as one pack, TF32 + bf16 MLP, eager and graphed
#   reference   the reference DeformableGS trainer on the same clip (REF_ARCHIVE: reference_trainer.tar.xz)
#
# CLIP: the anchor clip folder (frames + COLMAP model; default ../shared/benchmarks/synth_orbit49); its
# cameras are converted once to CLIP_gt.npz beside OUT, so later steps need no pycolmap.
set -uo pipefail
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1
OUT=${OUT:-gpu_out}
CLIP=${CLIP:-../shared/benchmarks/synth_orbit49}
PACK=${PACK:-16}
mkdir -p "$OUT"
log() { echo "[$(date +%T) +${SECONDS}s] $*"; }
GT=${GT:-$OUT/$(basename "$CLIP")_gt.npz}  # the clip's cameras as a GroundTruth npz (written here when absent)
fitrun() {  # LABEL ARGS...: one bench_gpu_fit.py run into $OUT/gpu_fit.json
  local label=$1; shift
  [ -f "$GT" ] || python3 benchmarks/bench_gpu_fit.py --clip "$CLIP" --json /dev/null --write-gt "$GT" || return 1
  log "fit $label"
  python3 benchmarks/bench_gpu_fit.py --clip "$CLIP" --gt "$GT" --rasterizer gsplat --json "$OUT/gpu_fit.json" \
    --label "$label" "$@"
}

gputest() { python3 -m pytest -o addopts= -q -m gpu tests/geot2v/splat/test_gpu.py -p no:cacheprovider ${GPUTEST_K:+-k "$GPUTEST_K"}; }
fit() {
  fitrun gsplat-fp32
  fitrun gsplat-fp32-graphed --set train.cuda_graphs=True
  fitrun gsplat-tf32-bf16-graphed --tf32 --set train.bf16=True --set train.cuda_graphs=True
}
pack() {
  fitrun "pack$PACK-tf32-bf16" --pack "$PACK" --tf32 --set train.bf16=True
  fitrun "pack$PACK-tf32-bf16-graphed" --pack "$PACK" --tf32 --set train.bf16=True --set train.cuda_graphs=True
}
reference() {
  local work=/tmp/geot2v_reference
  rm -rf "$work" && mkdir -p "$work" && tar xJf "${REF_ARCHIVE:?path to reference_trainer.tar.xz}" -C "$work" || return 1
  REF_DATA=$(cd "$CLIP" && pwd) BUDGET=${REF_BUDGET:-300} OUT="$OUT/reference" bash "$work/reference_trainer/run.sh"
}

nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/card.txt"
for step in "${@:-gputest fit pack}"; do
  for s in $step; do
    log "step $s"
    "$s" > "$OUT/$s.log" 2>&1
    log "step $s: exit $? (log $OUT/$s.log)"
    tail -5 "$OUT/$s.log"
  done
done
