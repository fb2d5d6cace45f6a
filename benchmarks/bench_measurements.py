"""EKF and UKF on raw radar detections (track-steps/s) beside filterpy's, in one run.

kalmanbench's ``KalmanFilter(measurement=RadarDetection())`` (an EKF) and
``UnscentedKalmanFilter`` run on the torch path (the fused kernels compute the default
``(x, y, vx, vy)`` model only), batched over tracks: scan by scan (one ``forward`` per step,
the state carried, nothing kept, as a tracking pipeline calls it) and through ``rollout``
with every output kept (the path of ``kalmanbench test`` and ``study``). filterpy's
``ExtendedKalmanFilter`` and ``UnscentedKalmanFilter`` loop over tracks in Python, so their
rate does not depend on N: they are timed on a subset of the same tracks and quoted per
track-step. CA motion, one detection (range, azimuth, range rate) per step, T = 100.

    python benchmarks/bench_measurements.py                    # N = 1k and 10k
    python benchmarks/bench_measurements.py --sizes 1000 --json out.json

Prints a table and writes JSON (default benchmarks/results/measurements.json).
"""

from __future__ import annotations

import argparse
import math
import platform
from pathlib import Path

import numpy as np
import torch
from bench_filters import scan_by_scan  # the pipeline's loop, the same as the KF/IMM benchmark's
from results_io import best_of, write_json  # a sibling module: the scripts run from benchmarks/

STEPS = 100


def ours(kind: str, seq, dtype, repeats: int) -> dict:
    from estimators import ConstantAcceleration, KalmanFilter, RadarDetection, UnscentedKalmanFilter, rollout

    cls = KalmanFilter if kind == "ekf" else UnscentedKalmanFilter
    estimator = cls(ConstantAcceleration(0.5), RadarDetection(), initial_acceleration_std=1.0, validate=False).to(dtype)
    seq = seq.apply(lambda t: t.to(dtype) if t.is_floating_point() else t)
    steps = [seq[:, t].select(*estimator.in_keys, strict=False).contiguous() for t in range(STEPS)]
    with torch.no_grad():
        scan = best_of(repeats, lambda: scan_by_scan(estimator, steps))
        roll = best_of(repeats, lambda: rollout(estimator, seq))
    n = seq.batch_size[0] * STEPS
    return {"scan_by_scan": n / scan, "rollout": n / roll}


