"""``panoptes data``: look at datasets and bring them in and out.

    panoptes data info DIR [--json]
    panoptes data validate DIR
    panoptes data import robopanoptes-zarr PATH.zarr.zip --out DIR [--task sweep]
    panoptes data import lerobot ROOT --out DIR [--mapping FILE]
    panoptes data export lerobot DIR --out OUT

Other modules add ``data`` subcommands by being listed in ``DATA_SUBCOMMANDS``: each exposes
``register_data(data_subparsers)``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

DATA_SUBCOMMANDS: tuple[str, ...] = ("panoptes.cli.data_view",)


def register(sub: argparse._SubParsersAction) -> None:
    data = sub.add_parser("data", help="look at datasets; import and export outside formats")
    dsub = data.add_subparsers(dest="data_command", metavar="SUBCOMMAND")
    dsub.required = True
    register_data(dsub)
    for name in DATA_SUBCOMMANDS:
        importlib.import_module(name).register_data(dsub)


def register_data(dsub: argparse._SubParsersAction) -> None:
    p = dsub.add_parser("info", help="episodes, steps, cameras, rates, statistics and size of a dataset")
    p.add_argument("root", type=Path, help="a panoptes dataset folder or a LeRobotDataset v3 root")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run_info)

    p = dsub.add_parser("validate", help="check every file and sample; exit 1 when anything is bad")
    p.add_argument("root", type=Path, help="dataset folder (panoptes shards or a LeRobotDataset v3)")
    p.add_argument("--robot", default=None, help="also check the robot description id (e.g. robopanoptes)")
    p.add_argument("--no-decode", action="store_true", help="skip decoding images (faster)")
    p.add_argument("--json", action="store_true", help="print the findings as JSON")
    p.set_defaults(func=run_validate)

    imp = dsub.add_parser("import", help="write panoptes shards from an outside dataset")
    isub = imp.add_subparsers(dest="format", metavar="FORMAT")
    isub.required = True
    p = isub.add_parser("robopanoptes-zarr", help="the RoboPanoptes release's .zarr.zip (JPEG XL images)")
    p.add_argument("path", type=Path, help="sweep.zarr.zip, unbox.zarr.zip or stow.zarr.zip")
    p.add_argument("--out", type=Path, required=True, help="output folder (re-running resumes)")
    p.add_argument("--task", default=None, help="task name stored in the manifest (default: the file's stem)")
    p.add_argument("--robot", default="robopanoptes", help="robot description (a name or a layout .yaml)")
    p.add_argument("--obs-hz", type=float, default=10.0, help="observation rate to write (default 10, the paper's)")
    p.add_argument("--source-hz", type=float, default=30.0, help="the recording rate (the release: 30)")
    p.add_argument("--max-position-error", type=float, default=5.0, help="mm; refuse episodes above it")
    p.add_argument("--max-rotation-error", type=float, default=3.0, help="degrees; refuse episodes above it")
    p.add_argument("--jpeg-quality", type=int, default=95, help="JPEG quality of the written shards")
    p.add_argument("--json", action="store_true", help="print the per-episode report as JSON")
    p.set_defaults(func=run_import_zarr)

    p = isub.add_parser("lerobot", help="a LeRobotDataset v3 folder")
    p.add_argument("root", type=Path, help="the LeRobotDataset v3 folder (holding meta/info.json)")
    p.add_argument("--out", type=Path, required=True, help="output folder for panoptes shards")
    p.add_argument("--robot", default="robopanoptes", help="robot description (a name or a layout .yaml)")
    p.add_argument("--mapping", type=Path, default=None, help="JSON: feature names -> cameras and state/action keys")
    p.add_argument("--jpeg-quality", type=int, default=95, help="JPEG quality of the written shards")
    p.set_defaults(func=run_import_lerobot)

    exp = dsub.add_parser("export", help="write an outside format from panoptes shards")
    esub = exp.add_subparsers(dest="format", metavar="FORMAT")
    esub.required = True
    p = esub.add_parser("lerobot", help="a LeRobotDataset v3 (parquet + one mp4 per camera)")
    p.add_argument("root", type=Path, help="panoptes dataset folder")
    p.add_argument("--out", type=Path, required=True, help="new folder (must not exist)")
    p.add_argument("--repo-id", default=None, help="recorded in info.json (default: local/<folder name>)")
    p.add_argument("--codec", default="h264", choices=["h264", "av1"], help="video codec of the camera mp4s")
    p.add_argument("--crf", type=int, default=None, help="quality (lower is better; default 18 for h264, 30 av1)")
    p.set_defaults(func=run_export_lerobot)


def _progress(total: int, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", file=sys.stderr, disable=None)


def run_info(args: argparse.Namespace) -> int:
    from panoptes.interop.inspect import dataset_info, format_info

    info = dataset_info(args.root)
    print(json.dumps(info, indent=1) if args.json else format_info(info))
    return 0


def run_validate(args: argparse.Namespace) -> int:
    from panoptes.interop.inspect import dataset_kind

    if dataset_kind(args.root) == "lerobot":
        from panoptes.interop.lerobot import validate_lerobot

        report = validate_lerobot(args.root, decode=not args.no_decode)
    else:
        from panoptes.data.validate import validate_dataset
        from panoptes.robot import get_robot

        robot = get_robot(args.robot) if args.robot else None
        report = validate_dataset(args.root, robot, decode=not args.no_decode)
    if args.json:
        print(json.dumps({"ok": report.ok, "problems": [p.__dict__ for p in report.problems]}, indent=1))
    else:
        print(report.summary(limit=len(report.problems) or 1))
        print("OK" if report.ok else "BAD: fix or remove the files named above")
    return 0 if report.ok else 1


def run_import_zarr(args: argparse.Namespace) -> int:
    from panoptes.interop.robopanoptes_zarr import (
        ImportSettings,
        ReleaseDataset,
        import_release_dataset,
        resample_indices,
    )
    from panoptes.robot import get_robot

    robot = get_robot(args.robot)
    settings = ImportSettings(
        obs_hz=args.obs_hz,
        source_hz=args.source_hz,
        max_position_error=args.max_position_error / 1000.0,
        max_rotation_error_deg=args.max_rotation_error,
        task=args.task,
        jpeg_quality=args.jpeg_quality,
    )
    ds = ReleaseDataset(args.path, robot)
    total = sum(
        len(resample_indices(e - s, args.source_hz, args.obs_hz)) for s, e in map(ds.bounds, range(ds.n_episodes))
    )
    ds.close()
    with _progress(total, "importing") as bar:
        report = import_release_dataset(
            args.path, args.out, robot, settings, progress=bar.update, log=lambda m: bar.write(m, file=sys.stderr)
        )
    if args.json:
        print(json.dumps(report.as_dict(), indent=1))
    else:
        for e in report.episodes:
            print(f"episode {e.index} ({e.episode_id}): {e.status}, {e.source_steps} -> {e.steps} steps; {e.worst}")
        rate = report.frames_written / report.seconds if report.seconds else 0.0
        print(
            f"{report.frames_written} frames written in {report.seconds:.1f} s ({rate:.1f} frames/s); "
            f"{len(report.refused)} episode(s) refused"
        )
    return 2 if report.refused else 0


def run_import_lerobot(args: argparse.Namespace) -> int:
    from panoptes.interop.lerobot import import_lerobot, read_info
    from panoptes.robot import get_robot

    mapping = json.loads(args.mapping.read_text()) if args.mapping else None
    total = int(read_info(args.root)["total_frames"])
    with _progress(total, "importing") as bar:
        report = import_lerobot(
            args.root,
            args.out,
            get_robot(args.robot),
            mapping=mapping,
            jpeg_quality=args.jpeg_quality,
            progress=bar.update,
            log=lambda m: bar.write(m, file=sys.stderr),  # a line per episode, a terminal or not
        )
    print(f"{report['episodes']} episodes, {report['frames']} frames imported into {args.out}")
    return 0


def run_export_lerobot(args: argparse.Namespace) -> int:
    from panoptes.data.writer import read_manifest
    from panoptes.interop.lerobot_export import export_lerobot

    total = int(read_manifest(args.root)["n_steps"])
    with _progress(total, "exporting") as bar:
        report = export_lerobot(
            args.root, args.out, repo_id=args.repo_id, codec=args.codec, crf=args.crf, progress=bar.update
        )
    print(f"{report['episodes']} episodes, {report['frames']} frames exported to {args.out}")
    print(f"load it with LeRobot: LeRobotDataset({report['repo_id']!r}, root={str(args.out)!r})")
    return 0
