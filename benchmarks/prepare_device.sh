#!/usr/bin/env bash
# Stage what a device-machine call needs into git-ignored folders (carry them with the call).
# PYTHON: the interpreter with this package installed (default python3); PREPASS=1: also the panel pre-pass.
#   .whl/         pycolmap and gsplat wheels for the device's Python 3.12 (it has no internet)
#   .bench_data/  the shared anchor clip synth_orbit49 (../shared does not travel)
#   .gen_data/    the shared generated clips and MANIFEST.tsv, for a panel run
#   .whl_gpu/     the gsplat wheel alone (with WHEELS=.whl_gpu the call carries no pycolmap)
#   .gsbuild/     (by hand) gsplat_cuda.so.xz returned by an earlier call's `gsplat` step
#   .panel_gen/   (optional, ~7 min here) the generated-clip panel stopped after its CPU stages
#   .val_gpu/     (VALIDATE=1) the gpu-check ControlBench suite and its validation stopped after cameras
set -euo pipefail
cd "$(dirname "$0")/.."
for d in /.whl/ /.whl_gpu/ /.bench_data/ /.gen_data/ /.gsbuild/ /.panel_gen/ /.val_gpu/; do grep -qx "$d" .git/info/exclude || echo "$d" >> .git/info/exclude; done
mkdir -p .whl .bench_data .gen_data
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  -d .whl pycolmap==4.2.1 gsplat==1.5.3
mkdir -p .whl_gpu && cp .whl/gsplat-*.whl .whl_gpu/
rm -rf .bench_data/synth_orbit49 .gen_data/generated  # a second run replaces the copies, never nests them
cp -r ../shared/benchmarks/synth_orbit49 .bench_data/ && chmod -R u+w .bench_data
"${PYTHON:-python3}" benchmarks/bench_gpu_fit.py --clip .bench_data/synth_orbit49 --json /dev/null \
  --write-gt .bench_data/synth_orbit49_gt.npz  # its COLMAP model as ground truth: no pycolmap on the GPU machine
cp -r ../shared/data/generated .gen_data/ && cp ../shared/data/MANIFEST.tsv .gen_data/ && chmod -R u+w .gen_data
if [ "${PREPASS:-0}" = 1 ]; then  # the CPU stages of the generated-clip panel, resumed there
  "${PYTHON:-python3}" -m geot2v.cli panel manifest .gen_data/generated --prompts .gen_data/MANIFEST.tsv --out .panel_gen/manifest.csv
  "${PYTHON:-python3}" -m geot2v.cli panel run .panel_gen/manifest.csv --preset offline --out .panel_gen --workers 2 --until cameras || true
  rm -rf .panel_gen/clips/*/*/work .panel_gen/clips/*/*/stages/flow-*  # COLMAP scratch; flow is cheap to redo
fi
if [ "${VALIDATE:-0}" = 1 ]; then  # ControlBench's gpu-check suite for the offline preset, CPU stages done here
  # .val_gpu/suite: the suite, its ground truth cut to cameras and points (the offline preset reads no
  # depth or flow, and at 256² those are ~170 MB); .val_gpu/validate: the panel stopped after cameras
  [ -d .val_gpu/suite ] || "${PYTHON:-python3}" -m controlbench.cli build gpu-check --out .val_gpu/suite --workers 2 --quiet
  "${PYTHON:-python3}" - <<'PY'
import glob
from geot2v.groundtruth import GroundTruth
for f in glob.glob(".val_gpu/suite/gt/*.npz"):
    g = GroundTruth.load(f)
    if g.depth is not None or g.flow is not None:
        g.replace(depth=None, flow=None, flow_valid=None).save(f)
PY
  "${PYTHON:-python3}" -m controlbench.cli validate .val_gpu/suite --preset offline --out .val_gpu/validate --workers 2 --until cameras
  rm -rf .val_gpu/validate/clips/*/*/work .val_gpu/validate/clips/*/*/stages/flow-*  # clips/controlbench/<id>/
fi
du -sh .whl .whl_gpu .bench_data .gen_data .panel_gen .val_gpu 2>/dev/null
