"""``panoptes data view DIR --episode K --out ep.mp4 | --rerun out.rrd``: look at one recorded or
imported demonstration: the camera mosaic as an H.264 video, or the cameras in 3-D in the rerun viewer.

``register_view(data_subparsers)`` adds the ``view`` verb to the ``panoptes data`` group.
"""

from __future__ import annotations

import argparse
import sys


def register_view(data_subparsers) -> None:
    v = data_subparsers.add_parser("view", help="one episode as a camera-mosaic mp4, or a rerun recording (.rrd)")
    v.add_argument("dir", help="dataset folder (holds manifest.json)")
    v.add_argument("--episode", type=int, default=0, help="episode position in the manifest (0-based)")
    v.add_argument("--out", default=None, help="write the mosaic video here (.mp4)")
    v.add_argument("--rerun", default=None, metavar="OUT.rrd", help="write a rerun recording here (extra `viz`)")
    v.add_argument("--robot", default="robopanoptes", help="robot description the data was recorded with")
    v.add_argument("--fps", type=float, default=None, help="video frame rate (default: the recording's obs_hz)")
    v.set_defaults(func=_view)


def _view(args: argparse.Namespace) -> int:
    from panoptes.robot.registry import get_robot

    if not args.out and not args.rerun:
        print("panoptes data view: give --out EP.mp4 and/or --rerun EP.rrd", file=sys.stderr)
        return 2
    robot = get_robot(args.robot)
    if args.out:
        from panoptes.viz.episode import demo_video

        video = demo_video(args.dir, args.episode, args.out, robot, fps=args.fps)
        print(f"video: {video.path} ({video.frames} frames, {video.seconds:.1f} s to draw and encode)")
    if args.rerun:
        from panoptes.viz.rerun_log import log_demo

        path = log_demo(args.dir, args.episode, args.rerun, robot)
        print(f"rerun: {path} (open it with: rerun {path})")
    return 0


register_data = register_view  # the hook panoptes.cli.data_cmd.DATA_SUBCOMMANDS calls
