"""`dvf study`: where distributed value functions win and lose (dvf/study/, docs/study.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from dvf.errors import UsageError
from dvf.roles import flags


def cmd_study(args: argparse.Namespace) -> int:
    """Run (or resume) every stage of the study and write the report into --out."""
    from dvf.study.pipeline import run_study

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: a file, not a directory; name a directory for the report")
    with flags.cluster(args) as cluster:  # connected before --out is made: an unreachable one leaves nothing
        try:
            out.mkdir(parents=True, exist_ok=True)
            probe = out / ".write-test"
            probe.write_text("")
            probe.unlink()
        except OSError as e:
            raise UsageError(f"--out {out}: cannot write there ({e.strerror}); name a writable directory") from None
        on = {"cluster": cluster} if cluster is not None else {}  # without --cluster, the call of before
        path = run_study(out, quick=args.quick, workers=None if cluster else flags.workers(args),
                         progress=not args.quiet, **on)
    print(f"study report: {path} (figures in {path.parent / 'img'}, every number in {path.parent / 'cache'})")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add `dvf study`."""
    p = flags.add_command(
        sub, "study", "where distributed value functions win and lose: floors, costs by episode "
        "tick, grid C's nodes, ablations, an audit over generated grids and real feeders (docs/study.md)",
        "Where distributed value functions win and lose: each grid's cost floor, Table 1 with costs by "
        "episode tick, a diagnosis of grid C's nodes, ablations, an audit over generated grids, and one on "
        "the shipped real feeders and generated 64-distributor trees. It runs on local worker processes or "
        "on a Dask cluster (--cluster), with the same results. It "
        "writes into --out: study.md (the report), img/ (its figures) and cache/ (every run's numbers, so a "
        "rerun resumes where the last one stopped).",
        ["dvf study --out runs/study-quick --quick",
         "dvf study --out runs/study --cluster local:2 --quiet"])
    flags.add_out(p, "DIR", "directory for study.md, img/ and cache/ (a rerun resumes there)", required=True)
    p.add_argument("--quick", action="store_true", help="the same pipeline small: short runs, 2 trials, "
                   "2 generated grids per family; without it the full study, over an hour (docs/performance.md)")
    flags.add_workers(p)
    flags.add_cluster(p)
    flags.add_quiet(p)
    p.set_defaults(func=cmd_study)
