"""The reward side's ``device`` setting and its evaluation path: the named device is refused when
this machine lacks it, ``auto`` is the CPU on a machine without CUDA, and the fast no-gradient
forward computes what a plain loop over the members computes. The CUDA cases run where torch
sees a GPU and are skipped elsewhere."""

from __future__ import annotations

import base64
import threading
import time
import zlib

import numpy as np
import pytest
import torch

from pbrl import devices
from pbrl.bus import schema as S
from pbrl.bus.session import Bus
from pbrl.config import BusConfig, ConfigError, from_dict
from pbrl.bus.loadgen import make_chunk
from pbrl.bus.ports import free_port
from pbrl.nets.reward import LEAKY_SLOPE, RewardEnsemble
from reward_service.config import RewardServiceConfig
from reward_service.service import RewardService
from reward_service.store import StateStore
from reward_service.fit_methods.rime import WarmStartData
from reward_service.fit_methods.surf import UnlabelledSegments
from reward_service.training import BackgroundFit, PairData, fit

torch.set_num_threads(1)

CUDA = torch.cuda.is_available()
no_cuda = pytest.mark.skipif(CUDA, reason="this machine has CUDA")
needs_cuda = pytest.mark.skipif(not CUDA, reason="torch sees no CUDA device here")
HERE = ["cpu", "auto"] + (["cuda"] if CUDA else [])


def loop_forward(model: RewardEnsemble, x: torch.Tensor) -> torch.Tensor:
    """The ensemble's raw rewards [K, M] of inputs x [M, D], one member and one layer at a time."""
    xn = (x - model.in_mean) / model.in_std
    out = []
    for k in range(model.members):
        h = xn
        for i, (w, b) in enumerate(zip(model.weights, model.biases)):
            h = h @ w[k] + b[k, 0]
            if i < len(model.weights) - 1:
                h = torch.nn.functional.leaky_relu(h, LEAKY_SLOPE)
        out.append(h[:, 0])
    return torch.stack(out)


# ---------------------------------------------------------------- the setting


def test_a_device_name_pbrl_does_not_take_is_refused_by_name():
    for bad in ("gpu", "cuda:", "cuda:x", "CPU", ""):
        with pytest.raises(ConfigError, match=r"reward_service\.device .* must be auto, cpu, cuda or cuda:N"):
            RewardServiceConfig(device=bad)
    with pytest.raises(ConfigError, match=r"reward_service\.device 'gpu' must be"):
        from_dict(RewardServiceConfig, {"device": "gpu"}, "reward_service")
    assert RewardServiceConfig().device == "auto"
    assert from_dict(RewardServiceConfig, {"device": "cuda:1"}, "reward_service").device == "cuda:1"  # checked when used


@no_cuda
def test_without_cuda_auto_is_the_cpu_and_cuda_is_refused_with_the_reason():
    assert devices.resolve("auto") == torch.device("cpu")
    for name in ("cuda", "cuda:0"):
        with pytest.raises(ConfigError, match=f"reward_service.device '{name}': torch sees no CUDA device"):
            devices.resolve(RewardServiceConfig(device=name).device, "reward_service.device")
    cfg = RewardServiceConfig(device="cuda", epochs=1)
    data = PairData(*np.zeros((2, 4, 3, 5), np.float32), np.ones(4, np.float32), np.zeros(4, bool))
    with pytest.raises(ConfigError, match="torch sees no CUDA device"):
        fit(RewardEnsemble(4, 1, 2, [4]), data, cfg, np.random.default_rng(0))


# ---------------------------------------------------------------- the forward


