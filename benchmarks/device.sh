#!/usr/bin/env bash
# Steps of a device-machine call, run from the repository root there (stage the carried folders here
# first with benchmarks/prepare_device.sh). Every step logs with elapsed seconds and writes what it
# measured under $OUT as soon as it has it, so a call stopped at its limit still returns its results.
#
#   bash benchmarks/device.sh STEP [STEP ...]      # e.g. setup gsplat gputest fit fit_variants
#
# Steps (settings through the environment; carry the folders each needs):
#   setup          install WHEELS (default .whl; .whl_gpu holds gsplat alone) into /tmp/site, load .gsbuild's
#                  prebuilt gsplat extension when carried
#   gsplat         build (or load) gsplat's CUDA extension; a fresh build comes back as gsplat_cuda.so.xz
#   gputest        tests/test_gpu.py (GPUTEST_K: a -k expression; GPUTEST_FATAL=0: later steps run anyway)
#   fit            the anchor clip .bench_data/synth_orbit49, whole offline profile at A6 (FIT_LABEL, FIT_ARGS)
#   fit_variants   the same once per FIT_VARIANTS="name=bench_gpu_fit args;..." (labels gsplat-fp32-NAME-FIT_SUFFIX)
#   fit_pack_variants  PACK copies of the anchor clip as one pack, once per PACK_VARIANTS="name=args;..."
#   fit_pack_inflight  IN_FLIGHT packs of PACK copies at once, one process each
#   host_rows / components  bench_gpu_components.py rows (host cost per operation / one iteration's parts)
#   clip / panel / validate  a real clip, the shared generated panel, the ControlBench gpu-check (resumed
#                  in carried run folders; see each function)
#   cameras[_bg], wait_bg    COLMAP over the procedural scenes on the device's CPUs (in the background)
#
# Keep a call <= ~300 s where possible (machines are taken back mid-call) and chain calls while the machine
# is warm (30 s idle release). $OUT brings back at most 8 files: the variant steps print to stdout. The
# calls each session ran, with their results, are in benchmarks/RESULTS.md ("Device calls"); the next
# planned call is at the end of the last session's section there.
#
# After a call with `panel`: `cat <files_at>/panel_run.tgz* | tar xz` in the repository root merges the clips
# that call finished into .panel_gen (stage caches stay local), so the next call resumes with the rest. Do it
# before the next call: a carried folder replaces the device's copy, and one not carried is removed there.
# A run folder outgrows the 64 MiB carry as clips finish: `bash benchmarks/carry.sh hold RUN` before a call
# (finished clips keep only profile.json), merge, then `bash benchmarks/carry.sh restore RUN`.
#
# gsplat compiles its CUDA code on first use (minutes). `gsplat` saves the built extension as
# $OUT/gsplat_cuda.so.xz; copied into .gsbuild/ and carried, a later call loads it without compiling.
set -uo pipefail
export PYTHONUNBUFFERED=1 CUDA_HOME=/usr/local/cuda TORCH_CUDA_ARCH_LIST=9.0 MAX_JOBS=16 TORCH_EXTENSIONS_DIR=/tmp/tx
OUT=${OUT:-/tmp/device_out}
mkdir -p "$OUT"
DEADLINE=${DEADLINE:-580}  # seconds after the start by which every step has returned (the call's limit is 600)
log() { echo "[$(date +%T) +${SECONDS}s] $*"; }
# what a returned clip folder leaves behind: the stage cache, scratch, the PLY and the COLMAP model
# (the CPU pre-pass keeps the last two here)
KEEP_BACK=(--exclude=stages --exclude=work --exclude=gaussians.ply --exclude=colmap)
left() { echo $(( DEADLINE - SECONDS - ${1:-0} )); }  # seconds left, keeping $1 in reserve

