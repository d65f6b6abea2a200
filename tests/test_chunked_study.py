"""ACT, Diffusion Policy and VQ-BeT against the study's settings (manifests/study/*.json):
model presets as data, parameter counts, LR schedules per optimizer, chunk clamping, DDIM
timesteps, the saved EMA, VQ-BeT's sampled codes, min-max scaling, L1 reconstruction, learning
codebooks and their usage, supervision at every history position."""

import json

import numpy as np
import pytest
import torch
from conftest import CONTINUOUS

import jumpstart_zoo as jz
from jumpstart_zoo import study_config
from jumpstart_zoo.chunked import act, diffusion, vqbet
from jumpstart_zoo.chunked.base_models import MODELS, build_model, model_sizes, resolve_model
from jumpstart_zoo.chunked.data import ChunkData, Normalizer
from jumpstart_zoo.chunked.diffusion import EMA, DiffusionModel, ddim_timesteps
from jumpstart_zoo.chunked.train import CHUNKED_FIXED, optimizer_plan, train_chunked
from jumpstart_zoo.chunked.vqbet import VQBeTModel
from jumpstart_zoo.errors import InvalidOption
from jumpstart_zoo.search_spaces import params as space_params
from jumpstart_zoo.train.pipeline import train_and_publish
from jumpstart_zoo.train.schedules import multipliers

TINY_ACT = {"dim_model": 32, "n_heads": 2, "dim_feedforward": 64, "n_encoder_layers": 1,
            "n_vae_encoder_layers": 1, "latent_dim": 8}
TINY_DIFFUSION = {"down_dims": [16, 32], "step_embed_dim": 16}
#: What ``"default"`` meant before the presets moved to the study files (LeRobot's sizes):
#: earlier artifacts and sweeps recorded it, so ``lerobot`` must stay exactly this.
OLD_DEFAULT = {
    "act": {"dim_model": 512, "n_heads": 8, "dim_feedforward": 3200, "n_encoder_layers": 4,
            "n_decoder_layers": 1, "n_vae_encoder_layers": 4, "latent_dim": 32, "dropout": 0.1},
    "diffusion": {"down_dims": [512, 1024, 2048], "kernel_size": 5, "n_groups": 8, "step_embed_dim": 128},
    "vqbet": {"n_codes": 16, "n_levels": 2, "embed_dim": 256, "vae_hidden": 128, "obs_hidden": 512,
              "decay": 0.99, "obs_model": "gpt", "n_obs_steps": 5, "gpt_layers": 8, "gpt_heads": 8},
}


def _n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


# -- 1. configuration as data -------------------------------------------------------------------
def test_model_presets_are_read_from_the_study_files_and_default_is_lerobot():
    for algorithm in MODELS:
        doc = study_config.load(algorithm)
        assert doc["batch_size"] == 256 and doc["optimizer"]["name"] == "adamw"
        assert doc["schedule"]["kind"] == "warmup-cosine"
        assert sorted(doc["models"]) == ["lerobot", "small", "study"]
        for preset, sizes in doc["models"].items():
            assert model_sizes(algorithm, preset) == {k: v for k, v in sizes.items() if k != "ema"}
        assert model_sizes(algorithm, None) == model_sizes(algorithm, "study")
        assert model_sizes(algorithm, "default") == model_sizes(algorithm, "lerobot")
        assert resolve_model(algorithm, "default").preset == "lerobot"
        old = OLD_DEFAULT[algorithm]
        assert {k: v for k, v in model_sizes(algorithm, "lerobot").items() if k in old} == old
        # no size table left in the model modules: the files are the only source
        module = {"act": act, "diffusion": diffusion, "vqbet": vqbet}[algorithm]
        assert not [n for n in vars(module) if n.endswith(("_DEFAULTS", "_DEMO"))]
    assert {a: study_config.schedule(a)[1] for a in MODELS} == {"act": 500, "diffusion": 500, "vqbet": 1000}
    assert {a: study_config.load(a)["optimizer"]["weight_decay"] for a in MODELS} == {
        "act": 1e-4, "diffusion": 1e-6, "vqbet": 1e-5}
    assert CHUNKED_FIXED == ("batch_size", "model", "schedule")


