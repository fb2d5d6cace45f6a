"""KalmanNet training and inference speed, against the reference implementation's numbers.

Measures sequences per second for T = 100 at batch 32 and 256, with one and with four real
points per step, training (forward, the paper's loss, backward, Adam step) and inference
(``torch.inference_mode``, the schema's full output including the implied covariances), both
on the fused CPU kernels of :mod:`estimators.ops` where they are built and on the torch
path (``train_torch``, ``infer_torch``, the same weights), all in one run, and prints them
beside the reference
KalmanNet's numbers on this class of machine (docs/design.md, "Speed") as ratios. The network's
FLOP/s is printed beside a plain 2048³ float32 matmul and an FC2-shaped product measured in
the same run, so the distance to the machine's limit is visible.

FLOPs are counted, not estimated by a profiler: every update evaluates the network once,
``2·(Σ weight entries of the matmuls)`` per sample forward, and a training step is counted
as 3x the forward (the backward computes two products per forward one). Elementwise work
and the 6x6 state algebra are not counted, so the printed FLOP/s is a lower bound.

Usage::

    python benchmarks/bench_kalmannet.py                 # JSON to stdout and a table
    python benchmarks/bench_kalmannet.py --json out.json --threads 2
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import torch
from results_io import write_json  # a sibling module: the scripts run from benchmarks/

from estimators import KalmanNet, keys
from estimators.ops import library
from estimators.losses import distance_weighted_position_mse
from estimators.testing import random_sequence

# The reference implementation (batched over sequences, Python loop over time), one point
# per step, T = 100, on a 2-core x86 VM with torch CPU and 2 threads (docs/design.md, "Speed").
REFERENCE = {("train", 32): 136.0, ("train", 256): 446.0, ("infer", 32): 483.0, ("infer", 256): 1521.0}
TARGET_RATIO = {("train", 32): 3.0, ("train", 256): 2.0, ("infer", 32): 3.0, ("infer", 256): 3.0}


def network_flops_per_update(knet: KalmanNet) -> int:
    """Forward multiply-add FLOPs of one gain-network evaluation for one sample."""
    flops = 0
    for module in knet.gain_network.modules():
        if isinstance(module, torch.nn.Linear):
            flops += 2 * module.in_features * module.out_features
        elif isinstance(module, torch.nn.GRUCell):
            flops += 2 * 3 * (module.input_size + module.hidden_size) * module.hidden_size
    return flops


class ReferenceStyleKalmanNet(torch.nn.Module):
    """The reference implementation's loop (KalmanNet_nn.py, architecture #2), for a same-run baseline.

    Written from the reference's structure: ``nn.GRU`` with sequence length 1 fed through
    a freshly allocated ``[1, B, d]`` tensor per call, features normalised on
    ``[B, d]`` with ``squeeze``-ed ``[B, d, 1]`` states, ``bmm`` for the prior and the
    update, one point per step, fixed ``F``. It shares ``GainNetwork``'s weights, so the
    arithmetic is the same; only the per-step bookkeeping differs.
    """

    def __init__(self, net, transition: torch.Tensor) -> None:
        super().__init__()
        self.net = net
        self.gru = {}
        for name in ("gru_q", "gru_sigma", "gru_s"):
            cell = getattr(net, name)
            gru = torch.nn.GRU(cell.input_size, cell.hidden_size)
            gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0, gru.bias_hh_l0 = cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh
            self.gru[name] = gru
        self.register_buffer("F", transition)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        """``y [B, T, 4]`` -> posterior states ``[B, 6, T]`` (the reference's layout)."""
        batch, steps = y.shape[0], y.shape[1]
        net, F = self.net, self.F.expand(batch, 6, 6)
        y = y.transpose(1, 2)  # [B, n, T]
        posterior = torch.cat([y[:, :, 0:1], y.new_zeros(batch, 2, 1)], 1)
        posterior_previous, prior_previous, y_previous = posterior, posterior, y[:, :, 0:1]
        h_q = torch.eye(6).flatten().reshape(1, 1, -1).repeat(1, batch, 1)
        h_sigma = torch.zeros(1, batch, 36)
        h_s = torch.eye(4).flatten().reshape(1, 1, -1).repeat(1, batch, 1)
        out = torch.empty(batch, 6, steps)
        for t in range(steps):
            yt = y[:, :, t:t + 1]
            prior = torch.bmm(F, posterior)
            m1y = prior[:, :4]
            norm = lambda v: torch.nn.functional.normalize(v, p=2, dim=1, eps=1e-12)
            obs_diff = norm(yt.squeeze(2) - y_previous.squeeze(2))
            innov = norm(yt.squeeze(2) - m1y.squeeze(2))
            evol = norm(posterior.squeeze(2) - posterior_previous.squeeze(2))
            upd = norm(posterior.squeeze(2) - prior_previous.squeeze(2))

            def expand(x):
                expanded = torch.empty(1, batch, x.shape[-1])
                expanded[0] = x
                return expanded

            obs_diff, innov, evol, upd = map(expand, (obs_diff, innov, evol, upd))
            out_q, h_q = self.gru["gru_q"](net.fc5(upd), h_q)
            out_sigma, h_sigma_new = self.gru["gru_sigma"](torch.cat([out_q, net.fc6(evol)], 2), h_sigma)
            out_s, h_s = self.gru["gru_s"](torch.cat([net.fc1(out_sigma), net.fc7(torch.cat([obs_diff, innov], 2))], 2), h_s)
            gain = net.fc2(torch.cat([out_sigma, out_s], 2))
            h_sigma = net.fc4(torch.cat([out_sigma, net.fc3(torch.cat([out_s, gain], 2))], 2))
            gain = gain.reshape(batch, 6, 4)
            posterior_previous = posterior
            posterior = prior + torch.bmm(gain, yt - m1y)
            prior_previous, y_previous = prior, yt
            out[:, :, t] = posterior.squeeze(2)
        return out


def timed(fn, min_seconds: float, min_repeats: int) -> float:
    """Median seconds per call of ``fn`` after one warm-up call."""
    fn()
    times = []
    start = time.perf_counter()
    while len(times) < min_repeats or time.perf_counter() - start < min_seconds:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2]