setup() {
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site "${WHEELS:-.whl}"/*.whl || exit 1
  if [ -f .gsbuild/gsplat_cuda.so.xz ]; then
    mkdir -p /tmp/gsbuild && xz -dc .gsbuild/gsplat_cuda.so.xz > /tmp/gsbuild/gsplat_cuda.so
    # gsplat imports a prebuilt `gsplat.csrc` before it tries to compile: point it at the carried build
    cat > /tmp/site/gsplat/csrc.py <<'PY'
import importlib.machinery
import importlib.util

import torch  # noqa: F401  (the extension links against libtorch)

_path = "/tmp/gsbuild/gsplat_cuda.so"
_loader = importlib.machinery.ExtensionFileLoader("gsplat_cuda", _path)
_module = importlib.util.module_from_spec(importlib.util.spec_from_file_location("gsplat_cuda", _path, loader=_loader))
_loader.exec_module(_module)
globals().update({k: v for k, v in vars(_module).items() if not k.startswith("__")})
PY
  fi
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
  python3 -c 'import torch, sys; print("python", sys.version.split()[0], "torch", torch.__version__, torch.cuda.get_device_name(0))'
}
export PYTHONPATH=/tmp/site:$PWD

gsplat() {
  local t=$SECONDS
  timeout "$(left 60)" python3 -c 'from gsplat.cuda._backend import _C; assert _C is not None, "gsplat has no CUDA extension"; print("gsplat extension:", _C)' || { log "gsplat build failed"; return 1; }
  log "gsplat ready in $((SECONDS - t)) s"
  local so
  so=$(find "$TORCH_EXTENSIONS_DIR" -name gsplat_cuda.so 2>/dev/null | head -1)
  [ -n "$so" ] && xz -T16 -6 -c "$so" > "$OUT/gsplat_cuda.so.xz" && ls -la "$so" "$OUT/gsplat_cuda.so.xz"
}

gputest() {  # the fast path held to the reference; the steps after it run only if it passes
  # GPUTEST_K="folded or ssim": only the tests that -k expression selects
  timeout "$(left 30)" python3 -m pytest -q -m gpu tests/test_gpu.py -p no:cacheprovider ${GPUTEST_K:+-k "$GPUTEST_K"} 2>&1 \
    | tee "$OUT/gputest.log" \
    || { log "GPU tests failed"; [ "${GPUTEST_FATAL:-1}" = 1 ] && { log "stopping"; exit 1; }; }
}

gputest_bg() {  # the same tests beside the next steps (their results are judged from gputest.log afterwards)
  ( timeout "$(left 30)" python3 -m pytest -q -m gpu tests/test_gpu.py -p no:cacheprovider > "$OUT/gputest.log" 2>&1
    log "GPU tests exit $?"; tail -3 "$OUT/gputest.log" ) &
}

clip() {  # one real clip's whole offline profile at full settings, resumed in a carried pre-pass folder
  # CLIP=video CLIP_OUT=folder holding the CPU pre-pass (`geot2v profile ... --until cameras`)
  timeout "$(left 10)" python3 -m geot2v.cli profile "$CLIP" --preset offline --out "$CLIP_OUT"
  log "clip exit $?"
  mkdir -p "$OUT/clip" && cp "$CLIP_OUT"/profile.json "$CLIP_OUT"/contact_sheet.png "$OUT/clip/" 2>/dev/null
  python3 benchmarks/profile_summary.py "$CLIP_OUT/profile.json" --json "$OUT/clip/summary.json" || true
  # the clip's folder as a panel keeps it (previews.npz for the report's galleries): `tar xzf clip.tgz` here
  tar "${KEEP_BACK[@]}" -czf "$OUT/clip/clip.tgz" "$CLIP_OUT"
}

fit() {  # the anchor comparison: full A6 settings on synth_orbit49 with its own cameras
  local gt=""
  [ -f .bench_data/synth_orbit49_gt.npz ] && gt="--gt .bench_data/synth_orbit49_gt.npz"  # no pycolmap needed then
  timeout "$(left 15)" python3 benchmarks/bench_gpu_fit.py --clip .bench_data/synth_orbit49 $gt --rasterizer gsplat \
    --json "$OUT/fit.json" --label "${FIT_LABEL:-gsplat-fp32}" ${FIT_ARGS:-}
  cp "/tmp/bench_fit/${FIT_LABEL:-gsplat-fp32}/profile.json" "$OUT/fit_profile.json" 2>/dev/null
}

host_rows() {  # bench_gpu_components --host-rows after setup (its render rows need gsplat): HOST_ROWS_ARGS
  timeout "$(left 15)" python3 benchmarks/bench_gpu_components.py --host-rows --json "$OUT/gpu_components.json" \
    ${HOST_ROWS_ARGS:---packs 16 --reps 10} 2>&1 | tail -20 | cut -c1-300
}

components() {  # where one iteration's time goes (synthetic Gaussians, CUDA events)
  timeout "$(left 15)" python3 benchmarks/bench_gpu_components.py --json "$OUT/gpu_components.json" --trace "$OUT/gpu_trace" \
    --packs "${PACKS:-1,4,8,16}" ${COMP_ARGS:-}  # COMP_ARGS=--sizes= leaves out the single-clip rows
}

fit_variant() {  # the anchor fit again with FIT_VARIANT_ARGS (e.g. --tf32), same call, same card
  local gt=""
  [ -f .bench_data/synth_orbit49_gt.npz ] && gt="--gt .bench_data/synth_orbit49_gt.npz"
  timeout "$(left 15)" python3 benchmarks/bench_gpu_fit.py --clip .bench_data/synth_orbit49 $gt --rasterizer gsplat \
    --json "$OUT/fit.json" --label "${FIT_VARIANT_LABEL:-variant}" ${FIT_VARIANT_ARGS:-}
}

fit_variants() {  # the anchor fit once per variant, one after another in this call, beside `fit` (same card):
  # FIT_VARIANTS="graphs=--set train.cuda_graphs=True;step=--set train.cuda_graphs=True --set train.fixed_isect=True"
  # (NAME=bench_gpu_fit arguments; label gsplat-fp32-NAME-FIT_SUFFIX)
  local v name vs
  IFS=';' read -ra vs <<< "${FIT_VARIANTS:?NAME=ARGS;NAME=ARGS}"
  for v in "${vs[@]}"; do
    name=${v%%=*}
    FIT_VARIANT_LABEL="gsplat-fp32-$name${FIT_SUFFIX:-}" FIT_VARIANT_ARGS="${v#*=}" fit_variant 2>&1 | tail -25
    log "fit $name exit ${PIPESTATUS[0]}"  # to this step's output: $OUT brings back 8 files
  done
}

fit_pack() {  # PACK copies of the anchor clip profiled as one pack (clips per GPU-hour), same card as `fit`
  local gt=""
  [ -f .bench_data/synth_orbit49_gt.npz ] && gt="--gt .bench_data/synth_orbit49_gt.npz"
  timeout "$(left 15)" python3 benchmarks/bench_gpu_fit.py --clip .bench_data/synth_orbit49 $gt --rasterizer gsplat \
    --json "$OUT/fit.json" --label "pack${PACK:-8}${PACK_LABEL:-}" --pack "${PACK:-8}" ${PACK_ARGS:-}
}

fit_pack_inflight() {  # IN_FLIGHT packs of PACK copies at once, one process each (as panel run --workers N)
  PACK_LABEL="-x${IN_FLIGHT:-2}${PACK_SUFFIX:-}" PACK_ARGS="${PACK_ARGS:-} --in-flight ${IN_FLIGHT:-2}" fit_pack \
    > "$OUT/pack${PACK:-8}_inflight.log" 2>&1
  log "packs in flight exit $?"; tail -4 "$OUT/pack${PACK:-8}_inflight.log"
}

fit_pack_variants() {  # the same pack of PACK copies once per variant, one after another in this call:
  # PACK_VARIANTS="tf32=--tf32;bf16=--set train.bf16=True" (NAME=bench_gpu_fit arguments; label packPACK-NAME-s8)
  local v name vs
  IFS=';' read -ra vs <<< "${PACK_VARIANTS:?NAME=ARGS;NAME=ARGS}"
  for v in "${vs[@]}"; do
    name=${v%%=*}
    PACK_LABEL="-$name${PACK_SUFFIX:--s8}" PACK_ARGS="${v#*=}" fit_pack > "$OUT/pack${PACK:-8}_$name.log" 2>&1
    log "pack ${PACK:-8} $name exit $?"; tail -3 "$OUT/pack${PACK:-8}_$name.log"
  done
}

cameras() {  # CPU: COLMAP on every procedural scene x path x speed; bounded so the call returns in time
  OMP_NUM_THREADS=1 timeout "$(left 10)" python3 benchmarks/bench_cameras.py --procedural --workers "${CAM_WORKERS:-14}" \
    --json "$OUT/cameras_procedural.json" > "$OUT/cameras_procedural.log" 2>&1
  log "cameras exit $?"; tail -5 "$OUT/cameras_procedural.log"
}

cameras_bg() { cameras & }  # the same, in the background (CPU) while the GPU steps run
wait_bg() { wait; }

return_new() {  # RUN NAME: the clips this call finished in RUN (+ its tables and logs) as $OUT/NAME.tgz
  # a file back from $OUT is at most 16 MiB, and a whole run folder outgrew that at 13 clips (session 6
  # lost a pack of five so); `cat NAME.tgz* | tar xz` in the repository root merges it
  local run=$1 name=$2
  find "$run/clips" -name profile.json -newer "$run/manifest_stamp" -printf '%h\n' > "/tmp/$name.txt"
  tar "${KEEP_BACK[@]}" -czf "$OUT/$name.tgz" \
    -T "/tmp/$name.txt" "$run"/logs "$run"/*.parquet "$run"/*.json "$run"/*.md 2>/dev/null
  if [ "$(stat -c %s "$OUT/$name.tgz")" -gt $((15 * 2**20)) ]; then
    split -b 15m -d "$OUT/$name.tgz" "$OUT/$name.tgz." && rm "$OUT/$name.tgz"
  fi
  log "$name returns $(wc -l < "/tmp/$name.txt") finished clip(s)"; ls -la "$OUT/$name".tgz*
}

panel() {  # the shared generated clips at full offline settings, resumed in the carried run folder
  # .panel_gen holds a CPU pre-pass (`panel run --until cameras`): its camera stage caches hit here
  local run=${PANEL_RUN:-.panel_gen}
  mkdir -p "$run" && touch "$run/manifest_stamp"  # what finishes after this comes back
  python3 -m geot2v.cli panel manifest .gen_data/generated --prompts .gen_data/MANIFEST.tsv --out "$run/manifest_device.csv" \
    && timeout "$(left 25)" python3 -m geot2v.cli panel run "$run/manifest_device.csv" --preset offline --out "$run" \
      --workers "${PANEL_WORKERS:-1}" --pack "${PANEL_PACK:-1}" ${PANEL_LIMIT:+--limit "$PANEL_LIMIT"} \
      ${PANEL_SET:+--set "$PANEL_SET"}
  # PANEL_PACK clips per process fit as one pack; PANEL_LIMIT: only the manifest's first rows (those not
  # done yet run), so a call starts no pack it cannot finish before its limit; PANEL_SET: one preset
  # setting (e.g. train.tf32=true: a preset of its own, so the fp32 clips of the run are redone)
  log "panel exit $?"
  python3 -m geot2v.cli panel collect "$run" || true
  grep -h "fit [0-9]*/" "$run"/logs/worker-*.log 2>/dev/null | tail -20
  python3 benchmarks/panel_throughput.py "$run" --json "$OUT/gpu_panel.json" || true
  return_new "$run" panel_run
}

validate() {  # ControlBench gpu-check at the offline preset, resumed in the carried .val_gpu (VALIDATE=1 prepare)
  # VAL_FIRST=N: only the suite manifest's first N clips this call (a call starts no pack it cannot finish)
  touch .val_gpu/validate/manifest_stamp
  timeout "$(left 25)" python3 -m controlbench.cli validate .val_gpu/suite --preset offline --out .val_gpu/validate \
    --workers 1 --pack "${VAL_PACK:-6}" ${VAL_FIRST:+--first "$VAL_FIRST"} ${VAL_SET:+--set "$VAL_SET"}
  log "validate exit $?"
  python3 benchmarks/panel_throughput.py .val_gpu/validate --json "$OUT/gpu_validate.json" || true
  return_new .val_gpu/validate validate_run
}

for step in "$@"; do
  log "== $step"
  "$step"
done
log "done"