def filterpy_rate(kind: str, seq, tracks: int) -> float:
    """filterpy, one track at a time, float64: track-steps/s over ``tracks`` tracks."""
    from filterpy.kalman import ExtendedKalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter

    from estimators import ConstantAcceleration, RadarDetection, keys

    radar = RadarDetection()
    motion = ConstantAcceleration(0.5).double()
    sensor = keys.MEASUREMENT_SENSOR_POSE
    z, R, pose = (seq[k][:tracks, :, 0].double().numpy() for k in (keys.MEASUREMENT_Z, keys.MEASUREMENT_R, sensor))
    mask = seq[keys.MEASUREMENT_MASK][:tracks, :, 0].numpy()
    F, Q = (m.numpy() for m in motion(seq[keys.DT][:tracks].double()))

    def h(x, p):
        x = np.asarray(x).reshape(-1)
        dx, dy = x[0] - p[0], x[1] - p[1]
        r = math.hypot(dx, dy)
        return np.array([r, (math.atan2(dy, dx) - p[2] + math.pi) % (2 * math.pi) - math.pi, (dx * x[2] + dy * x[3]) / r])

    def jacobian(x, p):
        x = np.asarray(x).reshape(-1)
        dx, dy = x[0] - p[0], x[1] - p[1]
        r2 = dx * dx + dy * dy
        r = math.sqrt(r2)
        cross = x[2] * dy - x[3] * dx
        return np.array([[dx / r, dy / r, 0, 0, 0, 0], [-dy / r2, dx / r2, 0, 0, 0, 0],
                         [dy * cross / (r2 * r), -dx * cross / (r2 * r), dx / r, dy / r, 0, 0]])

    def residual(a, b):  # shaped like ``a``: (3, 1) for the EKF, (3,) for the UKF
        y = np.asarray(a, dtype=float) - np.asarray(b, dtype=float).reshape(np.shape(a))
        y.reshape(-1)[1] = (y.reshape(-1)[1] + math.pi) % (2 * math.pi) - math.pi
        return y

    def run():
        for b in range(tracks):
            mean, cov = radar.initial_state(torch.from_numpy(z[b, 0]), torch.from_numpy(R[b, 0]),
                                            {sensor: torch.from_numpy(pose[b, 0])})
            x0 = np.concatenate([mean.numpy(), np.zeros(2)])
            P0 = np.zeros((6, 6))
            P0[:4, :4], P0[4:, 4:] = cov.numpy(), np.eye(2)
            if kind == "ekf":
                f = ExtendedKalmanFilter(dim_x=6, dim_z=3)
                f.x, f.P = x0.reshape(6, 1), P0
            else:
                f = UnscentedKalmanFilter(dim_x=6, dim_z=3, dt=0.1, hx=h, fx=lambda x, dt, f_=F: x,
                                          points=MerweScaledSigmaPoints(6, 0.5, 2.0, 0.0), residual_z=residual)
                f.x, f.P = x0, P0
            for t in range(1, STEPS):
                if kind == "ekf":
                    f.F, f.Q = F[b, t], Q[b, t]
                    f.predict()
                    if mask[b, t]:
                        f.update(z[b, t].reshape(3, 1), jacobian, lambda x, p: h(x.reshape(6), p).reshape(3, 1), R=R[b, t],
                                 args=(pose[b, t],), hx_args=(pose[b, t],), residual=residual)
                else:
                    f.Q = Q[b, t]
                    f.predict(fx=lambda x, dt, m=F[b, t]: m @ x)
                    if mask[b, t]:
                        f.update(z[b, t], R=R[b, t], p=pose[b, t])

    seconds = best_of(1, run)
    return tracks * STEPS / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10_000],
                        help="numbers of tracks N (default: 1000 10000)")
    parser.add_argument("--repeats", type=int, default=2,
                        help="timed runs per configuration, the fastest kept (default: %(default)s)")
    parser.add_argument("--filterpy-tracks", type=int, default=30,
                        help="tracks filterpy loops over (default: %(default)s)")
    parser.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "measurements.json",
                        help="where the results are written (default: benchmarks/results/measurements.json)")
    args = parser.parse_args()

    from estimators.testing import random_radar_sequence

    torch.manual_seed(0)
    results = {"threads": torch.get_num_threads(), "torch": torch.__version__, "machine": platform.machine(),
               "steps": STEPS, "rows": []}
    seq = random_radar_sequence(batch=max(args.sizes), steps=STEPS, n_points=1, dtype=torch.float64, seed=0)
    peers = {kind: filterpy_rate(kind, seq, args.filterpy_tracks) for kind in ("ekf", "ukf")}
    print(f"filterpy (float64, {args.filterpy_tracks} tracks, Python loop): "
          f"EKF {peers['ekf']:,.0f}, UKF {peers['ukf']:,.0f} track-steps/s")
    print(f"{'filter':5} {'dtype':8} {'N':>7} {'scan by scan':>14} {'rollout':>12} {'x filterpy':>11}")
    for kind in ("ekf", "ukf"):
        for dtype in (torch.float64, torch.float32):
            for n in args.sizes:
                rates = ours(kind, seq[:n], dtype, args.repeats)
                ratio = rates["scan_by_scan"] / peers[kind]
                row = {"filter": kind, "dtype": str(dtype).removeprefix("torch."), "tracks": n, **rates,
                       "filterpy": peers[kind], "scan_by_scan_over_filterpy": ratio,
                       "rollout_over_filterpy": rates["rollout"] / peers[kind]}
                results["rows"].append(row)
                print(f"{kind:5} {row['dtype']:8} {n:>7} {rates['scan_by_scan']:>14,.0f} {rates['rollout']:>12,.0f} "
                      f"{ratio:>10.0f}x")
    write_json(args.json, results)


if __name__ == "__main__":
    main()