def test_study_preset_has_the_sheets_sizes():
    assert model_sizes("act", "study") == {"dim_model": 256, "n_heads": 8, "dim_feedforward": 2048,
                                           "n_encoder_layers": 4, "n_decoder_layers": 1,
                                           "n_vae_encoder_layers": 4, "latent_dim": 32, "dropout": 0.1}
    d = resolve_model("diffusion", "study")
    assert d.sizes == {"down_dims": [128, 256, 512], "kernel_size": 5, "n_groups": 8, "step_embed_dim": 128}
    assert d.training == {"ema": {"decay": 0.995}}
    v = model_sizes("vqbet", "study")
    assert (v["obs_model"], v["obs_hidden"], v["n_levels"], v["n_codes"], v["embed_dim"], v["vae_hidden"],
            v["head_hidden"], v["activation"], v["temperature"]) == ("mlp", 256, 2, 16, 512, 128,
                                                                      [1024, 1024], "relu", 1.0)
    assert model_sizes("vqbet", "lerobot")["temperature"] == 0.1
    net = VQBeTModel(29, 8, 8, **v)
    linears = [m for m in net.obs_net if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(29, 256), (256, 256)]
    assert isinstance(net.obs_net[1], torch.nn.ReLU)
    assert [m.out_features for m in net.encoder if isinstance(m, torch.nn.Linear)] == [128, 128, 512]
    assert [m.out_features for m in net.bin_head if isinstance(m, torch.nn.Linear)] == [1024, 1024, 32]
    assert [m.out_features for m in net.offset_head if isinstance(m, torch.nn.Linear)] == [1024, 1024, 64]


def test_bad_presets_sizes_and_schedules_raise_typed_errors_naming_the_choices(minari_dir):
    with pytest.raises(InvalidOption, match=r"invalid model 'huge'.*'lerobot', 'small', 'study'"):
        resolve_model("act", "huge")
    with pytest.raises(InvalidOption, match=r"invalid act model size 'width'.*'dim_model'"):
        resolve_model("act", {"width": 3})
    with pytest.raises(InvalidOption, match="invalid model 12"):
        resolve_model("act", 12)
    with pytest.raises(InvalidOption, match=r"invalid schedule 'linear'.*'warmup-cosine'.*'study-chained'"):
        train_chunked("act", CONTINUOUS, n_steps=1, fixed={"schedule": "linear"})
    with pytest.raises(InvalidOption, match=r"invalid fixed setting of act 'lr'.*'schedule'"):
        train_chunked("act", CONTINUOUS, n_steps=1, fixed={"lr": 1})
    with pytest.raises(InvalidOption, match="invalid ema setting 'warmup'"):
        resolve_model("diffusion", {"ema": {"warmup": 3}})
    # a dict overrides a preset, the study's unless it names one
    assert resolve_model("vqbet", {"preset": "small", "embed_dim": 8}).sizes == {
        **model_sizes("vqbet", "small"), "embed_dim": 8}
    assert resolve_model("act", TINY_ACT).sizes == {**model_sizes("act", "study"), **TINY_ACT}


#: sha256[:16] of the sorted (tensor name, shape) list the code before the presets moved built
#: for OLD_DEFAULT at obs 4 / action 1 / chunk 8 (computed with that code, commit 94b2111~1).
OLD_LAYOUTS = {"act": "d8c514d22c36291a", "diffusion": "424c1361fd102b47", "vqbet": "43539b783e815904"}


