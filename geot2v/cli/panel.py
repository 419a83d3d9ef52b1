"""``geot2v panel manifest | run | collect | agree``: a panel's manifest, its profiles (local or
Ray), its table, and two panels' agreement."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from geot2v.cli.common import STAGES_FROM_HELP, positive, preset_arguments, run_spec, stages_from
from geot2v.errors import InputError, SpecError
from geot2v.io.atomic import read_parquet_table

MANIFEST_HELP = """\
layout read:
  ROOT/MODEL/PROMPTID_SEED.mp4 (or .gif, .webm, a frame folder): model MODEL, prompt PROMPTID,
    seed SEED
  ROOT/CATEGORY/PROMPTID_SEED/frame_*.png: GeCo's layout (model "geco", its category)

--prompts: a tab-separated table with (at least) the columns
  path     the clip's last parts, MODEL/FILE or generated/MODEL/FILE
  prompt   the prompt text (its speed words, slow or fast, fill the speed column)

the manifest written (CSV or parquet by --out's suffix) has the columns
  clip_id, path, model, prompt_id, prompt, category, speed, seed  (optional: gt_path, geco_fused)

example:
  geot2v panel manifest ../shared/data/generated --prompts ../shared/data/MANIFEST.tsv \\
    --out panel.csv
  # ../shared/data/MANIFEST.tsv:  path<TAB>...<TAB>prompt
  #                               generated/cogvideox-2b/2.mp4<TAB>...<TAB>A slow orbit around ...
"""


def add(sub) -> None:
    """``geot2v panel manifest | run | collect | agree``."""
    pn = sub.add_parser("panel", help="panels: manifest, run, collect, agree")
    ps = pn.add_subparsers(dest="panel_cmd", required=True)
    _add_manifest(ps)
    _add_run(ps)
    co = ps.add_parser("collect", help="compile RUN/clips/*/profile.json into RUN/panel.parquet")
    co.add_argument("run")
    co.set_defaults(fn=collect)
    _add_agree(ps)


def _add_manifest(ps) -> None:
    """``geot2v panel manifest``."""
    m = ps.add_parser(
        "manifest",
        help="build a panel manifest from MODEL/PROMPTID_SEED.mp4 folders",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=MANIFEST_HELP,
    )
    m.add_argument(
        "root",
        nargs="?",
        default=None,
        help="a folder of MODEL/ folders of clips (or GeCo's layout)",
    )
    m.add_argument(
        "--prompts",
        default=None,
        help="TSV with path and prompt columns (e.g. shared MANIFEST.tsv)",
    )
    m.add_argument("--suite", default=None, help="also include a built ControlBench suite")
    m.add_argument("--out", required=True)
    m.set_defaults(fn=manifest)


def _add_run(ps) -> None:
    """``geot2v panel run``."""
    r = ps.add_parser(
        "run", help="profile every clip of a manifest into RUN/clips/<id>/ (resumable)"
    )
    r.add_argument("manifest")
    preset_arguments(r, "offline")
    r.add_argument("--out", required=True)
    r.add_argument("--executor", default="local", choices=["local", "ray"])
    r.add_argument("--workers", type=positive(), default=1)
    r.add_argument(
        "--address", default=None, help="Ray cluster address (default: start one locally)"
    )
    r.add_argument(
        "--pack",
        type=positive(),
        default=1,
        help="clips per process (or Ray task) whose fits train together "
        "in one batched loop (one config, one frame size); "
        "on a GPU this is how several clips share it",
    )
    r.add_argument(
        "--gpus-per-clip",
        type=positive(float),
        default=1.0,
        help="GPUs each process / Ray task requests (fractional: several packs share a GPU)",
    )
    r.add_argument(
        "--camera", default=None, help="the preset's camera backend (same as --set camera=X)"
    )
    r.add_argument(
        "--limit",
        type=positive(),
        default=None,
        help="profile only the manifest's first N rows this time (the run still records all of "
        "them)",
    )
    r.add_argument(
        "--until",
        default=None,
        help="stop every clip after this stage (e.g. cameras on a CPU machine; "
        "a later run without it resumes from the stage cache)",
    )
    r.add_argument(
        "--retry-failed",
        action="store_true",
        help="profile failed clips again (a failed clip whose input bytes changed is redone "
        "anyway)",
    )
    r.add_argument("--weights-dir", default=None)
    r.add_argument(
        "--protocol",
        default=None,
        help="profile a protocol check of the panel in RUN (geot2v.protocols: "
        "flow_backends, capacity_stress, static_3dgs, heldout, "
        "colmap_incremental, native_format) into "
        "RUN/protocols/NAME, with its settings on top of the preset",
    )
    r.add_argument(
        "--protocol-set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="a setting on top of the protocol's own (repeatable), e.g. fmt.spatial=aspect",
    )
    r.add_argument("--stages-from", default=None, metavar="RUN", help=STAGES_FROM_HELP)
    r.set_defaults(fn=run)


def _add_agree(ps) -> None:
    """``geot2v panel agree``."""
    ag = ps.add_parser(
        "agree",
        help="how far two collected panels of the same clips agree (per metric: Spearman with a "
        "bootstrap interval, median and largest change; gate decisions; verdicts of validations)",
    )
    ag.add_argument("run_a", help="a run folder holding panel.parquet (or the parquet file)")
    ag.add_argument("run_b")
    ag.add_argument("--json", default=None, help="also write the comparison as JSON")
    ag.add_argument(
        "--boot", type=positive(), default=2000, help="bootstrap resamples of the clips"
    )
    ag.set_defaults(fn=agree)


def manifest(a) -> int:
    """Write a panel manifest from a MODEL/PROMPTID_SEED.mp4 layout (and a built suite)."""
    from geot2v.panel.manifest import manifest_from_layout, write_manifest  # startup

    rows = manifest_from_layout(a.root, prompts_tsv=a.prompts, suite=a.suite)
    write_manifest(rows, a.out)
    print(f"wrote {len(rows)} clips to {a.out}")
    return 0


def run(a) -> int:
    """Profile every clip of a manifest (resumable); exit 1 when a worker died or nothing usable
    came out."""
    from geot2v.panel.run import run_panel  # startup

    spec, out, extra = run_spec(a), a.out, {}
    if a.protocol:
        if a.stages_from:
            raise SpecError("--stages-from", "a protocol starts from its own panel's stage caches")
        spec, out, extra = protocol_run(spec, Path(a.out), a.protocol, a.protocol_set)
    elif a.protocol_set:
        raise SpecError("--protocol-set", "settings on top of a protocol need --protocol NAME")
    elif a.stages_from:
        extra = {"stages_from": stages_from(a.stages_from)}
    summary = run_panel(
        a.manifest,
        spec,
        out=out,
        executor=a.executor,
        workers=a.workers,
        address=a.address,
        gpus_per_clip=a.gpus_per_clip,
        limit=a.limit,
        pack=a.pack,
        retry_failed=a.retry_failed,
        **extra,
    )
    for r in summary.get("rejected", []):
        print(
            f"rejected manifest row {r['row']} ({r.get('clip_id') or '-'}): {r['reason']}",
            file=sys.stderr,
        )
    ok = summary["ran"] - summary["not_ok"]
    stopped = summary["stopped"]  # stopped after --until's stage: on its way, neither ok nor failed
    usable = ok + summary["skipped_done_ok"] + stopped
    failed = summary["not_ok"] - stopped + summary["skipped_done"] - summary["skipped_done_ok"]
    print(
        f"panel: {ok + summary['skipped_done_ok']} ok ({summary['skipped_done_ok']} done before), "
        + (f"{stopped} stopped after {spec.until} as asked, " if stopped else "")
        + f"{failed} not ok, {summary['rejected_rows']} rejected rows of "
        f"{summary['clips'] + summary['rejected_rows']}"
    )
    print(json.dumps({k: v for k, v in summary.items() if k != "rejected"}))
    print("\n".join(next_steps(Path(out), spec)))
    # non-zero when a worker died, or when nothing usable came out (every row rejected, every clip
    # failed)
    return 0 if summary["failed_to_run"] == 0 and usable > 0 else 1


def next_steps(out: Path, spec) -> list[str]:
    """What a finished ``panel run`` tells its user last: the gate's count, where the table is, the
    command that comes next."""
    table = out / "panel.parquet"
    if not table.exists():
        return []
    df = read_parquet_table(table)
    if df.empty or not {"gated", "active"} <= set(df.columns):
        return [f"table: {table} (no profiled clip)"]
    gated, active = df["gated"].astype(bool), df["active"].astype(bool)
    lines = [
        f"gate: {int(active.sum())} of {int(gated.sum())} "
        f"gated clips active, {int((gated & ~active).sum())} "
        f"under-acquired (the reconstruction columns of Table 1 read the active ones)"
        + (f"; {int((~gated).sum())} not gated yet" if (~gated).any() else ""),
        f"table: {table}",
    ]
    if spec.until:
        return lines + [
            "next: the same command without --until finishes the clips from their stage caches"
        ]
    run = out.parents[1] if out.parent.name == "protocols" else out
    return lines + [
        f"next: geot2v report {run} --out {run / 'report'} "
        f"  (a committed validation of {spec.preset.name} "
        "is looked for; --validation FILE names one)"
    ]


def protocol_run(spec, run: Path, name: str, settings=()):
    """The run specification, output folder and clip selection of protocol ``name`` of the panel in
    ``run``: the protocol's settings (then ``settings``) on top of the panel's preset,
    ``run/protocols/<name>``, the stage caches of ``run/clips``, and a stratified subset of the
    collected panel where the protocol asks for one."""
    from geot2v.protocols import get_protocol  # startup
    from geot2v.report.strata import stratified_subset  # startup
    from geot2v.runspec import RunSpec  # startup

    proto = get_protocol(name)
    pspec = RunSpec.build(
        spec.preset.name,
        proto.settings(spec.preset) + list(settings),
        spec.weights_dir,
        spec.device,
        proto.until or spec.until,
    )
    extra = {"stages_from": run / "clips"}
    if proto.per_stratum:
        table = run / "panel.parquet"
        if not table.exists():
            raise InputError(
                table,
                f"protocol {name} profiles a stratified subset of the panel: run and collect "
                "the panel first",
            )
        extra["only"] = stratified_subset(read_parquet_table(table), proto.per_stratum)
    return pspec, run / "protocols" / name, extra


def collect(a) -> int:
    """Compile a run's profiles into its panel.parquet."""
    from geot2v.panel.collect import collect  # startup

    p, n = collect(a.run)
    print(f"wrote {p} ({n} rows)")
    return 0


def agree(a) -> int:
    """Print (and with ``--json`` write) two runs' agreement."""
    from geot2v.io.atomic import write_json  # startup
    from geot2v.report.agreement import agreement_markdown, compare_runs  # startup

    result = compare_runs(a.run_a, a.run_b, n_boot=a.boot)
    print(agreement_markdown(result))
    if a.json:
        write_json(a.json, result)
        print(f"wrote {a.json}")
    return 0
