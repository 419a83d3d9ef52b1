#!/usr/bin/env bash
# Keep a run folder under the device tool's 64 MiB carry: a finished clip needs only its profile.json
# on the device (that is how a resumed run knows to skip it), so `hold` moves everything else of the
# finished clips into .held/RUN and `restore` moves it back after the call's clips are merged.
#
#   bash benchmarks/carry.sh hold .val_gpu/validate      # before a device call that carries .val_gpu
#   cat <files_at>/validate_run.tgz* | tar xz            # the call's newly finished clips
#   bash benchmarks/carry.sh restore .val_gpu/validate
#
# .held/ is git-ignored, so the device tool leaves it behind. (Session 7: the 18-clip panel folder grew
# to 46 MiB once finished and, with the wheels and clips, went over the carry limit; held, it is 4.4 MiB.
# The 35-clip validation would go over part-way through.)
set -euo pipefail
cmd=${1:?hold or restore}; run=${2:?run folder}
held=".held/${run#./}"
case $cmd in
  hold)
    [ -d "$run/clips" ] || { echo "carry.sh: $run has no clips/ folder: not a panel or validation run" >&2; exit 2; }
    n=0
    while IFS= read -r prof; do
      dir=$(dirname "$prof")
      python3 -c 'import json, sys; sys.exit(0 if json.load(open(sys.argv[1]))["status"]["ok"] else 1)' "$prof" || continue
      for f in "$dir"/* "$dir"/.[!.]*; do
        [ -e "$f" ] && [ "$(basename "$f")" != profile.json ] || continue
        mkdir -p "$held/${dir#"$run"/}" && mv "$f" "$held/${dir#"$run"/}/"
      done
      n=$((n + 1))
    done < <(find "$run/clips" -name profile.json)
    echo "held the files of $n finished clip(s) in $held; $(du -sh "$run" | cut -f1) left in $run"
    ;;
  restore)
    [ -d "$held" ] || { echo "nothing held for $run"; exit 0; }
    # a clip the call redid (none should be: finished clips are skipped) keeps the call's files
    (cd "$held" && find . -mindepth 1 -type f -print0) | while IFS= read -r -d '' f; do
      dst="$run/${f#./}"
      mkdir -p "$(dirname "$dst")"
      [ -e "$dst" ] || mv "$held/${f#./}" "$dst"
    done
    rm -rf "$held"
    echo "restored $run ($(du -sh "$run" | cut -f1))"
    ;;
  *) echo "usage: carry.sh hold|restore RUN" >&2; exit 2 ;;
esac
