"""Reward service figures: prediction latency over zenoh, acquisition time, one training update.

    python bench/reward_service.py [--json PATH] [--requests 200] [--device auto|cpu|cuda|cuda:N] [--quick]

1. predict: a router and a real ``pbrl reward-service`` process (5 members, default hidden sizes,
   HalfCheetah-sized inputs: 17 obs + 6 action dims) serving a model it loads from its state dir;
   this process asks reward/predict for 10,000 (s,a) at a time. Goal: median <= 5 ms. This
   process also times a bare forward of the same sizes, written here in plain torch (one baddbmm
   per layer over stacked member weights, in-place activations; no input normalisation, no
   mean/std, no messages) on the same device, in rounds with the requests (a fifth of the
   requests back to back, then as many bare forwards, five times): ``predict_vs_bare`` = bare
   median / service median, goal >= 0.9 (the service adds at most about 10 % to the arithmetic).
2. acquisition over 1,000 candidate pairs of 50 steps (default ensemble of 3): cold (every
   candidate segment's member returns computed) and warm (returns cached, as the service keeps
   them between model versions), for each acquisition function. Goal: <= 50 ms.
3. one training update (default config: from scratch, 50 epochs, minibatch 64) on 1,000 labels.

Everything runs on ``--device`` (default auto: CUDA where torch sees it; the service gets it as
``reward_service.device``); ``device`` in the output says which. ``--quick`` is a smoke-test size
(20 requests, 100 candidate pairs, 100 labels for 3 epochs), not figures to quote.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path[:1] = [str(REPO)]  # the repository root, not bench/ (see bench/_common.py)

from bench._common import free_port, machine, report, wait_for_port  # noqa: E402
from pbrl import devices  # noqa: E402
from pbrl.bus import schema as S  # noqa: E402
from pbrl.bus.session import Bus  # noqa: E402
from pbrl.config import BusConfig  # noqa: E402
from pbrl.bus.loadgen import make_chunk  # noqa: E402
from pbrl.nets.reward import RewardEnsemble  # noqa: E402
from reward_service import acquisition as A  # noqa: E402
from reward_service.config import RewardServiceConfig  # noqa: E402
from reward_service.pool import SegmentPool  # noqa: E402
from reward_service.store import StateStore  # noqa: E402
from reward_service.training import PairData, fit, preference_probs, segment_inputs  # noqa: E402

OBS, ACT, H = 17, 6, 50
WARMUP = 10
ROUNDS = 5   # predict: rounds of service requests, then as many bare forwards


def timed(f, n: int) -> list[float]:
    """Seconds of each of ``n`` calls of f, back to back."""
    out = []
    for _ in range(n):
        t = time.perf_counter()
        f()
        out.append(time.perf_counter() - t)
    return out


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class BareForward:
    """The reference: a batched MLP of the model's sizes in plain torch (not pbrl's code), its
    weights [K, fan_in, fan_out] and biases [K, 1, fan_out] stacked over the K members."""

    def __init__(self, members: int, sizes: list[int], device: torch.device):
        g = torch.Generator().manual_seed(1)
        self.weights = [(torch.rand(members, i, o, generator=g) - 0.5).to(device) for i, o in zip(sizes, sizes[1:])]
        self.biases = [(torch.rand(members, 1, o, generator=g) - 0.5).to(device) for o in sizes[1:]]
        self.device = device

    @torch.inference_mode()
    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        h = x.expand(len(self.weights[0]), *x.shape)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = torch.baddbmm(b, h, w)
            if i < len(self.weights) - 1:
                torch.nn.functional.leaky_relu(h, 0.01, inplace=True)
        sync(self.device)
        return h.squeeze(-1)


def bench_predict(requests: int, device: torch.device, batch: int = 10_000) -> dict:
    cfg = RewardServiceConfig()
    model = RewardEnsemble(OBS, ACT, 5, cfg.hidden_sizes, generator=torch.Generator().manual_seed(0))
    model.version = 1
    tmp = Path(tempfile.mkdtemp(prefix="pbrl-bench-reward-"))
    store = StateStore(tmp / "state")
    store.save_model(S.encode(model.to_snapshot()))
    store.close()
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run = f"bench{os.getpid()}"
    started = []

    def start(*cmd):
        p = subprocess.Popen([sys.executable, "-m", "pbrl.cli", *cmd], stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, start_new_session=True, text=True, cwd=REPO)
        started.append(p)
        return p

    try:
        start("router", "--listen", endpoint)
        wait_for_port(port)
        service = start("reward-service", "--run", run, "--connect", endpoint, "--state-dir", str(tmp / "state"),
                        "--set", "ensemble_size=5", "--set", f"device={device}")
        for line in service.stdout:
            if "ready" in line:
                served_on = line.rsplit("device ", 1)[-1].strip()
                break
        else:
            raise RuntimeError(f"the reward service exited with {service.wait()} before it was ready")
        rng = np.random.default_rng(0)
        request = S.RewardPredictRequest()
        S.pack(rng.standard_normal((batch, OBS), dtype=np.float32), request.obs)
        S.pack(rng.uniform(-1, 1, (batch, ACT)).astype(np.float32), request.action)
        bare = BareForward(5, [OBS + ACT, *cfg.hidden_sizes, 1], device)
        x = torch.from_numpy(np.concatenate([S.unpack(request.obs), S.unpack(request.action)], 1)).to(device)
        with Bus(BusConfig(connect=[endpoint]), run, role="bench", process_id="bench") as bus:
            def ask():
                [reply] = bus.query(bus.topics.reward_predict, S.RewardPredictReply, request, timeout=10)
                assert not reply.msg.error, reply.msg.error
                return reply

            for _ in range(WARMUP):
                reply, _ = ask(), bare(x)
            times, bare_times = [], []
            per_round = max(1, requests // ROUNDS)
            for _ in range(ROUNDS):   # rounds of each, back to back: both see the machine as it is
                times += timed(ask, per_round)
                bare_times += timed(lambda: bare(x), per_round)
        assert S.unpack(reply.msg.member_reward).shape == (5, batch)
    finally:
        for p in started:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
                p.wait(10)
    ms = np.array(times) * 1e3
    bare_ms = float(np.median(bare_times)) * 1e3
    obs, act = S.unpack(request.obs), S.unpack(request.action)
    model.to(device)
    compute = []
    for _ in range(max(20, requests // 10)):  # the same model in this process: the part that is not transport
        t = time.perf_counter()
        model.predict(obs, act)
        compute.append((time.perf_counter() - t) * 1e3)
    return {"device": served_on, "predict_batch": batch, "predict_members": 5, "predict_requests": requests,
            "predict_median_ms": round(float(np.median(ms)), 2),
            "predict_p90_ms": round(float(np.percentile(ms, 90)), 2),
            "predict_compute_only_median_ms": round(statistics.median(compute), 2),
            "predict_bare_forward_median_ms": round(bare_ms, 2),
            "predict_vs_bare": round(bare_ms / float(np.median(ms)), 3),
            "predict_vs_bare_goal": 0.9,
            "predict_goal_ms": 5}


def filled_pool(segments: int) -> SegmentPool:
    rng = np.random.default_rng(1)
    pool = SegmentPool(H, segments)
    steps = 200
    for i in range(segments * H // steps):
        pool.add_chunk(make_chunk(steps, rng, OBS, ACT, episode=i // 5, first_step=(i % 5) * steps), "actor-0")
    return pool


def bench_acquisition(device: torch.device, pairs: int = 1000, m: int = 10, repeats: int = 5) -> dict:
    cfg = RewardServiceConfig()
    pool = filled_pool(2 * pairs)
    model = RewardEnsemble(OBS, ACT, cfg.ensemble_size, cfg.hidden_sizes,
                           generator=torch.Generator().manual_seed(0)).to(device)
    rng = np.random.default_rng(2)

    def score(obs, act):
        with torch.no_grad():
            x = torch.from_numpy(segment_inputs(obs, act, False)).to(device)
            return model.segment_returns(x).cpu().numpy()

    def once(name: str, key) -> float:
        t = time.perf_counter()
        left, right = pool.draw_pairs(pairs, rng)
        if name == "kcenter":
            f = np.concatenate([segment_inputs(pool.arrays(s, "obs"), pool.arrays(s, "action"), False).reshape(pairs, -1)
                                for s in (left, right)], axis=1)
            A.select(name, m, rng, features=(f - f.mean(0)) / (f.std(0) + 1e-6))
        else:
            r = pool.member_returns(np.concatenate([left, right]), score, key)
            A.select(name, m, rng, p=preference_probs(r[:, :pairs] - r[:, pairs:]), n=pairs)
        return (time.perf_counter() - t) * 1e3

    out = {"acquisition_pairs": pairs, "acquisition_steps": H, "acquisition_members": cfg.ensemble_size,
           "acquisition_size": m}
    cold = [once("bald", ("cold", i)) for i in range(repeats)]
    out["acquisition_bald_cold_ms"] = round(statistics.median(cold), 2)
    pool.member_returns(pool.recent_sids(), score, "warm")
    for name in ("uniform", "disagreement", "entropy", "bald", "variation_ratio", "batchbald"):
        out[f"acquisition_{name}_warm_ms"] = round(statistics.median(once(name, "warm") for _ in range(repeats)), 2)
    out["acquisition_kcenter_ms"] = round(statistics.median(once("kcenter", None) for _ in range(repeats)), 2)
    out["acquisition_goal_ms"] = 50
    return out


def bench_training(device: torch.device, labels: int = 1000, epochs: int = 50) -> dict:
    cfg = RewardServiceConfig(device=str(device), epochs=epochs)
    rng = np.random.default_rng(3)
    w = rng.standard_normal(OBS)
    segs = rng.standard_normal((2 * labels, H, OBS + ACT)).astype(np.float32)
    ret = (segs[..., :OBS] @ w).sum(-1)
    data = PairData(segs[:labels], segs[labels:], (ret[:labels] > ret[labels:]).astype(np.float32),
                    rng.random(labels) < cfg.heldout_fraction)
    model = RewardEnsemble(OBS, ACT, cfg.ensemble_size, cfg.hidden_sizes)
    fit(model, PairData(data.left[:64], data.right[:64], data.y[:64], np.zeros(64, bool)),
        RewardServiceConfig(epochs=1, device=str(device)), rng)  # first-call costs (lazy imports) are not the update
    result = fit(model, data, cfg, rng)
    return {"train_labels": labels, "train_members": cfg.ensemble_size, "train_hidden": cfg.hidden_sizes,
            "train_epochs": result.epochs, "train_update_s": round(result.seconds, 2),
            "train_epoch_ms": round(result.seconds / result.epochs * 1e3, 1),
            "train_heldout_accuracy": round(result.heldout_accuracy, 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", help="write the figures to this file")
    parser.add_argument("--requests", type=int, help="timed predict requests (default 200; --quick 20)")
    parser.add_argument("--device", default="auto", help="auto (CUDA if torch sees one), cpu, cuda or cuda:N")
    parser.add_argument("--quick", action="store_true", help="a smoke-test size: 20 requests, 100 candidate "
                                                             "pairs, 100 labels for 3 epochs")
    args = parser.parse_args()
    device = devices.resolve(args.device, "--device")
    torch.set_num_threads(1)
    requests = args.requests or (20 if args.quick else 200)
    sizes = ({"pairs": 100, "repeats": 2}, {"labels": 100, "epochs": 3}) if args.quick else ({}, {})
    result = {**bench_predict(requests, device), **bench_acquisition(device, **sizes[0]),
              **bench_training(device, **sizes[1]), "quick": args.quick, "torch_threads": 1,
              "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
              "machine": machine()}
    report(result, args.json)


if __name__ == "__main__":
    main()
