"""`motionlm viz`: record a dataset scene to a rerun file.

    motionlm viz --data data/highway --scene 3 --rrd scene3.rrd
    motionlm viz --data data/womd --scene 0 --model runs/ft --rrd womd0.rrd   # + sampled modes
    rerun scene3.rrd                                                  # open it in the viewer

The recording is `motionlm.eval.viz.save_scene` (entity layout in that module).
"""

from __future__ import annotations

import argparse


def add_cli(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="dataset directory (motionlm collect output)")
    parser.add_argument("--scene", type=int, default=0, help="scene index in the dataset")
    parser.add_argument("--rrd", required=True, help="output .rrd file")
    parser.add_argument(
        "--model",
        default=None,
        help="a checkpoint: also record its sampled joint modes at the scene's current step "
        "(real logs) or its middle step",
    )
    parser.add_argument("--step", type=int, default=None, help="the step to sample at")
    parser.add_argument("--seed", type=int, default=0, help="sampling seed")


def run_cli(args: argparse.Namespace) -> int:
    from motionlm.dataset import Dataset
    from motionlm.eval.viz import save_scene

    ds = Dataset(args.data)
    if not 0 <= args.scene < len(ds):
        raise ValueError(f"--scene {args.scene}: dataset {args.data} has scenes 0..{len(ds) - 1}")
    scene = ds[args.scene]
    pred = None
    if args.model is not None:
        from motionlm.checkpoint import load_pretrained
        from motionlm.eval.viz import scene_predictions

        if args.step is not None and not 0 <= args.step < scene.tracks.num_steps:
            raise ValueError(
                f"--step {args.step}: scene {scene.scene_id} has steps 0..{scene.tracks.num_steps - 1}"
            )
        pred = scene_predictions(scene, load_pretrained(args.model), args.step, seed=args.seed)
    save_scene(args.rrd, scene, pred)
    print(
        f"wrote {args.rrd}: scene {scene.scene_id} ({scene.tracks.num_agents} agents, "
        f"{scene.tracks.num_steps} steps); open with `rerun {args.rrd}`"
    )
    return 0
