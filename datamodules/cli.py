"""``kalmanbench data simulate|convert``: make or convert a RadarScenes-layout dataset.

Example:
    >>> main(["simulate", "/tmp/sim", "--preset", "smoke", "--seed", "0"])  # doctest: +SKIP
    0
    >>> main(["convert", "/tmp/sim", "/tmp/clusters", "--workers", "2"])    # doctest: +SKIP
    0
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from datamodules.conversion_inputs import ConvertOptions
from datamodules.convert import convert_dataset
from datamodules.layout import SEQUENCE_CATEGORIES, RadarNoise
from datamodules.radarscenes import RadarScenesFormatError
from datamodules.simulate import PRESETS, simulate_dataset


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="kalmanbench data", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    sim = commands.add_parser("simulate", help="write a simulated dataset in the RadarScenes layout")
    sim.add_argument("out", help="dataset root to create")
    sim.add_argument("--preset", choices=sorted(PRESETS), default="default",
                     help="corpus size: smoke (tiny, for tests), default, paper (the paper's ~5000 training "
                          "windows) (default: %(default)s)")
    sim.add_argument("--seed", type=int, default=0, help="random seed of the simulation (default: %(default)s)")
    sim.add_argument("--no-progress", action="store_true", help="no progress bar")
    conv = commands.add_parser("convert", help="RadarScenes layout -> Parquet windows of radar clusters")
    conv.add_argument("src", help="RadarScenes root (folder with sequences.json, or its parent)")
    conv.add_argument("dst", help="output folder")
    conv.add_argument("--workers", type=int, default=1,
                      help="processes converting sequences in parallel (default: %(default)s)")
    conv.add_argument("--no-progress", action="store_true", help="no progress bar")
    conv.add_argument("--window", type=int, default=100, help="K, steps per window (default: %(default)s)")
    conv.add_argument("--frame", choices=("sequence", "car"), default="sequence",
                      help="tracking frame: the sequence (world) frame, or the ego car's frame at each scan "
                           "(default: %(default)s)")
    conv.add_argument("--tail", choices=("drop", "pad"), default="drop",
                      help="a track's last window shorter than K: drop it or pad it (default: %(default)s)")
    conv.add_argument("--min-tail", type=int, default=10,
                      help="with --tail pad or --pad-split: fewest steps of a padded window (default: %(default)s)")
    conv.add_argument("--pad-split", action="append", dest="pad_splits", choices=SEQUENCE_CATEGORIES, default=None,
                      help="pad this split's short tails whatever --tail says (repeatable; the study pads test, eight "
                           "and follow) (default: none)")
    conv.add_argument("--test-from-validation", action="store_true",
                      help="for a source without test sequences (real RadarScenes): convert every other validation "
                           "sequence in natural name order (the 2nd, 4th, ...) into the held-out test split "
                           "(default: each sequence's category)")
    conv.add_argument("--point-covariance", choices=("fused", "independent"), default="fused",
                      help="fused: a step's b points together carry one fused measurement's information (each gets "
                           "b R_fused); independent: each point counted as an independent measurement (naive) "
                           "(default: %(default)s)")
    conv.add_argument("--targets", choices=("ground_truth", "centroid"), default="ground_truth",
                      help="targets of train/validation: the object's centre where known, or the cluster centroid "
                           "(default: %(default)s)")
    conv.add_argument("--no-residual-inflation", action="store_true",
                      help="keep the Doppler std even when a cluster's fit residuals are larger (default: inflate "
                           "it to them)")
    conv.add_argument("--yaw-rate-std", type=float, default=ConvertOptions.yaw_rate_std,
                      help="rad/s: target yaw-rate prior for the velocity covariance's rotation term, 0: none "
                           "(default: %(default)s)")
    conv.add_argument("--doppler-spread-std", type=float, default=ConvertOptions.doppler_spread_std,
                      help="m/s: Doppler noise floor of clusters too small to show their spread (wheels, rotation) "
                           "(default: %(default)s)")
    conv.add_argument("--extent", type=float, nargs=2, default=ConvertOptions.extent, metavar=("LENGTH", "WIDTH"),
                      help="m: object size for the contour-offset term of the position covariance, 0 0: none "
                           f"(default: {ConvertOptions.extent[0]} {ConvertOptions.extent[1]})")
    conv.add_argument("--sequence", action="append", dest="sequences",
                      help="convert only this sequence (repeatable; default: all)")
    conv.add_argument("--ground-truth", dest="ground_truth_dir",
                      help="folder of <sequence>.parquet ground truth (default: ground_truth/ beside or inside SRC, "
                           "if present)")
    noise = RadarNoise()
    recorded = "default: the simulator's record, else"
    conv.add_argument("--range-std", type=float, help=f"m: range noise std ({recorded} {noise.range_std})")
    conv.add_argument("--azimuth-std-boresight", type=float,
                      help=f"rad: azimuth noise std at boresight ({recorded} {noise.azimuth_std_boresight:.4g})")
    conv.add_argument("--azimuth-std-edge", type=float,
                      help=f"rad: azimuth noise std at the field of view's edge ({recorded} "
                           f"{noise.azimuth_std_edge:.4g})")
    conv.add_argument("--doppler-std", type=float, help=f"m/s: Doppler noise std ({recorded} {noise.doppler_std})")
    conv.add_argument("--unobserved-velocity-std", type=float,
                      help=f"m/s: std of a velocity direction the Doppler values cannot observe ({recorded} "
                           f"{noise.unobserved_velocity_std})")
    return parser


def main(argv: list[str], started: float | None = None) -> int:
    """Run a data subcommand; returns the process exit status. ``started``: ``time.perf_counter()``
    when the command began (its wall time then includes the start-up)."""
    start = time.perf_counter() if started is None else started
    args = _parser().parse_args(argv)
    try:
        if args.command == "simulate":
            root = simulate_dataset(args.out, preset=args.preset, seed=args.seed, progress=not args.no_progress)
            print(f"simulated {args.preset} (seed {args.seed}) into {root} in {time.perf_counter() - start:.1f} s "
                  "(wall time, start-up included)")
            return 0
        overrides = {k: getattr(args, k) for k in ("range_std", "azimuth_std_boresight", "azimuth_std_edge",
                                                   "doppler_std", "unobserved_velocity_std") if getattr(args, k) is not None}
        manifest = convert_dataset(
            args.src, args.dst, window=args.window, workers=args.workers, frame=args.frame, tail=args.tail,
            min_tail=args.min_tail, noise=RadarNoise(**overrides) if overrides else None,
            point_covariance=args.point_covariance, inflate_with_residuals=not args.no_residual_inflation,
            yaw_rate_std=args.yaw_rate_std, doppler_spread_std=args.doppler_spread_std, extent=tuple(args.extent), targets=args.targets,
            sequences=args.sequences, ground_truth_dir=args.ground_truth_dir, progress=not args.no_progress,
            pad_splits=tuple(args.pad_splits or ()), test_from_validation=args.test_from_validation,
        )
        elapsed = time.perf_counter() - start
        points = manifest["points"]
        print(json.dumps({"windows": manifest["windows"], "points": points,
                          "splits": {k: v["windows"] for k, v in manifest["splits"].items()}}, indent=1))
        print(f"converted {points['read']} points in {elapsed:.1f} s ({points['read'] / max(elapsed, 1e-9):.3g} points/s; "
              "wall time, start-up included)")
        return 0
    except (RadarScenesFormatError, OSError, KeyError, ValueError) as err:  # the user's to fix; see recipes.cli
        if os.environ.get("KALMANBENCH_DEBUG"):
            raise
        print(f"kalmanbench data {args.command}: error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