def matmul_peak(min_seconds: float) -> dict:
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    square = 2 * 2048**3 / timed(lambda: a @ b, min_seconds, 3)
    out = {"matmul_2048_gflops": square / 1e9}
    for batch in (32, 256):
        x, w, bias = torch.randn(batch, 52), torch.randn(2080, 52), torch.randn(2080)
        fc2 = 2 * batch * 52 * 2080 / timed(lambda: torch.nn.functional.linear(x, w, bias), min_seconds / 4, 50)
        out[f"fc2_shaped_b{batch}_gflops"] = fc2 / 1e9
    return out


def sequence(batch: int, points: int, steps: int, seed: int):
    seq = random_sequence(batch=batch, steps=steps, n_points=points, seed=seed, missed_probability=0.0)
    seq[keys.MEASUREMENT_MASK].fill_(True)  # every point real: the full cost of P updates
    return seq


def bench(batches, points_list, steps: int, min_seconds: float, reference_style: bool = True) -> list[dict]:
    torch.manual_seed(0)
    knet = KalmanNet(validate=False)
    knet_torch = KalmanNet(validate=False, native=False)  # the same weights, the torch path
    knet_torch.load_state_dict(knet.state_dict())
    optimiser = torch.optim.Adam(knet.parameters(), lr=1e-4)
    optimiser_torch = torch.optim.Adam(knet_torch.parameters(), lr=1e-4)
    per_update = network_flops_per_update(knet)
    rows = []
    for points in points_list:
        for batch in batches:
            seq = sequence(batch, points, steps, seed=batch + points)

            def train(model=knet, optimiser=optimiser):
                # A state loss needs no covariances (run_sequence(covariances=False)).
                out = model.run_sequence(seq, covariances=False)
                loss = distance_weighted_position_mse(out[keys.POSTERIOR_STATE], seq[keys.TARGET_STATE], seq[keys.TARGET_RANGE])
                loss.backward()
                optimiser.step()
                optimiser.zero_grad(set_to_none=True)

            def train_torch():
                train(knet_torch, optimiser_torch)

            def infer():
                with torch.inference_mode():
                    knet.run_sequence(seq)

            def infer_states():  # what the covariance outputs cost: states and gains only
                with torch.inference_mode():
                    knet.run_sequence(seq, covariances=False)

            def infer_torch():
                with torch.inference_mode():
                    knet_torch.run_sequence(seq)

            if points == 1 and reference_style:
                ref_model = ReferenceStyleKalmanNet(knet.gain_network, knet.motion.transition(torch.tensor(0.1)))
                y = seq[keys.MEASUREMENT_Z][:, :, 0]
                target = seq[keys.TARGET_STATE].transpose(1, 2)

                def ref_train():
                    loss = torch.nn.functional.mse_loss(ref_model(y)[:, :2], target[:, :2])
                    loss.backward()
                    optimiser.step()
                    optimiser.zero_grad(set_to_none=True)

                def ref_infer():
                    with torch.inference_mode():
                        ref_model(y)

                reference_fns = {"train": ref_train, "infer": ref_infer}

            reference_seconds = {}
            modes = (("train", train), ("train_torch", train_torch), ("infer", infer), ("infer_states", infer_states),
                     ("infer_torch", infer_torch))
            for mode, fn in modes:
                seconds = timed(fn, min_seconds, 3)
                reference_mode = "train" if mode.startswith("train") else "infer"
                flops = (3 if reference_mode == "train" else 1) * per_update * batch * steps * points
                row = {
                    "mode": mode, "batch": batch, "points": points, "steps": steps,
                    "seconds_per_batch": seconds, "sequences_per_s": batch / seconds,
                    "updates_per_s": batch * steps * points / seconds, "gflops": flops / seconds / 1e9,
                }
                reference = REFERENCE.get((reference_mode, batch))
                if reference is not None:
                    row["reference_sequences_per_s"] = reference
                    row["ratio_vs_reference"] = row["sequences_per_s"] / reference
                    row["target_ratio"] = TARGET_RATIO[(reference_mode, batch)]
                if points == 1 and reference_style:
                    if reference_mode not in reference_seconds:  # once per configuration and mode
                        reference_seconds[reference_mode] = timed(reference_fns[reference_mode], min_seconds, 3)
                    row["reference_style_same_run_sequences_per_s"] = batch / reference_seconds[reference_mode]
                    row["ratio_vs_reference_style_same_run"] = row["sequences_per_s"] / row["reference_style_same_run_sequences_per_s"]
                rows.append(row)
                print(json.dumps(row), flush=True)
    return rows


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[32, 256],
                        help="batch sizes, sequences (default: 32 256)")
    parser.add_argument("--points", type=int, nargs="+", default=[1, 4], help="points per step (default: 1 4)")
    parser.add_argument("--steps", type=int, default=100, help="T, steps per sequence (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default: %(default)s)")
    parser.add_argument("--min-seconds", type=float, default=3.0,
                        help="s: measuring time per configuration (default: %(default)s)")
    parser.add_argument("--json", default=None, help="also write the results here (default: not written)")
    parser.add_argument("--no-reference-style", action="store_true", help="skip the same-run reference-style baseline")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    peak = matmul_peak(args.min_seconds)
    print(json.dumps(peak), flush=True)
    rows = bench(args.batches, args.points, args.steps, args.min_seconds, not args.no_reference_style)
    result = {
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "threads": torch.get_num_threads(),
                    "torch": torch.__version__, "native_kernel": library.available()},
        "peak": peak, "results": rows,
    }
    print("\nmatmul 2048³: %.0f GFLOP/s; FC2-shaped product b32/b256: %.0f/%.0f GFLOP/s; native kernel: %s" % (
        peak["matmul_2048_gflops"], peak["fc2_shaped_b32_gflops"], peak["fc2_shaped_b256_gflops"],
        "built" if library.available() else "unavailable (train and infer = torch path)"))
    print("mode          batch  P  seq/s  quoted-ref  ratio (target)  ref-style-same-run  ratio  GFLOP/s  %peak")
    for r in rows:
        ref = r.get("reference_sequences_per_s")
        # The quoted reference numbers are one point per step; with P points a step is P updates.
        ratio = f"{r['ratio_vs_reference']:5.2f}x ({r['target_ratio']:.0f}x)" if ref and r["points"] == 1 else "      -       "
        same = r.get("reference_style_same_run_sequences_per_s")
        same_txt = f"{same:10.0f}          {r['ratio_vs_reference_style_same_run']:4.2f}x" if same else "         -              -"
        pct = 100 * r["gflops"] / peak["matmul_2048_gflops"]
        print(f"{r['mode']:12s} {r['batch']:6d} {r['points']:2d} {r['sequences_per_s']:6.0f}  {ref or 0:9.0f}  {ratio}  {same_txt}  {r['gflops']:6.1f}  {pct:4.0f}%")
    if args.json:
        write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
