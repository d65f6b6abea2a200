"""ACT, VQ-BeT, Diffusion Policy as native chunked policies: masking, scaling, histories,
constraints, stateful queues, EMA, codebooks, export → load contract, correctness bars."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import CONTINUOUS, DISCRETE, run_python, tree_snapshot

import jumpstart_zoo as jz
from jumpstart_zoo.chunked.act import ACTModel
from jumpstart_zoo.chunked.base_models import model_sizes
from jumpstart_zoo.chunked.data import ChunkData, Normalizer
from jumpstart_zoo.chunked.train import train_chunked
from jumpstart_zoo.errors import UnknownAlgorithm
from jumpstart_zoo.train.hyperparameters import HyperparameterError
from jumpstart_zoo.train.pipeline import train_and_publish

EXE = str(Path(sys.executable).with_name("jumpstart-zoo"))
TINY = {"batch_size": 16, "model": {"dim_model": 32, "n_heads": 2, "dim_feedforward": 64,
                                    "n_encoder_layers": 1, "n_vae_encoder_layers": 1, "latent_dim": 8}}


def _data():
    obs = np.arange(10, dtype=np.float32)[:, None].repeat(3, 1)
    acts = np.arange(10, dtype=np.float32)[:, None]
    ends = np.array([4] * 4 + [10] * 6)  # episodes [0, 4) and [4, 10)
    return ChunkData(obs, acts, ends, Normalizer.fit(obs, acts), None, {})


def test_chunks_stay_inside_their_episode_and_mask_the_rest():
    data = _data()
    _, chunk, mask = data.at(np.array([2, 8]), 4, "zscore")
    raw = data.normalizer.unactions(chunk, "zscore")[..., 0]
    assert mask.tolist() == [[1, 1, 0, 0], [1, 1, 0, 0]]
    assert np.allclose(raw[0, :2], [2, 3]) and np.allclose(raw[1, :2], [8, 9])
    assert np.allclose(raw[0, 2:], 3)  # padded with the episode's last action, never 4 (next episode)


def test_observation_scaling_follows_the_model_and_travels_in_the_artifact(minari_dir):
    data = _data()
    norm = data.normalizer
    obs, _, _ = data.at(np.array([0, 9]), 2, "zscore", "minmax")
    assert np.allclose(obs, [[-1, -1, -1], [1, 1, 1]])  # the data's range maps onto [-1, 1]
    z, _, _ = data.at(np.array([0]), 2, "zscore")
    assert np.allclose(z, (0 - 4.5) / np.arange(10).std())
    # artifacts written before obs_min/obs_max were stored still load (and were z-scored)
    old = {k: v for k, v in norm.to_dict().items() if k not in ("obs_min", "obs_max")}
    assert np.allclose(Normalizer.from_dict(old).obs(np.zeros((1, 3))), norm.obs(np.zeros((1, 3))))
    with pytest.raises(ValueError, match="no observation range"):
        Normalizer.from_dict(old).obs(np.zeros((1, 3)), "minmax")
    small = {"batch_size": 16, "model": {"down_dims": [16, 32], "step_embed_dim": 16}}
    hp = {"chunk_size": 8, "action_horizon": 1, "diffusion_steps": 50, "inference_steps": 20}
    bc = train_chunked("diffusion", CONTINUOUS, n_steps=1, hyperparameters=hp, fixed=small).algo.backend_config
    assert bc["obs_mode"] == "minmax" and len(bc["normalizer"]["obs_min"]) == bc["obs_dim"]
    act = train_chunked("act", CONTINUOUS, n_steps=1, fixed=TINY).algo.backend_config
    assert act["obs_mode"] == "zscore"


def test_observation_histories_stay_in_their_episode_in_training_and_inference(minari_dir, tmp_path):
    data = _data()
    obs, _, _ = data.at(np.array([0, 5, 9]), 2, "zscore", "zscore", obs_steps=3)
    raw = obs[..., 0] * data.normalizer.obs_std[0] + data.normalizer.obs_mean[0]
    assert np.allclose(raw, [[0, 0, 0], [4, 4, 5], [7, 8, 9]])  # never step 3 of the previous episode
    small = {"batch_size": 16, "model": "small"}
    pid, _ = train_and_publish("vqbet", CONTINUOUS, hyperparameters={"chunk_size": 2, "action_horizon": 1},
                               d3rlpy_kwargs=small, steps=4, evaluate=False, zoo=tmp_path / "z", trial=0)
    policy = jz.load(pid, zoo=tmp_path / "z")
    assert policy.obs_steps == 3 and policy.model.obs_steps == 3
    seen = []
    plan = policy._plan
    policy._plan = lambda x: (seen.append(x.copy()), plan(x))[1]
    steps = [np.full((2, 4), float(k), dtype=np.float32) for k in range(4)]
    policy.reset()
    for k, o in enumerate(steps):
        if k == 2:
            policy.reset(np.array([True, False]))  # row 0's episode ends
        policy.act(o)
    norm = [policy.normalizer.obs(o, policy.obs_mode)[0] for o in steps]  # VQ-BeT: min-max
    assert np.allclose(seen[0][0], [norm[0]] * 3)  # an episode starts with its first observation repeated
    assert np.allclose(seen[1][1], [norm[0], norm[0], norm[1]])
    assert np.allclose(seen[2][0], [norm[2]] * 3)  # row 0 after its reset
    assert np.allclose(seen[3][1], [norm[1], norm[2], norm[3]])
    assert policy.act(steps[0]).shape == (2, 1)


def test_masked_steps_do_not_reach_the_loss():
    torch.manual_seed(0)
    model = ACTModel(3, 2, 4, **model_sizes("act", "small")).eval()  # eval: no dropout, so two calls are comparable
    obs, chunk = torch.randn(5, 3), torch.randn(5, 4, 2)
    mask = torch.tensor([[1, 1, 0, 0]] * 5, dtype=torch.float32)
    garbage = chunk.clone()
    garbage[:, 2:] = 1e3
    torch.manual_seed(1)
    a, _ = model.loss(obs, chunk, mask, {"kl_weight": 10.0})
    torch.manual_seed(1)
    b, _ = model.loss(obs, garbage, mask, {"kl_weight": 10.0})
    assert torch.allclose(a, b)
    torch.manual_seed(1)
    c, _ = model.loss(obs, garbage, torch.ones(5, 4), {"kl_weight": 10.0})
    assert c > a * 10  # unmasked, the padding would dominate


def test_chunking_is_clamped_as_the_study_and_bad_datasets_are_refused(minari_dir, tmp_path):
    run = train_chunked("act", CONTINUOUS, n_steps=1, hyperparameters={"chunk_size": 2, "action_horizon": 4},
                        fixed=TINY)
    assert run.algo.backend_config["action_horizon"] == 2 and run.hyperparameters["action_horizon"] == 2
    assert run.extra["clamped"] == {"action_horizon": {"requested": 4, "used": 2}}
    assert "clamped" not in train_chunked("act", CONTINUOUS, n_steps=1, fixed=TINY).extra
    with pytest.raises(UnknownAlgorithm, match="no discrete-action search space for .act."):
        train_chunked("act", DISCRETE, n_steps=1)
    with pytest.raises(HyperparameterError, match="kl_weight"):
        train_chunked("act", CONTINUOUS, n_steps=1, hyperparameters={"kl_weight": 50.0})
    zoo = tmp_path / "zoo"
    r = subprocess.run([EXE, "train", "-a", "act", "-d", CONTINUOUS, "--steps", "2", "--zoo", str(zoo),
                        "--trial-params", '{"chunk_size": 2, "action_horizon": 4, "kl_weight": 50}'],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "kl_weight" in r.stderr
    assert not zoo.exists() or tree_snapshot(zoo) == {}


def test_queue_replans_every_horizon_and_resets_per_row(minari_dir, tmp_path):
    pid, _ = train_and_publish("act", CONTINUOUS, hyperparameters={"chunk_size": 8, "action_horizon": 4},
                               d3rlpy_kwargs=TINY, steps=3, evaluate=False, zoo=tmp_path / "z", trial=0)
    policy = jz.load(pid, zoo=tmp_path / "z")
    calls = []
    real = policy.model.predict
    policy.model.predict = lambda x, generator=None: (calls.append(x.shape[0]), real(x, generator))[1]
    obs = np.random.default_rng(0).normal(size=(3, 4)).astype(np.float32)
    policy.act(obs)
    policy.act(obs)
    assert calls == [3]  # one plan for all rows, executed for up to 4 steps
    policy.reset(np.array([False, True, False]))
    policy.act(obs)
    assert calls == [3, 1]  # only the reset row re-plans
    policy.act(obs)
    assert calls == [3, 1]  # rows 0 and 2 execute their 4th planned action
    policy.act(obs)
    assert calls == [3, 1, 2]  # and re-plan together; row 1 still has actions queued


def test_temporal_ensembling_weights_older_chunks_first(minari_dir, tmp_path):
    pid, _ = train_and_publish("act", CONTINUOUS, hyperparameters={"chunk_size": 2, "action_horizon": 1},
                               d3rlpy_kwargs=TINY, steps=3, evaluate=False, zoo=tmp_path / "z", trial=0)
    plain = jz.load(pid, zoo=tmp_path / "z")
    ens = jz.load(pid, zoo=tmp_path / "z")
    ens.ensemble_coeff = 0.5
    rng = np.random.default_rng(1)
    o0, o1 = (rng.normal(size=(1, 4)).astype(np.float32) for _ in range(2))
    c0, c1 = plain._plan(plain._observe(o0))[0], plain._plan(plain._observe(o1))[0]
    assert np.allclose(ens.act(o0)[0], np.clip(c0[0], plain._low, plain._high))
    w = np.exp(-0.5 * np.arange(2))
    want = (w[0] * c0[1] + w[1] * c1[0]) / w.sum()
    assert np.allclose(ens.act(o1)[0], np.clip(want, plain._low, plain._high), atol=1e-6)


_FRESH = r"""
import json, sys
import numpy as np
import jumpstart_zoo as jz
obs = np.load(sys.argv[1])
p = jz.load(sys.argv[2], zoo=sys.argv[3])
p.reset()
json.dump([p.act(o).tolist() for o in obs], open(sys.argv[4], "w"))
"""


def test_act_contract_identical_actions_after_reload_in_a_fresh_process(minari_dir, tmp_path):
    zoo = tmp_path / "zoo"
    pid, _ = train_and_publish("act", CONTINUOUS, hyperparameters={"chunk_size": 8, "action_horizon": 4},
                               d3rlpy_kwargs=TINY, steps=5, evaluate=False, zoo=zoo, trial=3)
    assert pid == f"act/{CONTINUOUS}/trial-3"
    card = jz.info(pid, zoo=zoo)
    bc = card.config["backend_config"]
    assert bc["chunk_size"] == 8 and bc["action_horizon"] == 4 and set(bc["normalizer"]) >= {"obs_mean", "act_std"}
    assert card.config["hyperparameters"]["chunk_size"] == 8
    obs = np.random.default_rng(0).normal(size=(6, 3, 4)).astype(np.float32)  # 6 steps, batch 3
    np.save(tmp_path / "obs.npy", obs)
    here = jz.load(pid, zoo=zoo)
    here.reset()
    expected = [here.act(o) for o in obs]
    r = run_python(_FRESH, [str(tmp_path / "obs.npy"), pid, str(zoo), str(tmp_path / "out.json")])
    assert r.returncode == 0, r.stderr[-2000:]
    got = json.loads((tmp_path / "out.json").read_text())
    assert all(np.array_equal(np.asarray(g, dtype=np.float32), e) for g, e in zip(got, expected, strict=True))


def test_diffusion_acts_with_its_saved_ema_and_clamps_inference_steps(minari_dir, tmp_path):
    from jumpstart_zoo.chunked.diffusion import EMA

    small = {"batch_size": 16, "model": {"down_dims": [16, 32], "step_embed_dim": 16}}
    clamped = train_chunked("diffusion", CONTINUOUS, n_steps=1, fixed=small,
                            hyperparameters={"diffusion_steps": 50, "inference_steps": 80})
    assert clamped.extra["clamped"] == {"inference_steps": {"requested": 80, "used": 50}}
    assert clamped.algo.backend_config["inference_steps"] == 50 == clamped.algo.module.inference_steps
    lin = torch.nn.Linear(2, 2)
    ema = EMA(lin)
    before = ema.model.weight.clone()
    with torch.no_grad():
        lin.weight.add_(1.0)
    ema.update(lin)
    decay = 1 - 2 ** -0.75
    assert torch.allclose(ema.model.weight, decay * before + (1 - decay) * lin.weight)
    hp = {"chunk_size": 8, "action_horizon": 4, "diffusion_steps": 50, "inference_steps": 20}
    run = train_chunked("diffusion", CONTINUOUS, n_steps=20, hyperparameters=hp, fixed=small)
    assert run.extra["ema"]["updates"] == 20
    zoo = tmp_path / "zoo"
    pid, _ = train_and_publish("diffusion", CONTINUOUS, hyperparameters=hp, d3rlpy_kwargs=small, steps=20,
                               evaluate=False, zoo=zoo, trial=0)
    from jumpstart_zoo.backends import backend_for

    exported = backend_for("diffusion").export(run.algo, algorithm="diffusion", action_space={})
    assert all(torch.equal(v, run.algo.module.state_dict()[k]) for k, v in exported.tensors.items())
    # the artifact is trained with the same seed, so it holds the same EMA weights
    loaded = jz.load(pid, zoo=zoo)
    for k, v in loaded.model.state_dict().items():
        assert torch.equal(v, exported.tensors[k]), k
    obs = np.random.default_rng(0).normal(size=(2, 3, 4)).astype(np.float32)
    np.save(tmp_path / "obs.npy", obs)
    loaded.seed(7)
    loaded.reset()
    expected = [loaded.act(o) for o in obs]
    code = _FRESH.replace("p.reset()", "p.seed(7); p.reset()")
    r = run_python(code, [str(tmp_path / "obs.npy"), pid, str(zoo), str(tmp_path / "out.json")])
    assert r.returncode == 0, r.stderr[-2000:]
    got = json.loads((tmp_path / "out.json").read_text())
    assert all(np.array_equal(np.asarray(g, dtype=np.float32), e) for g, e in zip(got, expected, strict=True))


def test_vqbet_codebooks_learn_in_stage_one(minari_dir):
    from jumpstart_zoo.chunked.data import load_chunk_data
    from jumpstart_zoo.chunked.vqbet import VQBeTModel, focal_loss

    data, _ = load_chunk_data(CONTINUOUS)
    torch.manual_seed(0)
    model = VQBeTModel(4, 1, 8, **model_sizes("vqbet", "small")).train()
    book0 = model.codebooks.clone()
    opt = torch.optim.AdamW([*model.encoder.parameters(), *model.decoder.parameters()], lr=1e-3)
    rng = np.random.default_rng(0)
    fixed = [torch.as_tensor(x) for x in data.at(np.arange(0, len(data), 3), 8, "zscore")]

    def recon():
        model.eval()
        with torch.no_grad():
            r = model.vae_loss(fixed[1], fixed[2], {})[1]["recon_l1"]
        model.train()
        return r

    start = recon()
    for _ in range(300):
        _, chunk, mask = (torch.as_tensor(x) for x in data.sample(rng, 64, 8, "zscore"))
        loss, _ = model.loss(None, chunk, mask, {"commitment_weight": 0.25}, stage="vqvae")
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert (model.codebooks - book0).abs().max() > 0.05  # the codebook vectors moved (EMA k-means)
    assert recon() < 0.5 * start  # and the reconstruction error fell
    logits = torch.tensor([[4.0, 0.0], [0.0, 4.0]])
    target = torch.tensor([0, 0])
    ce = torch.nn.functional.cross_entropy(logits, target)
    assert focal_loss(logits, target, 0.0) == pytest.approx(float(ce))
    assert focal_loss(logits, target, 2.0) < focal_loss(logits, target, 0.0)  # easy examples down-weighted


@pytest.mark.parametrize("algorithm", ["vqbet", "diffusion"])
def test_other_chunked_algorithms_train_publish_and_reload(minari_dir, tmp_path, algorithm):
    zoo = tmp_path / "zoo"
    fixed = {"batch_size": 16, "model": "small"}
    pid, _ = train_and_publish(algorithm, CONTINUOUS, d3rlpy_kwargs=fixed, steps=6, evaluate=False, zoo=zoo, trial=1)
    p = jz.load(pid, zoo=zoo)
    assert jz.info(pid, zoo=zoo).config["backend"] == "chunked"
    obs = np.random.default_rng(2).normal(size=(5, 2, 4)).astype(np.float32)
    np.save(tmp_path / "obs.npy", obs)
    p.seed(3)
    p.reset()
    expected = [p.act(o) for o in obs]
    assert expected[0].shape == (2, 1) and np.isfinite(np.stack(expected)).all()
    code = _FRESH.replace("p.reset()", "p.seed(3); p.reset()")
    r = run_python(code, [str(tmp_path / "obs.npy"), pid, str(zoo), str(tmp_path / "out.json")])
    assert r.returncode == 0, r.stderr[-2000:]
    got = json.loads((tmp_path / "out.json").read_text())
    assert all(np.array_equal(np.asarray(g, dtype=np.float32), e) for g, e in zip(got, expected, strict=True))


_BAR = r"""
import json, sys
from jumpstart_zoo.datasets import demo
from jumpstart_zoo.demo import CHUNKED_BUDGET, CHUNKED_INITIAL
from jumpstart_zoo.train.pipeline import train_and_publish
algo, ds = sys.argv[1], sys.argv[2]
demo.generate(ds, seed=0)
steps, batch = CHUNKED_BUDGET[algo]
_, ev = train_and_publish(algo, ds, hyperparameters=CHUNKED_INITIAL[algo], steps=steps, protocol="demo",
                          d3rlpy_kwargs={"batch_size": batch, "model": "small"}, show_progress=False, trial=0)
