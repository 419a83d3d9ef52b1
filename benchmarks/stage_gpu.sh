#!/usr/bin/env bash
# Stage what the GPU benchmarks need on a CUDA machine without network into .held/ (git-ignored; with the
# tracked tree it stays under what one call carries): the gsplat wheel (pure Python: it compiles its CUDA
# code on first use), the anchor clip with its cameras converted to a GroundTruth npz (pycolmap runs here,
# so the GPU machine needs none), and the reference trainer's archive. The package travels as its source
# tree and runs from PYTHONPATH there (nothing to build, no index); frame-folder clips need neither PyAV
# nor pycolmap. Then, on the GPU machine, from the tree's root:
#
#   python3 -m pip install -q --no-index --no-deps --target .site .held/whl/*.whl &&
#   export PYTHONPATH=$PWD/.site:$PWD CUDA_HOME=/usr/local/cuda TORCH_CUDA_ARCH_LIST=9.0 &&
#   CLIP=.held/synth_orbit49 GT=.held/synth_orbit49_gt.npz REF_ARCHIVE=.held/reference_trainer.tar.xz \
#     bash benchmarks/gpu_run.sh gputest fit pack reference
set -euo pipefail
cd "$(dirname "$0")/.."
SHARED=${SHARED:-../shared/benchmarks}
mkdir -p .held/whl
python -m pip download -q --no-deps -d .held/whl "gsplat==${GSPLAT_VERSION:-1.5.3}"
rm -rf .held/synth_orbit49 && cp -r "$SHARED/synth_orbit49" .held/
cp "$SHARED/reference_trainer.tar.xz" .held/
python benchmarks/bench_gpu_fit.py --clip .held/synth_orbit49 --json /dev/null --write-gt .held/synth_orbit49_gt.npz \
  --work "${TMPDIR:-/tmp}/geot2v_stage"
du -sh .held