@pytest.mark.parametrize("hidden,state_only", [([64, 64], False), ([], False), ([8], True), ([16, 8, 4], False)])
def test_the_evaluation_path_computes_what_a_loop_over_the_members_computes(hidden, state_only):
    gen = torch.Generator().manual_seed(11)
    model = RewardEnsemble(7, 0 if state_only else 3, 5, hidden, state_only, generator=gen)
    model.set_input_normaliser(torch.randn(300, model.input_dim, generator=gen) * 4 + 2)
    model.norm_mean, model.norm_std = 0.3, 1.7
    for rows in (0, 1, 1023, 1024, 2500):       # one block, a block exactly, blocks and a tail
        obs = torch.randn(rows, 7, generator=gen) * 3
        act = None if state_only else torch.randn(rows, 3, generator=gen)
        x = model.inputs(obs, act)
        ref = loop_forward(model, x).detach()
        with torch.no_grad():
            fast = model.raw(x)
        torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(model.raw(x).detach(), ref, rtol=1e-5, atol=1e-5)   # the training path
        members, mean, std = model.predict(obs.numpy(), None if act is None else act.numpy())
        want = (ref - 0.3) / 1.7
        torch.testing.assert_close(members, want, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(mean, want.mean(0), rtol=1e-5, atol=1e-5)
        if rows:
            torch.testing.assert_close(std, want.std(0, unbiased=False), rtol=1e-4, atol=1e-5)
    # per-member inputs [K, M, D] (training's minibatches) take the stacked path, also without gradients
    xk = torch.randn(5, 40, model.input_dim, generator=gen)
    with torch.no_grad():
        per = model.raw(xk)
    for k in range(5):
        torch.testing.assert_close(per[k], loop_forward(model, xk[k])[k].detach(), rtol=1e-5, atol=1e-5)


def test_repeated_and_concurrent_evaluations_do_not_share_their_intermediates():
    model = RewardEnsemble(6, 2, 3, [32, 32], generator=torch.Generator().manual_seed(2))
    rng = np.random.default_rng(3)
    batches = [(rng.standard_normal((n, 6), dtype=np.float32), rng.standard_normal((n, 2), dtype=np.float32))
               for n in (3000, 10, 2048, 5000)]
    want = [loop_forward(model, model.inputs(o, a)).detach() for o, a in batches]
    got: dict[int, list] = {}

    def run(worker: int) -> None:
        got[worker] = [model.predict(o, a)[0] for _ in range(5) for o, a in batches]

    threads = [threading.Thread(target=run, args=(w,)) for w in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for results in got.values():
        for i, members in enumerate(results):
            torch.testing.assert_close(members, want[i % len(batches)], rtol=1e-5, atol=1e-5)
    again = RewardEnsemble.from_snapshot(model.to_snapshot())   # copies carry no workspace
    assert again._workspace is None
    import copy

    assert copy.deepcopy(model)._workspace is None


# A snapshot written by pbrl before the evaluation path changed (2 members of hidden [4, 3] on 3 obs
# + 2 action dims, input normaliser and output normaliser set) and what it predicted then.
LEGACY_SNAPSHOT = (
    "eNpNUH9IE2EYvmv+HP1hQ2peJcdl4UqXU8mV2+uS/hBTVophlq2bO/XwdpvecolWKtYkQsvox4hAksIoMzBKXPdpGWEITkrNIGRpkIRlPyHKUTd/"
    "9sHL97zP9zzv8/LJN8iVdnMFp85hnHSFJdtmYbhcnrYLpTZHBB4RRJzGqym6yGGysFZqF5kYRwY6tpJ2sDZeIiiOocuqTBUMd4yS3kpZi4UJ8IeS"
    "48ikQokpY3lLQGfl7CaGFxirmWMCSquEmAphcabNLCwmJEmd4KAdjMnGc1USUUxzAnOCUslDWd5kZWheES2X6YqTFXgwEYlhsQYMS5BKK5VBqgwD"
    "FSsPkaSCw/K/MscVapjz+9O88d/T9jtn52/Kg8vDnQxbUuoQ1AmKDnxBLlsVHES04hO6K3BLewcJ7h4or2+BJnMfFDR1ovH7btQ+fRA4cRTxxkk4"
    "8OOp/lkzp5/z9iPsyxogZ/bAXeMFvUr/Fupc4YDCB5GrqA/O1qwHpbMA/cx9ifyuekh1vwGP24NqUgZ0jqwYcKfno7qSAbH8/VV0uzYfFfYOo73D"
    "qsdt/S5o8xyBqqjX0KV8gf6aaVGYnQCqamV5jYJb2j1IRhzFKh9Cnw9DYR+8QO7cLvq2vhIP159ExdmNwMUaAcZuwJy7DR3f2Iiy0r+Bel0TKsBa"
    "0AN/GOqu3oyio+6hj++GwJ5h0Z+3sjA+KcKWqZtIZ+2HBqhFlGYlOlERsxQtwwnlqCwPdTesFckdmeiKN15MeN4s/vl8HSitPMzM0gIT+Om4JQce"
    "RJDk70v6oU04Sk4ZQvlEHpwb6YDL1x7BVGcvtBq79FTCslOzkoXLCGV7aJs45nkCZ0Jm4FePD+pTLwL/9RNQ5LIjURG57MCJsEz1IGybGEEqbP74"
    "0jQLADNoV+9eQNNp/lP70nOy/gHcYSA9"
)
LEGACY_MEMBERS = [[-0.10286527872085571, -0.10312402248382568, -0.10344438254833221, -0.10358187556266785],
                  [-0.1373758763074875, -0.1901399940252304, -0.25404250621795654, -0.2811845541000366]]


def test_a_snapshot_written_before_the_change_loads_and_predicts_as_it_did():
    msg = S.decode(zlib.decompress(base64.b64decode(LEGACY_SNAPSHOT)), S.RewardModelSnapshot)
    model = RewardEnsemble.from_snapshot(msg)
    assert (model.members, model.hidden, model.version, model.num_labels) == (2, [4, 3], 4, 12)
    obs = (np.arange(12, dtype=np.float32).reshape(4, 3) - 5) / 3
    act = np.array([[0.5, -1], [1, 0], [-0.25, 0.75], [0, 0]], np.float32)
    members, _, _ = model.predict(obs, act)
    np.testing.assert_allclose(members.numpy(), LEGACY_MEMBERS, rtol=1e-5, atol=1e-6)
    assert S.encode(model.to_snapshot()) == S.encode(msg)   # written back, the same bytes


@pytest.mark.parametrize("device", HERE)
def test_snapshots_are_cpu_tensors_and_results_come_back_where_the_inputs_were(device):
    where = devices.resolve(device)
    model = RewardEnsemble(5, 2, 3, [16], generator=torch.Generator().manual_seed(4))
    model.set_input_normaliser(torch.randn(50, 7))
    on = RewardEnsemble.from_snapshot(model.to_snapshot(), where)
    assert on.device.type == where.type
    obs, act = np.random.default_rng(1).standard_normal((2, 100, 5)).astype(np.float32)[0], np.ones((100, 2), np.float32)
    members, mean, std = on.predict(obs, act)              # numpy in: CPU out, for messages
    assert members.device.type == mean.device.type == std.device.type == "cpu"
    torch.testing.assert_close(members, model.predict(obs, act)[0], rtol=1e-5, atol=1e-5)
    if where.type == "cuda":                               # device tensors in: device tensors out
        assert on.predict(torch.from_numpy(obs).to(where), torch.from_numpy(act).to(where))[0].is_cuda
    back = RewardEnsemble.from_snapshot(S.decode(S.encode(on.to_snapshot()), S.RewardModelSnapshot))
    assert back.device.type == "cpu"
    torch.testing.assert_close(back.predict(obs, act)[0], members)


# ---------------------------------------------------------------- training and serving


def pairs(n: int, rng: np.random.Generator, dim: int = 6, horizon: int = 20) -> PairData:
    segs = rng.standard_normal((2 * n, horizon, dim)).astype(np.float32)
    ret = segs[..., 0].sum(-1)
    return PairData(segs[:n], segs[n:], (ret[:n] > ret[n:]).astype(np.float32), rng.random(n) < 0.2)


@pytest.mark.parametrize("device", HERE)
def test_a_fit_with_every_option_runs_on_the_named_device(device):
    rng = np.random.default_rng(5)
    data = pairs(60, rng)
    cfg = RewardServiceConfig(device=device, epochs=4, hidden_sizes=[16, 16], crop_min=5, crop_max=15,
                              surf=True, rime=True, early_stopping_patience=2, rime_warm_start_steps=3,
                              rime_warm_start_k=2, norm_samples=200)
    steps = rng.standard_normal((200, 6)).astype(np.float32)
    warm = WarmStartData(steps, steps[:, :5], rng.standard_normal((200, 5)).astype(np.float32))
    unlabelled = rng.standard_normal((40, 20, 6)).astype(np.float32)
    model = RewardEnsemble(5, 1, 3, [16, 16], generator=torch.Generator().manual_seed(0))
    result = fit(model, data, cfg, rng, {"surf": UnlabelledSegments(unlabelled, rng.standard_normal(40)),
                                         "rime_warm_start": warm})
    assert result.model.device.type == devices.resolve(device).type
    assert np.isfinite(result.train_loss) and 0 <= result.heldout_accuracy <= 1
    assert result.metrics_of("rime").status is not None and "rime_warm_start" in result.method_metrics
    snapshot = result.model.to_snapshot()
    assert RewardEnsemble.from_snapshot(snapshot).device.type == "cpu"


def test_auto_and_cpu_fit_alike_here():
    if CUDA:
        pytest.skip("auto is CUDA on this machine")
    data = pairs(40, np.random.default_rng(6))
    model = RewardEnsemble(5, 1, 3, [16], generator=torch.Generator().manual_seed(0))
    got = [fit(model, data, RewardServiceConfig(device=d, epochs=3, hidden_sizes=[16]), np.random.default_rng(7))
           for d in ("cpu", "auto")]
    assert got[0].train_loss == got[1].train_loss
    for a, b in zip(got[0].model.state_dict().values(), got[1].model.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("device", HERE)
def test_the_service_serves_scores_and_trains_on_the_named_device(tmp_path, run_id, device):
    where = devices.resolve(device)
    model = RewardEnsemble(17, 6, 3, [32, 32], generator=torch.Generator().manual_seed(0))
    model.version = 3
    store = StateStore(tmp_path / "state")
    store.save_model(S.encode(model.to_snapshot()))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = Bus(BusConfig(mode="peer", connect=[], listen=[endpoint]), run_id, role="reward-service",
              process_id="reward")
    client = Bus(BusConfig(mode="peer", connect=[endpoint], listen=[]), run_id, role="bench", process_id="client")
    try:
        cfg = RewardServiceConfig(device=device, segment_length=20, hidden_sizes=[32, 32], epochs=2)
        service = RewardService(cfg, bus, store)
        assert service.device == where and service.model.device.type == where.type
        rng = np.random.default_rng(8)
        for episode in range(4):
            service.pool.add_chunk(make_chunk(100, rng, episode=episode), "actor-0")
        assert len(service.acquire(4)) == 4                 # disagreement: candidates scored on the device
        obs, act = rng.standard_normal((300, 17), dtype=np.float32), rng.uniform(-1, 1, (300, 6)).astype(np.float32)
        request = S.RewardPredictRequest()
        S.pack(obs, request.obs)
        S.pack(act, request.action)
        replies: list = []
        asker = threading.Thread(target=lambda: replies.extend(
            client.query(client.topics.reward_predict, S.RewardPredictReply, request, timeout=10)))
        time.sleep(0.3)
        asker.start()
        deadline = time.monotonic() + 30
        while asker.is_alive():
            assert time.monotonic() < deadline, "no reply to reward/predict"
            service.tick()
            time.sleep(0.001)
        [reply] = [r.msg for r in replies]
        assert reply.error == "" and reply.model_version == 3
        np.testing.assert_allclose(S.unpack(reply.member_reward), model.predict(obs, act)[0].numpy(),
                                   rtol=1e-5, atol=1e-5)
        fitting = BackgroundFit(cfg)                       # the service's fit, on the device
        fitting.start(service.model, pairs(30, rng, dim=23), np.concatenate([obs, act], 1),
                      rng.standard_normal(300), seed=1, labels_seen=30)
        deadline = time.monotonic() + 60
        while (refit := fitting.collect()) is None:
            assert time.monotonic() < deadline, "the fit did not finish"
            time.sleep(0.05)
        assert refit.fit.model.device.type == where.type and np.isfinite(refit.fit.model.norm_std)
    finally:
        client.close()
        bus.close()
        store.close()


@pytest.mark.timeout(60)
@pytest.mark.parametrize("device", ["cpu", "auto"])
def test_the_service_process_starts_on_cpu_and_auto_and_says_which(procs, router, run_id, tmp_path, device):
    model = RewardEnsemble(4, 2, 3, [8], generator=torch.Generator().manual_seed(0))
    model.version = 1
    store = StateStore(tmp_path / "state")
    store.save_model(S.encode(model.to_snapshot()))
    store.close()
    proc = procs.pbrl("reward-service", "--run", run_id, "--connect", router, "--state-dir", str(tmp_path / "state"),
                      "--set", f"device={device}", name="reward")
    deadline = time.monotonic() + 45
    while "ready" not in procs.output(proc):
        assert proc.poll() is None, procs.output(proc)
        assert time.monotonic() < deadline, procs.output(proc)
        time.sleep(0.05)
    assert f"device {devices.resolve(device)}" in procs.output(proc)
    with Bus(BusConfig(connect=[router]), run_id, role="bench", process_id="client") as bus:
        request = S.RewardPredictRequest()
        S.pack(np.ones((5, 4), np.float32), request.obs)
        S.pack(np.zeros((5, 2), np.float32), request.action)
        deadline = time.monotonic() + 20
        while not (got := bus.query(bus.topics.reward_predict, S.RewardPredictReply, request, timeout=2)):
            assert time.monotonic() < deadline, "no reply"
        np.testing.assert_allclose(S.unpack(got[0].msg.member_reward),
                                   model.predict(np.ones((5, 4), np.float32), np.zeros((5, 2), np.float32))[0].numpy(),
                                   rtol=1e-5, atol=1e-6)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("device,says", [("gpu", "reward_service.device 'gpu' must be auto, cpu, cuda or cuda:N"),
                                         pytest.param("cuda", "reward_service.device 'cuda': torch sees no CUDA device",
                                                      marks=no_cuda),
                                         ("cuda:99", "reward_service.device 'cuda:99': ")])
def test_a_service_asked_for_a_device_it_cannot_use_stops_with_the_reason(procs, run_id, tmp_path, device, says):
    proc = procs.pbrl("reward-service", "--run", run_id, "--state-dir", str(tmp_path), "--set", f"device={device}")
    assert procs.wait(proc, 45) == 2
    assert says in procs.output(proc)
