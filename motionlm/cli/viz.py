"""`motionlm viz`: record a dataset scene to a rerun file.

    motionlm viz --data data/highway --scene 3 --rrd scene3.rrd
    rerun scene3.rrd                                                  # open it in the viewer

The recording is `motionlm.eval.viz.save_scene` (entity layout in that module).
"""

from __future__ import annotations

import argparse


def add_cli(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="dataset directory (motionlm collect output)")
    parser.add_argument("--scene", type=int, default=0, help="scene index in the dataset")
    parser.add_argument("--rrd", required=True, help="output .rrd file")


def run_cli(args: argparse.Namespace) -> int:
    from motionlm.dataset import Dataset
    from motionlm.eval.viz import save_scene

    ds = Dataset(args.data)
    if not 0 <= args.scene < len(ds):
        raise ValueError(f"--scene {args.scene}: dataset {args.data} has scenes 0..{len(ds) - 1}")
    scene = ds[args.scene]
    save_scene(args.rrd, scene)
    print(
        f"wrote {args.rrd}: scene {scene.scene_id} ({scene.tracks.num_agents} agents, "
        f"{scene.tracks.num_steps} steps); open with `rerun {args.rrd}`"
    )
    return 0