def test_earlier_artifacts_sizes_still_build_with_their_layout():
    """Artifacts store their sizes; those written before the presets moved (no head_hidden,
    activation, temperature, dead_code_threshold) rebuild exactly the same tensors."""
    import hashlib

    for algorithm, digest in OLD_LAYOUTS.items():
        cfg = {"algorithm": algorithm, "obs_dim": 4, "act_dim": 1, "chunk_size": 8,
               "model": OLD_DEFAULT[algorithm], "diffusion_steps": 100, "inference_steps": 20}
        with torch.device("meta"):
            layout = sorted((k, list(v.shape)) for k, v in build_model(cfg).state_dict().items())
        assert hashlib.sha256(json.dumps(layout).encode()).hexdigest()[:16] == digest, algorithm
    bc = {"algorithm": "vqbet", "obs_dim": 4, "act_dim": 1, "chunk_size": 8, "model": OLD_DEFAULT["vqbet"]}
    with torch.device("meta"):
        net = build_model(bc)
    keys = set(net.state_dict())
    assert {"code_heads.0.weight", "code_heads.1.weight", "offset_head.2.weight", "codebooks"} <= keys
    assert not any(k.startswith("bin_head") for k in keys)
    assert net.temperature == 1.0 and isinstance(net.encoder[1], torch.nn.GELU)


# -- 6. parameter counts ------------------------------------------------------------------------
@pytest.mark.parametrize("obs_dim, act_dim", [(11, 3), (17, 6)])  # MuJoCo Hopper; HalfCheetah/Walker2d
def test_study_preset_parameter_counts_match_the_study(obs_dim, act_dim):
    """ACT ≈ 12.1M and Diffusion ≈ 16.4M parameters at the study's sizes (chunk 8 / 16; the
    counts hardly depend on the chunk). AntMaze's 33-dim observation gives ACT 12.1M too but
    Diffusion 16.6M (its observation feeds every FiLM layer)."""
    with torch.device("meta"):
        a = act.ACTModel(obs_dim, act_dim, 8, **model_sizes("act", "study"))
        d = DiffusionModel(obs_dim, act_dim, 16, **model_sizes("diffusion", "study"), diffusion_steps=100,
                           inference_steps=10)
    assert round(_n_params(a) / 1e6, 1) == 12.1
    assert round(_n_params(d) / 1e6, 1) == 16.4


# -- 1. schedules -------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["warmup-cosine", "study-chained", "constant"])
def test_act_follows_the_chosen_torch_schedule_and_records_it(minari_dir, kind):
    n = 20
    fixed = {"batch_size": 8, "model": TINY_ACT, "schedule": kind}
    run = train_chunked("act", CONTINUOUS, n_steps=n, fixed=fixed, hyperparameters={"learning_rate": 1e-3})
    warm = 0 if kind == "constant" else n - 1  # the study's warmup (500) clamped to N - 1
    want = multipliers(kind, n, warm)
    got = [m["lr_main"] for _, m in run.fit_metrics]
    assert np.allclose(got, [1e-3 * w for w in want])
    assert run.hyperparameters["schedule"] == kind
    assert run.extra["schedule"]["optimizers"]["main"] == {"steps": n, "warmup_steps": warm,
                                                           "learning_rate": 1e-3}
    default = train_chunked("act", CONTINUOUS, n_steps=1, fixed={"batch_size": 8, "model": TINY_ACT})
    assert default.hyperparameters["schedule"] == "warmup-cosine"


def test_study_warmups_per_optimizer():
    net = VQBeTModel(4, 1, 8, **model_sizes("vqbet", "small"))
    hp = {"learning_rate": 1e-3, "offset_learning_rate": 2e-3, "vqvae_step_ratio": 0.25}
    opts, stages = optimizer_plan("vqbet", net, hp, 100_000, "warmup-cosine")
    assert {k: (o["steps"], o["warmup_steps"], o["lr"]) for k, o in opts.items()} == {
        "vqvae": (25_000, 1000, 1e-3), "bin": (37_500, 1000, 1e-3), "offset": (75_000, 1000, 2e-3)}
    assert stages == [("vqvae", 25_000, ["vqvae"]), ("prior", 37_500, ["bin", "offset"]),
                      ("offset", 37_500, ["offset"])]
    doc = study_config.load("vqbet")["stages"]
    assert [(s["name"], s["optimizers"]) for s in doc] == [(s, o) for s, _, o in stages]
    opts, _ = optimizer_plan("vqbet", net, hp, 1000, "study-chained")
    assert opts["vqvae"]["warmup_steps"] == 125  # min(1000, V // 2) with V = 250
    a = act.ACTModel(4, 1, 8, **model_sizes("act", "small"))
    assert optimizer_plan("act", a, {"learning_rate": 1e-4}, 10_000, "warmup-cosine")[0]["main"]["warmup_steps"] == 500


