#!/usr/bin/env bash
# Stage what a device-machine call needs into git-ignored folders (carry them with the call):
#   .whl/         pycolmap and gsplat wheels for the device's Python 3.12 (it has no internet)
#   .bench_data/  the shared anchor clip synth_orbit49 (../shared does not travel)
#   .gen_data/    the shared generated clips and MANIFEST.tsv, for a panel run
#   .gsbuild/     (by hand) gsplat_cuda.so.xz returned by an earlier call's `gsplat` step
set -euo pipefail
cd "$(dirname "$0")/.."
for d in /.whl/ /.bench_data/ /.gen_data/ /.gsbuild/; do grep -qx "$d" .git/info/exclude || echo "$d" >> .git/info/exclude; done
mkdir -p .whl .bench_data .gen_data
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  -d .whl pycolmap==4.2.1 gsplat==1.5.3
cp -r ../shared/benchmarks/synth_orbit49 .bench_data/ && chmod -R u+w .bench_data
cp -r ../shared/data/generated .gen_data/ && cp ../shared/data/MANIFEST.tsv .gen_data/ && chmod -R u+w .gen_data
du -sh .whl .bench_data .gen_data
