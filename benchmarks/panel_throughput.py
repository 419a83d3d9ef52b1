"""Throughput of a panel run on the GPU, read back from its profiles (issues 6 and 8).

Each pack of a ``geot2v panel run --pack K`` ran in one worker process (its log in ``RUN/logs/``
names its clips on the first line). For every pack this prints the clips, the shared fit time,
the per-clip stages after the fit (MedianGS renders, metrics), the final Gaussian counts and the
clips per GPU-hour of the pack's GPU stages, and writes the rows as JSON.

    python benchmarks/panel_throughput.py RUN --json benchmarks/gpu_panel.json

Only clips whose profile finished on a GPU count; the camera stages of a CPU pre-pass
(``--until cameras``) are cache hits here and are reported apart, and the pre-pass's own logs
(no fit in them) are left out. Every pack also gets its fit
progress per 1,000 iterations from its log (ms/it over each interval, the pack's Gaussians at its
end), so a pack stopped before it finished still says where its time went.
"""

from __future__ import annotations

import argparse
import re
import statistics
from pathlib import Path

# the trainer's progress line (geot2v.splat.train, every 1,000 iterations)
PROGRESS = re.compile(r"fit (\d+)/\d+: ([\d.]+) s, [\d.]+ ms/it, \d+ clip\(s\), (\d+) Gaussians")


def intervals(log_text: str) -> list[dict]:
    """ms/it over each logged interval of a pack's fit and the pack's Gaussians at its end."""
    out, prev_it, prev_s = [], 0, 0.0
    for it, s, n in ((int(a), float(b), int(c)) for a, b, c in PROGRESS.findall(log_text)):
        out.append(
            {
                "iterations": f"{prev_it + 1}-{it}",
                "ms_per_it": 1000 * (s - prev_s) / (it - prev_it),
                "gaussians_at_end": n,
            }
        )
        prev_it, prev_s = it, s
    return out


def pack_rows(run: Path) -> list[dict]:
    from geot2v.io.atomic import safe_join
    from geot2v.io.profiles import read_profile

    rows = []
    for log in sorted((run / "logs").glob("worker-*.log")):
        text = log.read_text(errors="replace")
        first = text.splitlines()[:1]
        if not first or not first[0].startswith("clips: "):
            continue
        ids = first[0][len("clips: ") :].split()
        progress = intervals(text)
        # no fit ran in this process: a CPU pre-pass (--until cameras), or a pack that
        if not progress:
            continue  # died before its first 1,000 iterations; its clips' fits are another log's
        profs = []
        for cid in ids:
            p = safe_join(run / "clips", cid) / "profile.json"
            # the one reader (strict), then its JSON form
            prof = read_profile(p).to_dict() if p.exists() else None
            if (
                prof
                and prof["status"].get("ok")
                and (prof.get("provenance", {}).get("device") or "").startswith("cuda")
            ):
                profs.append(prof)
        if not profs:
            rows.append({"log": log.name, "clips": ids, "finished": 0, "fit_progress": progress})
            continue
        t = [p["timings"] for p in profs]
        fit_s = max(p["fit"]["timings"]["fit_s"] for p in profs)  # one loop shared by the pack
        after = sum(x.get("static_s", 0.0) + x.get("metrics_s", 0.0) for x in t)
        gpu_s = fit_s + after
        gaussians = [p["fit"]["history"][-1]["n_gaussians"] for p in profs]
        rows.append(
            {
                "log": log.name,
                "clips": ids,
                "finished": len(profs),
                "clips_in_pack": profs[0]["fit"]["timings"].get("clips_in_pack"),
                "card": profs[0]["provenance"].get("device_name", "?"),
                "git": profs[0]["provenance"].get("git"),
                "fit_s": fit_s,
                "warmup_s": max(p["fit"]["timings"]["warmup_s"] for p in profs),
                "after_fit_s": after,
                "gpu_stages_s": gpu_s,
                "cpu_prepass_s_in_this_run": sum(
                    x.get("flow_s", 0.0) + x.get("cameras_s", 0.0) for x in t
                ),
                "clips_per_gpu_hour": 3600 * len(profs) / gpu_s,
                "peak_gpu_gib": profs[0]["fit"]["timings"].get("peak_gpu_gib"),
                "final_gaussians": gaussians,
                "median_final_gaussians": statistics.median(gaussians),
                "n_init_points": [p["fit"]["n_init_points"] for p in profs],
                "fit_progress": progress,
            }
        )
    return rows


def main(argv=None):
    from geot2v.io.atomic import write_json

    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=Path)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    rows = pack_rows(a.run)
    print(
        "| worker log | card | clips (finished) | fit s "
        "| after-fit s | clips/GPU-h | median final Gaussians |"
    )
    print("|---|---|---|---:|---:|---:|---:|")
    for r in rows:
        if not r["finished"]:
            print(f"| {r['log']} | - | {len(r['clips'])} (0) | - | - | - | - |")
            continue
        print(
            f"| {r['log']} | {r['card']} | {len(r['clips'])} "
            f"({r['finished']}) | {r['fit_s']:.1f} | "
            f"{r['after_fit_s']:.1f} | {r['clips_per_gpu_hour']:.1f} "
            f"| {r['median_final_gaussians']:,.0f} |"
        )
    for r in rows:
        if r["fit_progress"]:
            print(
                f"{r['log']}: "
                + ", ".join(
                    f"{x['iterations']} {x['ms_per_it']:.1f} ms/it ({x['gaussians_at_end']:,} G)"
                    for x in r["fit_progress"]
                )
            )
    if a.json:
        write_json(a.json, {"run": str(a.run), "packs": rows})


if __name__ == "__main__":
    main()