def test_vqbet_schedules_advance_only_when_their_optimizer_steps(minari_dir):
    n = 20  # V = 5, G = 15: prior 7 steps (bin + offset), then offset alone 8
    hp = {"learning_rate": 1e-3, "offset_learning_rate": 2e-3, "chunk_size": 2}
    run = train_chunked("vqbet", CONTINUOUS, n_steps=n, hyperparameters=hp,
                        fixed={"batch_size": 8, "model": "small"})
    rows = [m for _, m in run.fit_metrics]
    assert [r["stage"] for r in rows] == ["vqvae"] * 5 + ["prior"] * 7 + ["offset"] * 8
    sched = run.extra["schedule"]["optimizers"]
    assert {k: (v["steps"], v["warmup_steps"]) for k, v in sched.items()} == {
        "vqvae": (5, 2), "bin": (7, 6), "offset": (15, 14)}
    want = {k: [hp["offset_learning_rate" if k == "offset" else "learning_rate"] * w
                for w in multipliers("warmup-cosine", v["steps"], v["warmup_steps"])] for k, v in sched.items()}
    assert np.allclose([r["lr_vqvae"] for r in rows[:5]], want["vqvae"])
    assert np.allclose([r["lr_bin"] for r in rows[5:12]], want["bin"])  # starts at its own step 0
    assert np.allclose([r["lr_offset"] for r in rows[5:]], want["offset"])  # one schedule over 15 steps
    assert all("lr_bin" not in r for r in rows[12:]) and all("lr_offset" not in r for r in rows[:5])


# -- 2. clamping --------------------------------------------------------------------------------
def test_clamped_chunking_reaches_the_artifact_the_manifest_and_provenance(minari_dir, tmp_path):
    zoo = tmp_path / "zoo"
    pid, _ = train_and_publish("act", CONTINUOUS, hyperparameters={"chunk_size": 2, "action_horizon": 4},
                               d3rlpy_kwargs={"batch_size": 8, "model": TINY_ACT, "schedule": "constant"},
                               steps=2, evaluate=False, zoo=zoo, trial=0)
    card = jz.info(pid, zoo=zoo)
    assert card.config["backend_config"]["action_horizon"] == 2
    assert card.config["hyperparameters"]["action_horizon"] == 2
    assert card.config["hyperparameters"]["schedule"] == "constant"
    assert card.provenance["extra"]["clamped"] == {"action_horizon": {"requested": 4, "used": 2}}
    assert jz.load(pid, zoo=zoo).action_horizon == 2


# -- 3. DDIM ------------------------------------------------------------------------------------
def test_ddim_timesteps_start_at_t_minus_one_for_every_valid_pair():
    space = {p["name"]: p for p in space_params("diffusion", "continuous")}
    for t in space["diffusion_steps"]["choices"]:
        for n in range(1, t + 1):
            steps = ddim_timesteps(t, n)
            assert len(steps) == n and steps[0] == t - 1 and steps[-1] >= 0, (t, n)
            assert all(a > b for a, b in zip(steps[:-1], steps[1:], strict=True)), (t, n)
    assert ddim_timesteps(100, 10) == [99, 89, 79, 69, 59, 49, 39, 29, 19, 9]  # the sheet's example
    with pytest.raises(ValueError):
        ddim_timesteps(50, 51)
    model = DiffusionModel(3, 1, 4, down_dims=[8, 16], kernel_size=3, n_groups=4, step_embed_dim=8,
                           diffusion_steps=50, inference_steps=7)
    seen = []
    real = model.forward
    model.forward = lambda x, t, obs: (seen.append(int(t[0])), real(x, t, obs))[1]
    model.predict(torch.zeros(2, 3))
    assert seen == ddim_timesteps(50, 7)


