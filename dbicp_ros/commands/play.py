"""`dbicp play`: publish a recording's scans as PointCloud2 (dbicp_ros/ros/player.py), to
feed covariance_node without a ROS installation.

    dbicp play my_robot.mcap                          # its only PointCloud2 topic, onto /points
    dbicp play kitti/sequences/07 --rate 0.5 --loop   # a KITTI or PCD folder
    dbicp play run.bag --points-topic /velodyne_points --start 100 --reliability reliable
    dbicp play run.mcap --ros-args -r __node:=player      # ROS arguments last, as a node takes them

Exit codes: 0 played to the end or stopped by Ctrl-C / SIGTERM; 1 an unusable recording;
2 bad arguments.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dbicp_ros.commands.common import HelpFormatter, add_progress_argument
from dbicp_ros.commands.exit_codes import EXIT_OK


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "play", help="publish a recording's scans as PointCloud2 (feeds covariance_node)",
        description="Publish the PointCloud2 messages of a rosbag2 / ROS 1 bag as recorded, or the scans of a "
                    "KITTI or PCD folder, at the recorded rate times --rate, with sensor-data QoS (best effort, "
                    "as covariance_node subscribes by default). Waits for a subscriber first.",
        formatter_class=HelpFormatter)
    parser.add_argument("recording", type=Path, metavar="RECORDING",
                        help="rosbag2 folder, .mcap / .db3 / ROS 1 .bag, KITTI sequence folder, PCD folder")
    parser.add_argument("--topic", default="points", help="topic to publish on (the node's input)")
    parser.add_argument("--points-topic", default=None, metavar="TOPIC",
                        help="PointCloud2 topic of a bag (default: the only one)")
    parser.add_argument("--sequence", default=None, help="KITTI root with sequences/: which sequence")
    parser.add_argument("--rate", type=float, default=1.0, metavar="FACTOR",
                        help="speed: 1 as recorded, 2 twice as fast, 0.5 half")
    parser.add_argument("--loop", action=argparse.BooleanOptionalAction, default=False,
                        help="start again at the end (the stamps jump back; the node resets)")
    parser.add_argument("--start", type=int, default=0, metavar="I", help="first scan index")
    parser.add_argument("--end", type=int, default=None, metavar="J",
                        help="scan index to stop before (exclusive; default: after the last scan)")
    parser.add_argument("--reliability", choices=("best_effort", "reliable"), default="best_effort",
                        help="QoS reliability: best_effort (sensor data) reaches any subscriber; reliable only "
                             "a node with points_qos.reliability reliable")
    parser.add_argument("--depth", type=int, default=5, metavar="N", help="QoS history depth")
    parser.add_argument("--frame-id", default=None, metavar="FRAME",
                        help="header.frame_id of a folder's scans (default: the reader's, velodyne for KITTI)")
    parser.add_argument("--no-wait", action="store_true", help="publish at once, without waiting for a subscriber")
    add_progress_argument(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dbicp_ros.ros.player import PlayOptions, play

    options = PlayOptions(topic=args.topic, points_topic=args.points_topic, rate=args.rate, loop=args.loop,
                          start=args.start, end=args.end, reliability=args.reliability, depth=args.depth,
                          wait=not args.no_wait, frame_id=args.frame_id, sequence=args.sequence)

    def event(message: str) -> None:
        print(f"dbicp play: {message}", file=sys.stderr)

    published = play(args.recording, options, ros_args=getattr(args, "ros_args", []), on_event=event,
                     progress=not args.no_progress)
    event(f"{published} scans published")
    return EXIT_OK
