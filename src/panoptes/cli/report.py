"""``panoptes report``: MLflow evaluation runs -> Markdown table + bar-chart PNG."""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser("report", help="table and bar chart of evaluation results from MLflow")
    p.add_argument(
        "--mlflow-uri", default="sqlite:///mlflow.db", help="the MLflow store the evaluations were logged to"
    )
    p.add_argument("--experiment", default="panoptes-eval", help="MLflow experiment holding the evaluation runs")
    p.add_argument("--out", default=None,
                   help="folder for the Markdown table and the bar chart (default outputs/report; with --ledger "
                        "the ledger's parent folder, e.g. docs/results for docs/results/sweep-matrix)")  # fmt: skip
    p.add_argument("--html", default=None, metavar="OUT.html", help="also write one self-contained HTML page here")
    p.add_argument("--mlflow-ui", default="http://127.0.0.1:5000", help="MLflow UI address the page's run links use")
    p.add_argument("--ledger", default=None, metavar="DIR",
                   help="build the table from a matrix's results ledger (e.g. docs/results/sweep-matrix) alone: "
                        "no MLflow store, no checkpoint; writes <name>.md, .png and .html")  # fmt: skip
    p.add_argument("--videos-from", default=None, metavar="OUT",
                   help="with --ledger: first bring the ledger's row videos (each row's best and worst episode) up "
                        "to date from the matrix's run folder on this machine (e.g. outputs/ablations), filming "
                        "reference rows again from their seeds where needed")  # fmt: skip
    p.set_defaults(func=_report)


def _report(args: argparse.Namespace) -> int:
    from panoptes.report.render import write_report

    if args.ledger:
        from panoptes.report.ledger import Ledger, write_ledger_report

        if args.videos_from:
            from pathlib import Path

            from panoptes.report import row_videos

            changed = row_videos.update(Ledger(root=Path(args.ledger)), Path(args.videos_from) / "eval")
            print(f"row videos: {len(changed)} file(s) changed in {Path(args.ledger) / row_videos.VIDEOS}")
        for what, path in write_ledger_report(args.ledger, args.out).items():
            print(f"{what}: {path}")
        return 0

    written = write_report(args.mlflow_uri, args.experiment, args.out or "outputs/report")
    for what, path in written.items():
        print(f"{what}: {path}")
    if args.html:
        from panoptes.report.html import write_html

        print(f"html: {write_html(args.mlflow_uri, args.experiment, args.html, ui=args.mlflow_ui)}")
    return 0