# -- 4. EMA -------------------------------------------------------------------------------------
def test_diffusion_exports_and_reloads_the_ema_weights_not_the_online_ones(minari_dir, tmp_path):
    from jumpstart_zoo.backends import backend_for

    fixed = {"batch_size": 8, "model": TINY_DIFFUSION}
    hp = {"chunk_size": 8, "action_horizon": 1, "diffusion_steps": 50, "inference_steps": 20,
          "learning_rate": 1e-3}
    run = train_chunked("diffusion", CONTINUOUS, n_steps=15, hyperparameters=hp, fixed=fixed)
    assert run.extra["ema"] == {"decay": 0.995, "updates": 15}  # the study's rule
    ema, online = run.algo.module.state_dict(), run.algo.online.state_dict()
    exported = backend_for("diffusion").export(run.algo, algorithm="diffusion", action_space={}).tensors
    assert all(torch.equal(v, ema[k]) for k, v in exported.items())
    assert any(not torch.equal(v, online[k]) for k, v in exported.items())
    zoo = tmp_path / "zoo"
    pid, _ = train_and_publish("diffusion", CONTINUOUS, hyperparameters=hp, d3rlpy_kwargs=fixed, steps=15,
                               evaluate=False, zoo=zoo, trial=0)
    loaded = jz.load(pid, zoo=zoo).model.state_dict()  # same seed: the same run
    assert all(torch.equal(loaded[k], v) for k, v in ema.items())
    assert any(not torch.equal(loaded[k], v) for k, v in online.items() if v.is_floating_point())
    lin = torch.nn.Linear(2, 2)
    rule = EMA.from_config(lin, {"decay": 0.995})
    before = rule.model.weight.clone()
    with torch.no_grad():
        lin.weight.add_(1.0)
    rule.update(lin)
    assert torch.allclose(rule.model.weight, 0.995 * before + 0.005 * lin.weight)


# -- 5. VQ-BeT ----------------------------------------------------------------------------------
def test_vqbet_codes_are_sampled_with_the_presets_temperature_reproducibly_per_seed():
    torch.manual_seed(0)
    net = VQBeTModel(4, 1, 8, **model_sizes("vqbet", "study"))
    logits = [torch.randn(64, 16) * 2 for _ in range(2)]
    argmax = net.sample_codes(logits)
    gens = lambda seed: [torch.Generator().manual_seed(seed + i) for i in range(64)]  # noqa: E731
    a, b, c = net.sample_codes(logits, gens(1)), net.sample_codes(logits, gens(1)), net.sample_codes(logits, gens(2))
    assert torch.equal(a, b) and not torch.equal(a, c)  # reproducible per seed, different across
    assert (a != argmax).float().mean() > 0.3  # temperature 1: often not the argmax
    cold = VQBeTModel(4, 1, 8, **{**model_sizes("vqbet", "study"), "temperature": 0.1})
    assert (cold.sample_codes(logits, gens(1)) != argmax).float().mean() < (a != argmax).float().mean()
    assert torch.equal(net.sample_codes(logits, [None] * 64), argmax)
    with pytest.raises(ValueError, match="temperature"):
        VQBeTModel(4, 1, 8, **{**model_sizes("vqbet", "study"), "temperature": 0.0})


