"""Out-of-tree code through ``reward_service.extensions``: an acquisition function and a reward-fit
method, each one file written here, run by the real reward service over a real zenoh router; an
entry that cannot be imported is a ConfigError naming it."""

from __future__ import annotations

import json
import re
import textwrap
import time

import numpy as np
import pytest
import torch

from pbrl.bus import schema as S
from pbrl.config import ConfigError
from pbrl.nets.reward import RewardEnsemble
from reward_service.config import RewardServiceConfig
from test_reward_service import ACT, EPISODE, OBS, Client, episode_chunks, start_service

torch.set_num_threads(1)

SEGMENT = 32   # test_reward_service.SMALL's segment_length: an episode is 4 segments

CONFIDENT_FIRST = '''
"""Toy acquisition: the reverse of uncertainty, the pairs the members' mean is surest of first."""
import numpy as np

from reward_service.acquisition import register_score


@register_score("{name}")
def confident_first(p):
    return np.abs(p.mean(axis=0) - 0.5)
'''

COUNT_EPOCHS = '''
"""Toy fit method: counts the epochs a fit trains and reports them as a metric."""
import math
from dataclasses import dataclass

from reward_service.fit_methods import FitMethod, register


@dataclass
class Settings:
    pass


@dataclass
class EpochCount:
    epochs: float = math.nan

    def published(self):
        return {"toy_fit/epochs": self.epochs}


@register("count_epochs")
class CountEpochs(FitMethod):
    Config = Settings
    Metrics = EpochCount
    epochs = 0

    def epoch_labels(self, net, epoch, target, weight):
        self.epochs += 1
        return target, weight

    def metrics(self):
        return EpochCount(float(self.epochs))
'''


def write(path, text: str) -> str:
    path.write_text(textwrap.dedent(text))
    return str(path)