print(json.dumps({"score": ev["normalized_score"]}))
"""


@pytest.mark.slow
@pytest.mark.parametrize("algorithm, dataset", [
    ("act", "demo-invertedpendulum-expert"), ("act", "demo-pointmaze-umaze"),
    ("vqbet", "demo-invertedpendulum-expert"), ("vqbet", "demo-pointmaze-umaze"),
    ("diffusion", "demo-invertedpendulum-expert"), ("diffusion", "demo-pointmaze-umaze"),
])
def test_correctness_bar_on_the_scripted_demo_data(tmp_path, algorithm, dataset):
    """With the demo's small budget, each chunked policy copies the near-deterministic experts."""
    env = {"MINARI_DATASETS_PATH": str(tmp_path / "minari"), "JUMPSTART_ZOO_HOME": str(tmp_path / "home")}
    r = run_python(_BAR, [algorithm, dataset], env=env, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    score = json.loads(r.stdout.strip().splitlines()[-1])["score"]
    assert score > 0.5, f"{algorithm} on {dataset}: normalized score {score:.3f}"


def test_chunked_sampling_is_per_episode_whatever_num_envs(minari_dir, tmp_path):
    """Diffusion samples its initial noise (in both modes), VQ-BeT its codes (stochastic mode),
    from each episode's own generator: the same per-episode returns with 1 or 3 envs, and
    VQ-BeT's sampling is not a no-op. ACT has no sampler, and the result says so."""
    from eval_harness import Protocol, evaluate

    zoo = tmp_path / "zoo"
    for algorithm in ("diffusion", "vqbet"):
        pid, _ = train_and_publish(algorithm, CONTINUOUS, d3rlpy_kwargs={"batch_size": 16, "model": "small"},
                                   steps=6, evaluate=False, zoo=zoo, trial=1)
        runs = {(det, n): evaluate(pid, Protocol(episodes=6, seed=5, num_envs=n, deterministic=det), zoo=zoo,
                                   progress=False) for det in (True, False) for n in (1, 3)}
        assert runs[False, 1].returns == runs[False, 3].returns, algorithm
        assert runs[True, 1].returns == runs[True, 3].returns, algorithm
        assert runs[False, 3].stochastic.startswith("sampled: ") and runs[True, 3].stochastic is None
        assert evaluate(pid, Protocol(episodes=6, seed=6, num_envs=3, deterministic=False), zoo=zoo,
                        progress=False).returns[:5] == runs[False, 3].returns[1:]  # episode = its seed
        if algorithm == "vqbet":
            assert runs[True, 3].returns != runs[False, 3].returns
        else:  # sampling is Diffusion Policy's only mode
            assert runs[True, 3].returns == runs[False, 3].returns
    pid, _ = train_and_publish("act", CONTINUOUS, hyperparameters={"chunk_size": 8, "action_horizon": 4},
                               d3rlpy_kwargs=TINY, steps=3, evaluate=False, zoo=zoo, trial=0)
    sampled = evaluate(pid, Protocol(episodes=3, seed=5, num_envs=2, deterministic=False), zoo=zoo, progress=False)
    assert sampled.stochastic == "not available: ACT decodes with the latent at the prior mean (0); it has no sampler"
    assert sampled.returns == evaluate(pid, Protocol(episodes=3, seed=5, num_envs=2), zoo=zoo, progress=False).returns


def test_diffusion_samples_the_same_with_the_traced_unet():
    """Sampling runs a TorchScript trace of the U-Net: the same chunks bit for bit as the module
    itself, for every row count, and a trace made again once the weights change."""
    import copy
    import types

    import torch

    from jumpstart_zoo.chunked.diffusion import DiffusionModel

    sizes = {"down_dims": [16, 32], "kernel_size": 5, "n_groups": 8, "step_embed_dim": 16,
             "diffusion_steps": 20, "inference_steps": 5}
    traced = DiffusionModel(4, 2, 8, **sizes).eval()
    eager = copy.deepcopy(traced)
    eager._denoiser = types.MethodType(lambda self, x, obs: self, eager)  # the module, untraced

    def sample(model, obs):
        return model.predict(obs, generators=[torch.Generator().manual_seed(i) for i in range(len(obs))])

    for b in (10, 3, 1, 10):
        obs = torch.randn(b, 4)
        assert torch.equal(sample(traced, obs), sample(eager, obs)), b
    first = traced.__dict__["_traced"][1]
    with torch.no_grad():
        for model in (traced, eager):
            for p in model.parameters():
                p.mul_(1.5)
    obs = torch.randn(4, 4)
    assert torch.equal(sample(traced, obs), sample(eager, obs))
    assert traced.__dict__["_traced"][1] is not first  # traced again on the new weights
    assert "_traced" not in copy.deepcopy(traced).__dict__