def test_vqbet_scales_min_max_and_reconstructs_with_l1(minari_dir):
    run = train_chunked("vqbet", CONTINUOUS, n_steps=2, fixed={"batch_size": 8, "model": "small"})
    bc = run.algo.backend_config
    assert (bc["obs_mode"], bc["action_mode"]) == ("minmax", "minmax")
    assert study_config.load("vqbet")["normalization"]["observations"] == "minmax"
    torch.manual_seed(0)
    net = VQBeTModel(3, 2, 4, **model_sizes("vqbet", "study")).eval()
    chunk, mask = torch.randn(5, 4, 2), torch.ones(5, 4)
    mask[:, 3] = 0
    _, parts = net.vae_loss(chunk, mask, {"commitment_weight": 0.0})
    z = net.encoder(chunk.flatten(1))
    recon = net.decoder(net.quantize(z, update=False)[0]).view_as(chunk)
    assert parts["recon_l1"] == pytest.approx(float((recon - chunk)[:, :3].abs().mean().detach()), rel=1e-5)


def test_vqbet_codebooks_learn_in_training_and_their_usage_is_reported(minari_dir):
    fixed = {"batch_size": 64, "model": "small"}
    hp = {"vqvae_step_ratio": 0.4, "chunk_size": 8, "learning_rate": 1e-3}
    run = train_chunked("vqbet", CONTINUOUS, n_steps=40, hyperparameters=hp, fixed=fixed, seed=3)
    bc = run.algo.backend_config
    torch.manual_seed(3)  # the trainer's init
    init = build_model(bc).codebooks
    assert (run.algo.module.codebooks - init).abs().max() > 0.05
    rows = [m for _, m in run.fit_metrics if m["stage"] == "vqvae"]
    for lvl in (0, 1):
        assert all(0 < r[f"codes_used_l{lvl}"] <= 1 and 1 <= r[f"perplexity_l{lvl}"] <= 16 for r in rows)
    assert rows[-1]["codes_used_l0"] >= 0.5  # dead codes re-initialised from the batch stay in use
    levels = run.extra["codebook"]["levels"]
    assert len(levels) == 2 and all(1 <= lv["perplexity"] <= 16 and 0 < lv["codes_in_use"] <= 1 for lv in levels)
    frozen = train_chunked("vqbet", CONTINUOUS, n_steps=40, hyperparameters=hp, seed=3,
                           fixed={**fixed, "model": {"preset": "small", "dead_code_threshold": 0.0}})
    last = [m for _, m in frozen.fit_metrics if m["stage"] == "vqvae"][-1]
    assert last["codes_used_l0"] < rows[-1]["codes_used_l0"]
    json.dumps(run.fit_metrics)  # JSON-able, as the artifact stores it


def test_vqbet_supervises_every_history_position(minari_dir):
    obs = np.arange(10, dtype=np.float32)[:, None].repeat(3, 1)
    acts = np.sin(np.arange(10, dtype=np.float32))[:, None]
    data = ChunkData(obs, acts, np.array([4] * 4 + [10] * 6), Normalizer.fit(obs, acts), None, {})
    o, chunk, mask = (torch.as_tensor(x) for x in data.at(np.array([1, 9]), 2, "minmax", "minmax", 3, True))
    assert chunk.shape == (2, 3, 2, 1) and mask[0, 0].sum() == 0 and mask[1].sum() == 5  # 9 + 1 is past the end
    torch.manual_seed(0)
    net = VQBeTModel(3, 1, 2, **model_sizes("vqbet", "small")).eval()
    assert net.supervise_history
    hp = {"offset_loss_weight": 1.0}
    base, _ = net.loss(o, chunk, mask, hp, stage="prior")
    earlier = chunk.clone()
    earlier[1, 0] += 1.0  # a valid earlier position's target: the loss sees it
    assert not torch.allclose(net.loss(o, earlier, mask, hp, stage="prior")[0], base)
    masked = chunk.clone()
    masked[0, 0] += 1.0  # a position before the episode's start: left out
    assert torch.allclose(net.loss(o, masked, mask, hp, stage="prior")[0], base)
    run = train_chunked("vqbet", CONTINUOUS, n_steps=4, fixed={"batch_size": 8, "model": "small"},
                        hyperparameters={"chunk_size": 2})
    assert np.isfinite([m["loss"] for _, m in run.fit_metrics]).all()