def feed(client: Client, episodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Publish ``episodes`` episodes; returns their segments as the pool cuts them, obs [n, H, OBS]
    and act [n, H, ACT]."""
    rng = np.random.default_rng(1)
    obs, act = [], []
    for e in range(episodes):
        chunks = episode_chunks(rng, e)
        for c in chunks:
            client.traj.put(c)
        obs.append(np.concatenate([S.unpack(c.obs) for c in chunks]).reshape(EPISODE // SEGMENT, SEGMENT, OBS))
        act.append(np.concatenate([S.unpack(c.action) for c in chunks]).reshape(EPISODE // SEGMENT, SEGMENT, ACT))
    return np.concatenate(obs), np.concatenate(act)


def mean_probability(model: RewardEnsemble, left_obs, left_act, right_obs, right_act) -> np.ndarray:
    """p̄ = mean_k P̂_k[left ≻ right] of pairs [n, H, ...], computed here from the published model."""
    with torch.no_grad():
        r_left = model.segment_returns(model.inputs(left_obs, left_act, lead=2)).double()
        r_right = model.segment_returns(model.inputs(right_obs, right_act, lead=2)).double()
    return torch.sigmoid(r_left - r_right).mean(0).numpy()


@pytest.mark.timeout(150)
def test_an_acquisition_function_in_one_file_chooses_the_services_queries(procs, router, run_id, tmp_path):
    toy = write(tmp_path / "confident_first.py", CONFIDENT_FIRST.format(name="confident_first"))
    client = Client(router, run_id)
    try:
        models = client.bus.subscribe(client.bus.topics.reward_model, S.RewardModelSnapshot, capacity=64)
        start_service(procs, router, run_id, tmp_path / "state", f"extensions={json.dumps([toy])}",
                      "acquisition=confident_first", "acquisition_size=2", "oversampling=20")
        seg_obs, seg_act = feed(client, 10)
        queries = []
        while sum(q.model_version >= 1 for q in queries) < 6:
            q = client.pull_wait()
            queries.append(q)
            assert client.answer(q.query_id, query=q).accepted
        snapshots = {}
        deadline = time.monotonic() + 30
        while not {q.model_version for q in queries} - {0} <= set(snapshots):
            assert time.monotonic() < deadline, f"versions {sorted(snapshots)} published"
            got = models.get(timeout=1)
            if got is not None:
                snapshots[got.msg.version] = got.msg
    finally:
        client.close()

    assert queries[0].model_version == 0 and queries[0].acquisition == "uniform"   # no model yet
    rng = np.random.default_rng(2)
    checked = 0
    for q in queries:
        if q.model_version == 0:
            continue
        assert q.acquisition == "confident_first"
        model = RewardEnsemble.from_snapshot(snapshots[q.model_version])
        pair = [S.unpack(s.obs)[None] for s in (q.left, q.right)], [S.unpack(s.action)[None] for s in (q.left, q.right)]
        p = mean_probability(model, pair[0][0], pair[1][0], pair[0][1], pair[1][1])
        # the score the service recorded is the toy function's, of this model's members
        assert q.score == pytest.approx(abs(p[0] - 0.5), abs=1e-4), (q.query_id, q.model_version)
        # and the pair is among the pool's surest: the second best of 40 random candidates is above
        # the median of random pairs but with a chance of 41 in 2^40 (entropy would pick below it)
        i, j = rng.integers(0, len(seg_obs), (2, 2000))
        i, j = i[i != j], j[i != j]
        typical = np.median(np.abs(mean_probability(model, seg_obs[i], seg_act[i], seg_obs[j], seg_act[j]) - 0.5))
        assert q.score > typical, (q.query_id, q.score, typical)
        checked += 1
    assert checked >= 6


@pytest.mark.timeout(120)
def test_a_fit_method_in_one_file_runs_in_the_services_fits(procs, router, run_id, tmp_path):
    toy = write(tmp_path / "count_epochs.py", COUNT_EPOCHS)
    client = Client(router, run_id)
    try:
        metrics = client.bus.subscribe(client.bus.topics.metrics("reward-service"), S.Metrics, ring=True, capacity=4)
        start_service(procs, router, run_id, tmp_path / "state", f"extensions={json.dumps([toy])}",
                      "fit_methods={count_epochs: {}}", "acquisition_size=2", "epochs=12")
        feed(client, 4)
        for _ in range(2):
            q = client.pull_wait()
            assert client.answer(q.query_id, query=q).accepted
        seen = []
        deadline = time.monotonic() + 40
        while not seen or seen[-1]["model_version"] < 1:
            assert time.monotonic() < deadline, f"no metrics of a fitted model: {seen[-1:]}"
            got = metrics.get(timeout=1)
            if got is not None:
                seen.append(dict(got.msg.values))
    finally:
        client.close()
    assert np.isnan(seen[0]["toy_fit/epochs"])   # published before any fit: the method's default
    assert seen[-1]["toy_fit/epochs"] == seen[-1]["train_epochs"] == 12


def test_validation_sees_the_names_an_extension_registers(tmp_path):
    with pytest.raises(ConfigError, match="acquisition 'closest_reversed' is not one of uniform"):
        RewardServiceConfig(acquisition="closest_reversed")
    toy = write(tmp_path / "closest_reversed.py", CONFIDENT_FIRST.format(name="closest_reversed"))
    cfg = RewardServiceConfig(extensions=[toy], acquisition="closest_reversed")
    assert cfg.acquisition == "closest_reversed"
    assert RewardServiceConfig(extensions=[toy]).extensions == [toy]   # a second import: none


def test_an_extension_that_cannot_be_imported_is_named(tmp_path, procs, run_id):
    broken = write(tmp_path / "broken.py", 'raise RuntimeError("half-written")\n')
    cases = [("no_such_pbrl_extension", "could not be imported: ModuleNotFoundError"),
             (str(tmp_path / "absent.py"), "could not be imported: FileNotFoundError"),
             (broken, "could not be imported: RuntimeError: half-written"),
             ("", "is not a module name or a .py file")]
    for entry, why in cases:
        with pytest.raises(ConfigError, match=re.escape(f"reward_service.extensions: {entry!r} {why}")):
            RewardServiceConfig(extensions=[entry])
    with pytest.raises(ConfigError, match="must be a list"):
        RewardServiceConfig(extensions="no_such_pbrl_extension")
    proc = procs.pbrl("reward-service", "--run", run_id, "--state-dir", str(tmp_path / "state"),
                      "--set", "extensions=[no_such_pbrl_extension]")
    assert procs.wait(proc, 45) == 2
    assert "reward_service.extensions: 'no_such_pbrl_extension' could not be imported" in procs.output(proc)
