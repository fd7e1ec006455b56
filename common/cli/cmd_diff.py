"""``swarmslam diff``: compare two recordings channel by channel, message by message, on bytes."""

from __future__ import annotations

import argparse
from typing import Any

from swarmslam.common import messages
from swarmslam.common.cli.options import warnings_to_stderr
from swarmslam.common.tools.replay import diff_recordings, load_recording


def register(sub: Any) -> None:
    p = sub.add_parser(
        "diff",
        help="compare two recordings message by message; exit 1 on any difference",
        description="Compare two MCAP recordings channel by channel, message by message, on the messages' bytes. "
        "Prints each channel's message counts in A and B and how many messages differ, then the first differing "
        "message (topic, position, sequence number, sim time) and its first differing field (for arrays the "
        "first differing element and both values). Messages whose only differences are floats within a few "
        "units in the last place (what another CPU's rounding makes) are counted apart, in the 'last bits' "
        "column. Exit status 0 when identical, 1 on any difference (0 with --tolerate-last-bits when every "
        "difference is of the last-bit kind). A truncated recording is compared as far as it can be salvaged "
        "(with a warning).",
    )
    p.add_argument("a", metavar="A.mcap", help="the reference recording")
    p.add_argument("b", metavar="B.mcap", help="the recording to compare with it")
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--topics",
        nargs="+",
        metavar="TOPIC",
        help=f"compare only these channels (default: the outputs present in either file: "
        f"{', '.join(messages.RECOMPUTED_TOPICS)}); name input topics to compare the simulator streams too",
    )
    g.add_argument(
        "--all-topics",
        action="store_true",
        help="compare every channel present in either file, inputs and status/<service> included",
    )
    p.add_argument(
        "--tolerate-last-bits",
        action="store_true",
        help="exit 0 when every difference is a float within a few ulp (replay on another CPU), 1 otherwise",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    with warnings_to_stderr("diff"):
        if args.all_topics:
            ra, rb = load_recording(args.a), load_recording(args.b)
            topics = list(dict.fromkeys([*ra.topics(), *rb.topics()]))
            result = diff_recordings(ra, rb, topics)
        else:
            result = diff_recordings(args.a, args.b, args.topics)
    print(f"A: {result.path_a}\nB: {result.path_b}")
    print(result.describe())
    if result.identical or (args.tolerate_last_bits and result.last_bits_only):
        return 0
    return 1
